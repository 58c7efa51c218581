"""Homography pairs from any folder of images, with HPatches-like viewpoint and illumination changes.

Each sample picks a source image and renders two square views of side ``size``:

- view A is an axis-aligned square crop (``crop`` = its side as a fraction of the source's short
  side), fully inside the source, resized to ``size``;
- view B warps the same crop's corners by an in-plane rotation (``rotation_deg``), a zoom
  (``scale``, log-uniform), a shift (``translation``) and independent corner jitter
  (``perspective``, fraction of the crop side): HPatches ``v_``-like viewpoint changes;
- each view then gets its own illumination change (HPatches ``i_``-like): gamma, brightness,
  contrast, per-channel colour gains, synthetic soft shadows, Gaussian blur and noise; converted to
  gray after the colour change;
- with probability ``swap`` the views are exchanged, so either image can be the distorted one.

``H_0to1`` maps image-0 pixels to image-1 pixels (both in the output frame, pixel centres at integer
coordinates, as ``cv2.warpPerspective`` uses them); it is exact because both views are warps of one
source with known matrices. Pixels of view B that fall outside the source are black; they have no
ground truth (their source point is outside view A). Masks are all True, scales 1.
Every random choice comes from the sample seed (see ``common.BalancedSampler``).
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch

from ...images import read_image
from .common import PairDataset, sample_rng
from .constants import IMAGE_EXTENSIONS

logger = logging.getLogger(__name__)

DEFAULT_VIEWPOINT: dict[str, Any] = {
    "crop": (0.6, 1.0),
    "rotation_deg": 30.0,
    "scale": (0.75, 1.35),
    "translation": 0.1,
    "perspective": 0.15,
}
DEFAULT_ILLUMINATION: dict[str, Any] = {
    "p": 0.9,  # probability that a view gets a photometric change at all
    "gamma": (0.6, 1.7),
    "brightness": 0.15,
    "contrast": (0.6, 1.4),
    "color": 0.15,
    "shadow_p": 0.3,
    "shadow_strength": (0.35, 0.75),
    "blur_p": 0.3,
    "blur_sigma": (0.3, 1.5),
    "noise_std": (0.0, 0.03),
}


def list_images(folder: str | Path) -> list[Path]:
    """Image files of ``folder`` (recursive, sorted)."""
    folder = Path(folder)
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file())
    if not files:
        raise ValueError(f"No images in {folder}")
    return files


def _loguniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(np.exp(rng.uniform(np.log(lo), np.log(hi))))


def sample_views(rng: np.random.Generator, src_hw: tuple[int, int], size: int,
                 conf: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """Random source->view matrices (H_a, H_b), each mapping source pixels to a size x size view."""
    h, w = src_hw
    c = min(h, w) * rng.uniform(*conf["crop"])
    x0, y0 = rng.uniform(0, w - c), rng.uniform(0, h - c)
    quad = np.array([[x0, y0], [x0 + c, y0], [x0 + c, y0 + c], [x0, y0 + c]], dtype=np.float64)
    dst = np.array([[0, 0], [size, 0], [size, size], [0, size]], dtype=np.float64) - 0.5
    H_a = cv2.getPerspectiveTransform((quad - 0.5).astype(np.float32), dst.astype(np.float32))

    centre = quad.mean(0)
    theta = np.deg2rad(rng.uniform(-conf["rotation_deg"], conf["rotation_deg"]))
    zoom = _loguniform(rng, *conf["scale"])
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    quad_b = (quad - centre) @ R.T / zoom + centre
    quad_b += rng.uniform(-conf["translation"], conf["translation"], 2) * c
    quad_b += rng.uniform(-conf["perspective"], conf["perspective"], (4, 2)) * c / zoom
    H_b = cv2.getPerspectiveTransform((quad_b - 0.5).astype(np.float32), dst.astype(np.float32))
    return H_a, H_b


def _shadow(rng: np.random.Generator, size: int, strength: float) -> np.ndarray:
    """Multiplicative soft shadow map (size, size): a random polygon darkened by ``strength``."""
    n = int(rng.integers(3, 8))
    centre = rng.uniform(0.2, 0.8, 2) * size
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    radii = rng.uniform(0.15, 0.6, n) * size
    pts = np.stack([centre[0] + radii * np.cos(angles), centre[1] + radii * np.sin(angles)], -1)
    mask = np.zeros((size, size), np.float32)
    cv2.fillPoly(mask, [pts.round().astype(np.int32)], 1.0)
    k = int(size * rng.uniform(0.02, 0.1)) * 2 + 1
    mask = cv2.GaussianBlur(mask, (k, k), 0)
    return 1.0 - strength * mask


def photometric(rng: np.random.Generator, rgb: np.ndarray, conf: Mapping[str, Any]) -> np.ndarray:
    """Illumination change of an RGB float [0, 1] (H, W, 3) view -> gray float32 (H, W) in [0, 1]."""
    img = rgb
    if rng.uniform() < conf["p"]:
        img = img * rng.uniform(1 - conf["color"], 1 + conf["color"], 3)[None, None].astype(np.float32)
        img = np.clip(img, 0, 1) ** _loguniform(rng, *conf["gamma"])
        mean = img.mean()
        img = (img - mean) * rng.uniform(*conf["contrast"]) + mean
        img = img + rng.uniform(-conf["brightness"], conf["brightness"])
        if rng.uniform() < conf["shadow_p"]:
            img = img * _shadow(rng, img.shape[0], rng.uniform(*conf["shadow_strength"]))[..., None]
    gray = cv2.cvtColor(np.clip(img, 0, 1).astype(np.float32), cv2.COLOR_RGB2GRAY)
    if rng.uniform() < conf["p"]:
        if rng.uniform() < conf["blur_p"]:
            gray = cv2.GaussianBlur(gray, (0, 0), rng.uniform(*conf["blur_sigma"]))
        std = rng.uniform(*conf["noise_std"])
        if std > 0:
            gray = gray + rng.normal(0, std, gray.shape).astype(np.float32)
    return np.clip(gray, 0, 1).astype(np.float32)


class HomographyPairs(PairDataset):
    """Synthetic homography pairs from ``images`` (a folder or a list of files), see module doc.

    ``pairs_per_image`` sets the subset length (``len = n_images * pairs_per_image``); index k uses
    image ``k % n_images`` and the sample seed for everything random. ``fixed_seed`` replaces the
    sample seed (every draw of an image gives the same pair: overfitting / debugging).
    """

    def __init__(self, images: str | Path | Sequence[str | Path], size: int = 320,
                 pairs_per_image: int = 1, viewpoint: Mapping[str, Any] | None = None,
                 illumination: Mapping[str, Any] | None = None, swap: float = 0.5,
                 source_side: float = 1.5, cache_size: int = 64, fixed_seed: int | None = None,
                 dataset_name: str = "homography"):
        if size % 16:
            raise ValueError(f"size must be a multiple of 16 (got {size})")
        self.files = list_images(images) if isinstance(images, (str, Path)) else [Path(p) for p in images]
        self.size, self.pairs_per_image, self.swap = int(size), int(pairs_per_image), float(swap)
        self.viewpoint = _merge(DEFAULT_VIEWPOINT, viewpoint, "viewpoint")
        self.illumination = _merge(DEFAULT_ILLUMINATION, illumination, "illumination")
        self.source_side, self.cache_size, self.fixed_seed = source_side, cache_size, fixed_seed
        self.dataset_name = dataset_name
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()

    def __len__(self) -> int:
        return len(self.files) * self.pairs_per_image

    def source(self, k: int) -> np.ndarray:
        """RGB float32 source image k, short side scaled to ``source_side * size`` (cached)."""
        if k in self._cache:
            self._cache.move_to_end(k)
            return self._cache[k]
        img = read_image(self.files[k], grayscale=False)
        h, w = img.shape[:2]
        s = self.source_side * self.size / min(h, w)
        if s < 1:
            img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        img = img.astype(np.float32) / 255.0
        self._cache[k] = img
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return img

    def get(self, index: int, seed: int) -> dict[str, Any]:
        seed = seed if self.fixed_seed is None else self.fixed_seed
        rng = sample_rng(seed)
        k = index % len(self.files)
        src = self.source(k)
        H_a, H_b = sample_views(rng, src.shape[:2], self.size, self.viewpoint)
        views = [cv2.warpPerspective(src, H, (self.size, self.size), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0) for H in (H_a, H_b)]
        grays = [photometric(rng, v, self.illumination) for v in views]
        H = H_b @ np.linalg.inv(H_a)
        if rng.uniform() < self.swap:
            grays, H = grays[::-1], np.linalg.inv(H)
        H = H / H[2, 2]
        S = self.size
        name = self.files[k].name
        return {
            "image0": torch.from_numpy(grays[0])[None], "image1": torch.from_numpy(grays[1])[None],
            "mask0": torch.ones(S, S, dtype=torch.bool), "mask1": torch.ones(S, S, dtype=torch.bool),
            "scale0": torch.ones(2), "scale1": torch.ones(2),
            "H_0to1": torch.from_numpy(H.astype(np.float32)),
            "dataset_name": self.dataset_name,
            "pair_names": (f"{name}#{seed}/0", f"{name}#{seed}/1"),
        }


def _merge(defaults: Mapping[str, Any], conf: Mapping[str, Any] | None, what: str) -> dict[str, Any]:
    unknown = set(conf or {}) - set(defaults)
    if unknown:
        raise ValueError(f"Unknown {what} options: {sorted(unknown)}")
    return {**defaults, **(conf or {})}
