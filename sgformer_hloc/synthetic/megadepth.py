"""MegaDepth format: raw scenes (images, depth h5, COLMAP sparse model), LoFTR scene_info files
and whole LoFTR-layout datasets of town-square scenes with overlap-binned pair lists."""

from __future__ import annotations

import logging
import pickle
from pathlib import Path
from typing import Sequence

import numpy as np

from .files import write_depth_h5, write_image
from .overlap import overlap_matrix
from .reconstruction import build_reconstruction
from .rendering import Render, render_views
from .scenes import scattered_cameras, town_square
from .world import Camera, Lighting, World

logger = logging.getLogger(__package__)  # the package's logger, shared by its modules (as before the split)

MEGADEPTH_IMAGE_DIR = "Undistorted_SfM/{scene}/images"
MEGADEPTH_DEPTH_DIR = "phoenix/S6/zl548/MegaDepth_v1/{scene}/dense0/depths"
MEGADEPTH_SPARSE_DIR = "Undistorted_SfM/{scene}/sparse"


def write_megadepth_raw_scene(root: str | Path, scene: str, world: World, cameras: Sequence[Camera],
                              lightings: Sequence[Lighting | None] | None = None, supersample: int = 2,
                              point_stride: int = 16, renders: Sequence[Render] | None = None) -> dict:
    """Write a scene as MegaDepth's raw material, for tools that build scene_info indices:
    images ``Undistorted_SfM/<scene>/images/<name>.jpg``, a COLMAP sparse model
    ``Undistorted_SfM/<scene>/sparse/{cameras,images,points3D}.bin`` (PINHOLE, image names = file
    names) and depth maps ``phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/<stem>.h5``.

    Returns a dict with the folders, the image names and the renders.
    """
    root = Path(root)
    renders = list(renders) if renders is not None else render_views(world, cameras, lightings, supersample)
    names = [f"{c.name or f'{scene}_{i:05d}'}.jpg" for i, c in enumerate(cameras)]
    image_dir = root / MEGADEPTH_IMAGE_DIR.format(scene=scene)
    depth_dir = root / MEGADEPTH_DEPTH_DIR.format(scene=scene)
    for name, r in zip(names, renders):
        write_image(image_dir / name, r.image)
        write_depth_h5(depth_dir / (Path(name).stem + ".h5"), r.depth)
    sparse = root / MEGADEPTH_SPARSE_DIR.format(scene=scene)
    sparse.mkdir(parents=True, exist_ok=True)
    rec = build_reconstruction(cameras, names, [r.depth for r in renders], [r.image for r in renders],
                               "PINHOLE", point_stride)
    rec.write(str(sparse))
    return {"image_dir": image_dir, "depth_dir": depth_dir, "sparse_dir": sparse, "names": names, "renders": renders}


def write_scene_info(path: str | Path, image_paths: Sequence[str], depth_paths: Sequence[str],
                     intrinsics: Sequence[np.ndarray], poses: Sequence[np.ndarray],
                     pair_infos: Sequence[tuple], keep_unused: bool = False) -> Path:
    """Write a LoFTR scene_info file: a *pickled dict* (not a zip), which ``np.load(path,
    allow_pickle=True)`` returns as a plain dict, like the released MegaDepth indices.

    Keys: ``image_paths``, ``depth_paths`` (object arrays of str, relative to the data root),
    ``intrinsics`` (object array of 3x3 float64), ``poses`` (object array of 4x4 world-to-camera
    float64), ``pair_infos`` (list of ``(int64 array([i0, i1]), float64 overlap, float64 (4,))``).
    As in the released files, entries of images used by no pair are ``None`` unless ``keep_unused``.
    """
    n = len(image_paths)
    used = set(int(i) for p in pair_infos for i in p[0]) if not keep_unused else set(range(n))
    arrays = {k: np.empty(n, dtype=object) for k in ("image_paths", "depth_paths", "intrinsics", "poses")}
    for i in range(n):
        if i in used:
            arrays["image_paths"][i] = str(image_paths[i])
            arrays["depth_paths"][i] = str(depth_paths[i])
            arrays["intrinsics"][i] = np.asarray(intrinsics[i], np.float64)
            arrays["poses"][i] = np.asarray(poses[i], np.float64)
    info = {**arrays, "pair_infos": [(np.asarray(p[0], np.int64), np.float64(p[1]), np.asarray(p[2], np.float64))
                                     for p in pair_infos]}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(info, f, protocol=4)
    return path


