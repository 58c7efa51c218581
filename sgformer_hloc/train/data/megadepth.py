"""MegaDepth pairs in LoFTR's format (scene_info npz + h5 depth), for depth-supervised training.

A scene_info file is either a pickled dict (LoFTR's index files, despite the ``.npz`` name) or a
real npz archive; both load with ``np.load(path, allow_pickle=True)``. Keys: ``image_paths``,
``depth_paths`` (relative to the data root; None for unused images), ``intrinsics`` (3x3, original
resolution), ``poses`` (4x4 world-to-camera) and ``pair_infos`` (``((idx0, idx1), overlap, ...)``).

Samples follow docs/data_contract.md: images resized so the longest side is ``img_resize`` (LoFTR: 640/840;
SGFormer: 832), sides floored to ``df``, zero-padded bottom-right to a square (multiple of 16) with
validity masks (resampling with ``images.resize_to``, area when shrinking as at inference; LoFTR
uses cv2's bilinear default); depth (key ``depth``) and K stay at the original resolution, ``scale0/1`` bridge the
frames; ``T_0to1 = T1 @ inv(T0)``.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Iterable, Sequence

import h5py
import numpy as np
import torch

from .common import PairDataset, read_gray, resize_pad

logger = logging.getLogger(__name__)

EXCLUDED_SCENES = ("0148",)  # SGFormer's (and LoFTR's test-overlap) exclusion


def load_scene_info(path: str | Path) -> dict[str, Any]:
    """Load a scene_info file (pickled dict or npz) as a plain dict."""
    obj = np.load(str(path), allow_pickle=True)
    if isinstance(obj, np.lib.npyio.NpzFile):
        with obj:
            return {k: obj[k] for k in obj.files}
    if isinstance(obj, np.ndarray) and obj.dtype == object and obj.shape == ():
        obj = obj.item()
    if not isinstance(obj, dict):
        raise ValueError(f"{path}: not a scene_info dict")
    return obj


def _resolve(root: Path, rel: str) -> Path:
    """``root/rel``, falling back to ``root/basename`` for flat sample folders."""
    p = root / rel
    return p if p.exists() else root / Path(rel).name


def read_depth(path: str | Path) -> np.ndarray:
    with h5py.File(path, "r") as f:
        return np.asarray(f["depth"], dtype=np.float32)


class MegaDepthPairs(PairDataset):
    """Pairs of one scene_info file whose overlap lies in (min_overlap, max_overlap]."""

    def __init__(self, root: str | Path, scene_info: str | Path, img_resize: int | None = 832,
                 df: int = 8, pad: bool = True, pad_to: int | None = None,
                 min_overlap: float = 0.0, max_overlap: float = 1.0, load_depth: bool = True,
                 dataset_name: str = "MegaDepth"):
        self.root = Path(root)
        self.scene_info_path = Path(scene_info)
        self.scene_id = self.scene_info_path.stem
        info = load_scene_info(scene_info)
        self.image_paths = list(info["image_paths"])
        self.depth_paths = list(info["depth_paths"])
        self.intrinsics = list(info["intrinsics"])
        self.poses = list(info["poses"])
        self.pairs = [(int(p[0][0]), int(p[0][1])) for p in info["pair_infos"]
                      if min_overlap < float(p[1]) <= max_overlap]
        self.img_resize, self.df, self.load_depth = img_resize, df, load_depth
        if pad:
            side = pad_to or img_resize
            if side is None:
                raise ValueError("pad=True needs img_resize or pad_to")
            self.pad_to = int(math.ceil(side / 16) * 16)
        else:
            self.pad_to = None
        self.dataset_name = dataset_name

    def __len__(self) -> int:
        return len(self.pairs)

    def _view(self, idx: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, str]:
        path = _resolve(self.root, self.image_paths[idx])
        image, mask, scale = resize_pad(read_gray(path), self.img_resize, self.df, self.pad_to)
        return image, mask, scale, self.image_paths[idx]

    def get(self, index: int, seed: int) -> dict[str, Any]:
        i0, i1 = self.pairs[index]
        image0, mask0, scale0, name0 = self._view(i0)
        image1, mask1, scale1, name1 = self._view(i1)
        T0 = np.asarray(self.poses[i0], dtype=np.float64)
        T1 = np.asarray(self.poses[i1], dtype=np.float64)
        T_0to1 = T1 @ np.linalg.inv(T0)
        sample = {
            "image0": image0, "image1": image1, "mask0": mask0, "mask1": mask1,
            "scale0": scale0, "scale1": scale1,
            "K0": torch.from_numpy(np.asarray(self.intrinsics[i0], dtype=np.float32)),
            "K1": torch.from_numpy(np.asarray(self.intrinsics[i1], dtype=np.float32)),
            "T_0to1": torch.from_numpy(T_0to1.astype(np.float32)),
            "T_1to0": torch.from_numpy(np.linalg.inv(T_0to1).astype(np.float32)),
            "dataset_name": self.dataset_name, "scene_id": self.scene_id,
            "pair_names": (name0, name1),
            "views_fixed": True,  # no pixel augmentation: stem maps cacheable (train/stem_cache.py)
        }
        if self.load_depth:
            sample["depth0"] = torch.from_numpy(read_depth(_resolve(self.root, self.depth_paths[i0])))
            sample["depth1"] = torch.from_numpy(read_depth(_resolve(self.root, self.depth_paths[i1])))
        return sample


def scene_info_files(index_dir: str | Path, list_file: str | Path | None = None,
                     exclude_scenes: Iterable[str] = EXCLUDED_SCENES) -> list[Path]:
    """The scene_info files of ``index_dir`` (all ``*.npz``, or the stems named in ``list_file``,
    LoFTR's ``train_list.txt``), minus those whose scene id (the part before the first ``_``) is in
    ``exclude_scenes``."""
    index_dir = Path(index_dir)
    if list_file is not None:
        stems = [s.strip() for s in Path(list_file).read_text().split() if s.strip()]
        files = [index_dir / (s if s.endswith(".npz") else f"{s}.npz") for s in stems]
    else:
        files = sorted(index_dir.glob("*.npz"))
    excluded = set(exclude_scenes)
    kept = [f for f in files if f.stem.split("_")[0] not in excluded]
    if len(kept) < len(files):
        logger.info("Excluded %d scene_info files of scenes %s", len(files) - len(kept), sorted(excluded))
    return kept


def build_megadepth(root: str | Path, index_dir: str | Path, list_file: str | Path | None = None,
                    exclude_scenes: Sequence[str] = EXCLUDED_SCENES, **kwargs: Any) -> list[MegaDepthPairs]:
    """One :class:`MegaDepthPairs` per scene_info file (the subsets of scene-balanced sampling)."""
    subsets = [MegaDepthPairs(root, f, **kwargs) for f in scene_info_files(index_dir, list_file, exclude_scenes)]
    subsets = [s for s in subsets if len(s) > 0]
    if not subsets:
        raise ValueError(f"No MegaDepth pairs under {index_dir} (list {list_file})")
    logger.info("MegaDepth: %d subsets, %d pairs", len(subsets), sum(len(s) for s in subsets))
    return subsets
