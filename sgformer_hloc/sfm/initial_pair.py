"""Why no model started: COLMAP's initial-pair test re-run on the verified pairs with most inliers,
in words (too few inliers, forward motion, too narrow a triangulation angle), with a remedy."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pycolmap

from .. import colmap

# What an initial pair of incremental mapping must pass in pycolmap 4.2.1
# (IncrementalMapperImpl::EstimateInitialTwoViewGeometry, then IncrementalPipeline::
# InitializeReconstruction): its verified inlier matches re-estimated at ``init_max_error`` px, at
# least ``init_min_num_inliers`` inliers, forward motion |t_z| < ``init_max_forward_motion``, a median
# triangulation angle above ``init_min_tri_angle``, then at least ``abs_pose_min_num_inliers`` points
# triangulated at that angle. Without a model COLMAP relaxes the inlier count and the angle twice,
# each by half: the least it accepts is a quarter of each.
_RELAXED = 4


def _triangulation_angles(cam2_from_cam1: pycolmap.Rigid3d, rays1: np.ndarray, rays2: np.ndarray) -> np.ndarray:
    """Triangulation angles (deg) of the midpoints of matched rays (camera frames); NaN behind a camera."""
    R = np.asarray(cam2_from_cam1.rotation.matrix())
    c2 = -R.T @ np.asarray(cam2_from_cam1.translation)  # second centre in the first camera's frame
    d1, d2 = rays1, rays2 @ R  # both directions in the first camera's frame
    a, b, c = (d1 * d1).sum(1), (d1 * d2).sum(1), (d2 * d2).sum(1)
    d, e = d1 @ c2, d2 @ c2
    den = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s1, s2 = (c * d - b * e) / den, (b * d - a * e) / den
        X = 0.5 * (s1[:, None] * d1 + c2 + s2[:, None] * d2)
        u, v = X, X - c2
        cos = (u * v).sum(1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    angle[~((s1 > 0) & (s2 > 0) & np.isfinite(angle))] = np.nan
    return angle


def initial_pair_test(database: Path, id0: int, id1: int, options: Mapping, seed: int = 0) -> dict:
    """COLMAP's initial-pair test (the comment above) re-run on one verified pair, at the most
    relaxed thresholds: {"names", "inliers", "tri_angle_deg", "forward_motion", "points", the
    thresholds, "failed": [what failed, in words]}."""
    defaults = pycolmap.IncrementalMapperOptions()
    m = dict(options.get("mapper", {}))
    least_inliers = int(m.get("init_min_num_inliers", defaults.init_min_num_inliers)) // _RELAXED
    least_angle = float(m.get("init_min_tri_angle", defaults.init_min_tri_angle)) / _RELAXED
    max_forward = float(m.get("init_max_forward_motion", defaults.init_max_forward_motion))
    min_points = int(m.get("abs_pose_min_num_inliers", defaults.abs_pose_min_num_inliers))
    with colmap.open_database(database) as db:
        im0, im1 = db.read_image(id0), db.read_image(id1)
        cam0, cam1 = db.read_camera(im0.camera_id), db.read_camera(im1.camera_id)
        k0 = np.asarray(db.read_keypoints(id0))[:, :2].astype(np.float64)
        k1 = np.asarray(db.read_keypoints(id1))[:, :2].astype(np.float64)
        verified = np.asarray(db.read_two_view_geometry(id0, id1).inlier_matches, dtype=np.uint32)
    out = {"names": [im0.name, im1.name], "verified_inliers": len(verified), "least_inliers": least_inliers,
           "least_tri_angle_deg": least_angle, "max_forward_motion": max_forward, "least_points": min_points,
           "inliers": 0, "tri_angle_deg": None, "forward_motion": None, "points": 0, "failed": []}
    ransac = {"max_error": float(m.get("init_max_error", defaults.init_max_error)), "min_num_trials": 30,
              "random_seed": int(seed)}
    tvg = pycolmap.estimate_two_view_geometry(cam0, k0, cam1, k1, np.ascontiguousarray(verified),
                                              pycolmap.TwoViewGeometryOptions({"ransac": ransac}))
    if not len(tvg.inlier_matches) or not pycolmap.estimate_two_view_geometry_pose(cam0, k0, cam1, k1, tvg):
        out["failed"].append("no relative pose from its matches")
        return out
    inl = np.asarray(tvg.inlier_matches)
    rays0 = np.asarray(cam0.cam_from_img(k0[inl[:, 0]]))
    rays1 = np.asarray(cam1.cam_from_img(k1[inl[:, 1]]))
    angles = _triangulation_angles(tvg.cam2_from_cam1, np.c_[rays0, np.ones(len(inl))],
                                   np.c_[rays1, np.ones(len(inl))])
    out.update(inliers=len(inl), tri_angle_deg=float(np.degrees(tvg.tri_angle)),
               forward_motion=float(abs(np.asarray(tvg.cam2_from_cam1.translation)[2])),
               points=int(np.sum(angles >= least_angle)))
    if out["inliers"] < least_inliers:
        out["failed"].append(f"{out['inliers']} inliers (at {ransac['max_error']:g} px; COLMAP needs >= "
                             f"{least_inliers})")
    if out["forward_motion"] >= max_forward:
        out["failed"].append(f"forward motion {out['forward_motion']:.2f} (COLMAP needs < {max_forward:g}: "
                             "the camera moved along its optical axis)")
    if out["tri_angle_deg"] <= least_angle:
        out["failed"].append(f"triangulation angle {out['tri_angle_deg']:.1f} deg (COLMAP needs > "
                             f"{least_angle:g} deg: the views are too close together for depth)")
    elif out["points"] < min_points:
        out["failed"].append(f"about {out['points']} points triangulated at >= {least_angle:g} deg (COLMAP "
                             f"needs >= {min_points})")
    return out


def initial_pair_report(database: Path, candidates: Sequence[tuple[int, int, int]], options: Mapping,
                        seed: int = 0, limit: int = 3) -> str:
    """Why the verified pairs with most inliers (up to ``limit``) could not start a model, in one
    line: COLMAP's initial-pair test re-run on each (:func:`initial_pair_test`), with a remedy."""
    tests = [initial_pair_test(database, a, b, options, seed) for a, b, _ in candidates[:limit]]
    first = tests[0]
    pair = f"{first['names'][0]} - {first['names'][1]} ({first['verified_inliers']} verified inliers)"
    if first["failed"]:
        why = f"the pair with most inliers, {pair}, fails COLMAP's initial-pair test: " + ", ".join(first["failed"])
    else:
        why = (f"the pair with most inliers, {pair}, passes COLMAP's initial-pair test ({first['inliers']} "
               f"inliers, triangulation angle {first['tri_angle_deg']:.1f} deg, about {first['points']} points) "
               "but COLMAP discarded the model it started there after bundle adjustment and point filtering")
    others = tests[1:]
    narrow = sum(any("triangulation angle" in f for f in t["failed"]) for t in others)
    few = sum(any("inliers (at" in f for f in t["failed"]) for t in others)
    if narrow or few:
        why += (f"; of the next {len(others)} pairs, {narrow} too narrow (triangulation angle), {few} with too few "
                "inliers")
    narrow_first = any("triangulation angle" in f for f in first["failed"])
    remedy = ("add views taken further apart (a wider baseline)" if narrow_first
              else "add images between the views, or give --camera-params")
    return f"{why}; {remedy}"