def write_megadepth_scene(root: str | Path, scene: str, world: World, cameras: Sequence[Camera],
                          index_dir: str | Path, lightings: Sequence[Lighting | None] | None = None,
                          bins: Sequence[tuple[float, float]] = ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7)),
                          pairs_per_bin: int = 300, supersample: int = 2, write_sparse: bool = False,
                          seed: int = 0) -> dict:
    """Render a scene into LoFTR's MegaDepth layout and write one scene_info per overlap bin.

    Writes images and depth under ``root`` (see :func:`write_megadepth_raw_scene`; the sparse model
    only with ``write_sparse``) and ``index_dir/<scene>_<lo>_<hi>.npz`` with up to
    ``pairs_per_bin`` pairs whose overlap (:func:`overlap_matrix`) lies in ``[lo, hi)``.

    Returns a dict: ``npz_paths`` (list), ``overlaps`` (n, n), ``names``, ``renders``.
    """
    root, index_dir = Path(root), Path(index_dir)
    rng = np.random.default_rng(seed)
    renders = render_views(world, cameras, lightings, supersample)
    names = [f"{c.name or f'{scene}_{i:05d}'}.jpg" for i, c in enumerate(cameras)]
    if write_sparse:
        write_megadepth_raw_scene(root, scene, world, cameras, renders=renders)
    else:
        for name, r in zip(names, renders):
            write_image(root / MEGADEPTH_IMAGE_DIR.format(scene=scene) / name, r.image)
            write_depth_h5(root / MEGADEPTH_DEPTH_DIR.format(scene=scene) / (Path(name).stem + ".h5"), r.depth)
    overlaps, central = overlap_matrix(cameras, [r.depth for r in renders])
    image_paths = [f"{MEGADEPTH_IMAGE_DIR.format(scene=scene)}/{n}" for n in names]
    depth_paths = [f"{MEGADEPTH_DEPTH_DIR.format(scene=scene)}/{Path(n).stem}.h5" for n in names]
    npz_paths = []
    iu, ju = np.triu_indices(len(cameras), 1)
    for lo, hi in bins:
        sel = np.nonzero((overlaps[iu, ju] >= lo) & (overlaps[iu, ju] < hi))[0]
        if len(sel) == 0:
            logger.warning("Scene %s: no pair with overlap in [%.1f, %.1f)", scene, lo, hi)
            continue
        sel = rng.permutation(sel)[:pairs_per_bin]
        pairs = [(np.array([iu[s], ju[s]]), overlaps[iu[s], ju[s]], central[iu[s], ju[s]]) for s in sel]
        npz_paths.append(write_scene_info(index_dir / f"{scene}_{lo:.1f}_{hi:.1f}.npz", image_paths, depth_paths,
                                          [c.K for c in cameras], [c.T_w2c for c in cameras], pairs))
        logger.info("Scene %s bin [%.1f, %.1f): %d pairs", scene, lo, hi, len(pairs))
    return {"npz_paths": npz_paths, "overlaps": overlaps, "names": names, "renders": renders}


def write_megadepth_dataset(root: str | Path, num_scenes: int = 1, num_images: int = 24,
                            image_size: tuple[int, int] = (320, 240), seed: int = 0,
                            index_dir: str | Path | None = None, list_name: str = "megadepth_test_1500.txt",
                            pairs_per_bin: int = 300, texel_size: float = 0.05, supersample: int = 2,
                            bins: Sequence[tuple[float, float]] = ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7)),
                            write_sparse: bool = False) -> dict:
    """Write town-square scenes ``9000, 9001, ...`` in LoFTR's MegaDepth layout.

    ``root`` is the data root (``Undistorted_SfM/``, ``phoenix/...``); the scene_info files and the
    list file (one npz stem per line, as ``megadepth_test_1500.txt``) go to ``index_dir`` (default
    ``root/megadepth_test_1500_scene_info``). Returns ``root``, ``index_dir``, ``list_path``,
    ``npz_paths`` and per-scene ``worlds`` and ``cameras``.
    """
    root = Path(root)
    index_dir = Path(index_dir) if index_dir is not None else root / "megadepth_test_1500_scene_info"
    rng = np.random.default_rng(seed)
    npz_paths, worlds, cameras = [], [], []
    for s in range(num_scenes):
        scene = f"{9000 + s:04d}"
        world = town_square(int(rng.integers(2**31)), texel_size=texel_size)
        cams = scattered_cameras(rng, world, num_images, image_size, prefix=f"{scene}_")
        lights = [Lighting.day(rng, 0.6) for _ in cams]
        out = write_megadepth_scene(root, scene, world, cams, index_dir, lights, bins, pairs_per_bin,
                                    supersample, write_sparse, seed=int(rng.integers(2**31)))
        npz_paths += out["npz_paths"]
        worlds.append(world)
        cameras.append(cams)
    list_path = index_dir / list_name
    list_path.parent.mkdir(parents=True, exist_ok=True)
    list_path.write_text("\n".join(p.stem for p in npz_paths))  # no trailing newline, as the original
    return {"root": root, "index_dir": index_dir, "list_path": list_path, "npz_paths": npz_paths,
            "worlds": worlds, "cameras": cameras}
