"""COLMAP models of rendered views: a ``pycolmap.Reconstruction`` with exact cameras, poses, 3D
points and 2D observations (the sparse models of the MegaDepth, Aachen and symmetric-object writers)."""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np

from .. import geometry as geo
from .world import Camera

logger = logging.getLogger(__package__)  # the package's logger, shared by its modules (as before the split)


def build_reconstruction(cameras: Sequence[Camera], names: Sequence[str], depths: Sequence[np.ndarray],
                         images: Sequence[np.ndarray] | None = None, camera_model: str = "PINHOLE",
                         point_stride: int = 16, min_track_length: int = 2, consistency: float = 0.02,
                         seed: int = 0):
    """A pycolmap.Reconstruction of rendered views: cameras, poses, and 3D points = surface points
    sampled on a jittered ``point_stride`` grid of every view and kept if seen (inside the image,
    depth-consistent) by >= ``min_track_length`` views, with their exact 2D observations.

    ``camera_model`` is ``"PINHOLE"`` (fx, fy, cx, cy) or ``"SIMPLE_RADIAL"`` (f, cx, cy, k = 0, needs
    fx == fy). Image ids and camera ids are 1..n in the order given.
    """
    import pycolmap

    rng = np.random.default_rng(seed)
    n = len(cameras)
    keypoint_blocks: list[list[np.ndarray]] = [[] for _ in range(n)]  # COLMAP-frame observations
    counts = np.zeros(n, np.int64)
    xyz, rgb, obs = [], [], []  # obs: arrays of (point index, image index, keypoint index)
    num_points = 0
    for i, cam in enumerate(cameras):
        ys, xs = np.mgrid[point_stride // 2:cam.height:point_stride, point_stride // 2:cam.width:point_stride]
        k = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        k += rng.uniform(-point_stride / 3, point_stride / 3, k.shape)
        k = np.clip(np.round(k), 0, [cam.width - 1, cam.height - 1])
        z = depths[i][k[:, 1].astype(int), k[:, 0].astype(int)]
        k, z = k[z > 0], z[z > 0]
        views = [(i, k + geo.HLOC_TO_COLMAP, np.ones(len(k), bool))]
        for j, other in enumerate(cameras):
            if j != i:
                uv, valid = geo.warp_points_depth(k, depths[i], cam.K, other.K,
                                                  geo.relative_pose(cam.T_w2c, other.T_w2c), depths[j], consistency)
                views.append((j, uv + geo.HLOC_TO_COLMAP, valid))
        keep = sum(v.astype(int) for _, _, v in views) >= min_track_length
        if not keep.any():
            continue
        new_index = num_points + np.cumsum(keep) - 1
        for j, uv, valid in views:
            sel = np.nonzero(valid & keep)[0]
            keypoint_blocks[j].append(uv[sel])
            obs.append(np.stack([new_index[sel], np.full(len(sel), j), counts[j] + np.arange(len(sel))], 1))
            counts[j] += len(sel)
        xyz.append(cam.unproject(k[keep], z[keep]))
        rgb.append(images[i][k[keep][:, 1].astype(int), k[keep][:, 0].astype(int)] if images is not None
                   else np.full((int(keep.sum()), 3), 128))
        num_points += int(keep.sum())
    rec = pycolmap.Reconstruction()
    for i, (cam, name) in enumerate(zip(cameras, names)):
        K = cam.K
        if camera_model == "SIMPLE_RADIAL":
            if abs(K[0, 0] - K[1, 1]) > 1e-9:
                raise ValueError("SIMPLE_RADIAL needs fx == fy")
            params = np.array([K[0, 0], K[0, 2], K[1, 2], 0.0])
        elif camera_model == "PINHOLE":
            params = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        else:
            raise ValueError(f"Unsupported camera model {camera_model}")
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=camera_model, width=cam.width, height=cam.height,
                                                        params=params, camera_id=i + 1))
        kps = np.concatenate(keypoint_blocks[i]) if keypoint_blocks[i] else np.zeros((0, 2))
        image = pycolmap.Image(name=name, keypoints=kps.astype(np.float64), camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam.T_w2c[:3, :4]))
    if num_points:
        xyz, rgb, obs = np.concatenate(xyz), np.concatenate(rgb).astype(np.uint8), np.concatenate(obs)
        obs = obs[np.argsort(obs[:, 0], kind="stable")]
        starts = np.searchsorted(obs[:, 0], np.arange(num_points + 1))
        for p in range(num_points):
            elements = [pycolmap.TrackElement(int(j) + 1, int(row)) for _, j, row in obs[starts[p]:starts[p + 1]]]
            rec.add_point3D(xyz[p], pycolmap.Track(elements), rgb[p])
    logger.info("Reconstruction: %d images, %d points, mean track %.2f", rec.num_images(), rec.num_points3D(),
                rec.compute_mean_track_length() if rec.num_points3D() else 0.0)
    return rec
