"""HPatches format: random viewpoint homographies, writing ``i_``/``v_`` sequences
(``1.ppm .. 6.ppm``, ``H_1_k``) and whole datasets, and reading sequences back."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .. import geometry as geo
from .rendering import _sample_mipmapped, apply_photometric
from .textures import _rng, procedural_texture
from .world import Lighting

logger = logging.getLogger(__package__)  # the package's logger, shared by its modules (as before the split)


def random_homography(rng: np.random.Generator, width: int, height: int, difficulty: float) -> np.ndarray:
    """A viewpoint-like homography of an image of ``(width, height)`` (hloc frame), harder with
    ``difficulty`` in [0, 1]: rotation up to 30 deg, scale up to x/÷ 1.7, perspective corner shifts
    up to 18 % of the size, a small translation. Keeps most of the image in view."""
    c = np.array([(width - 1) / 2, (height - 1) / 2])
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)
    for _ in range(100):
        ang = np.deg2rad(rng.uniform(-30, 30) * difficulty)
        s = np.exp(rng.uniform(-1, 1) * np.log(1.7) * difficulty)
        Rs = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        dst = (corners - c) @ Rs.T + c
        dst += rng.uniform(-1, 1, (4, 2)) * 0.18 * difficulty * min(width, height)
        dst += rng.uniform(-1, 1, 2) * 0.08 * difficulty * np.array([width, height])
        H = cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32)).astype(np.float64)
        # keep it orientation-preserving, convex, and with >= 45 % of image k covered by image 1
        if cv2.isContourConvex(dst.astype(np.float32)) and np.linalg.det(H[:2, :2]) > 0:
            back = geo.warp_points_homography(np.array([[x, y] for x in np.linspace(0, width - 1, 9)
                                                        for y in np.linspace(0, height - 1, 9)]), np.linalg.inv(H))
            inside = (back[:, 0] >= 0) & (back[:, 0] <= width - 1) & (back[:, 1] >= 0) & (back[:, 1] <= height - 1)
            if inside.mean() >= 0.45:
                return H / H[2, 2]
    raise RuntimeError("Could not sample a valid homography")


def _warp_source(source_pyramid: list[np.ndarray], P: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Sample a source image through P (output pixel -> source pixel), mip-mapped, reflected border."""
    w, h = size
    mask = np.ones((h, w), bool)
    return _sample_mipmapped(source_pyramid, P, size, mask, cv2.BORDER_REFLECT_101).reshape(h, w, 3)


def write_hpatches_sequence(folder: str | Path, kind: str, rng: np.random.Generator | int | None = 0,
                            image_size: tuple[int, int] = (320, 240), source: np.ndarray | None = None,
                            num_images: int = 6, viewpoint_noise: float = 1.0) -> Path:
    """Write one HPatches sequence: ``1.ppm .. 6.ppm`` and ``H_1_2 .. H_1_6``.

    Args:
        folder: the sequence folder (its name should start with ``i_`` or ``v_``).
        kind: ``"i"`` (illumination: same view, ``H = I``, lighting changes) or ``"v"`` (viewpoint:
            random homographies of increasing difficulty, mild sensor noise only).
        source: an RGB image to use as the scene (it is resampled; at least ``image_size`` is best);
            default: a procedural texture.
        image_size: (width, height) of every image.

    ``H_1_k`` (plain text, ``np.loadtxt``) maps image-1 pixels to image-k pixels in the pixel-centre-
    at-integer frame of ``cv2.warpPerspective``: ``warpPerspective(img1, H_1_k, size)`` reproduces
    image k wherever image 1 sees the scene (up to interpolation and the photometric changes).
    """
    if kind not in ("i", "v"):
        raise ValueError(f"kind must be 'i' or 'v', got {kind!r}")
    rng = _rng(rng)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    w, h = image_size
    if source is None:
        source = procedural_texture(rng, 2 * h, 2 * w, "mixed")
    pyramid = [source.astype(np.float32) / 255.0]
    while min(pyramid[-1].shape[:2]) >= 16:
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    sh, sw = source.shape[:2]
    # image 1 = the centre of the source, which it covers whole ("i") or half of ("v", leaving margins
    # for the other views); sigma = source pixels per image pixel (mip-mapped if > 1)
    sigma = min(sw / w, sh / h) * (0.5 if kind == "v" else 1.0)
    P1 = geo.pixel_shift_homography((sw - 1) / 2, (sh - 1) / 2) @ np.diag([sigma, sigma, 1.0]) \
        @ geo.pixel_shift_homography(-(w - 1) / 2, -(h - 1) / 2)
    base = _warp_source(pyramid, P1, (w, h))
    noise = Lighting(noise_std=viewpoint_noise, seed=int(rng.integers(2**31)))
    cv2.imwrite(str(folder / "1.ppm"), cv2.cvtColor(apply_photometric(None, noise, linear=base), cv2.COLOR_RGB2BGR))
    for k in range(2, num_images + 1):
        if kind == "i":
            H = np.eye(3)
            light = Lighting.illumination_change(rng, strength=0.5 + 0.5 * (k - 1) / (num_images - 1))
            image = apply_photometric(None, light, linear=base)
        else:
            H = random_homography(rng, w, h, difficulty=(k - 1) / (num_images - 1))
            noise = Lighting(noise_std=viewpoint_noise, seed=int(rng.integers(2**31)))
            image = apply_photometric(None, noise, linear=_warp_source(pyramid, P1 @ np.linalg.inv(H), (w, h)))
        cv2.imwrite(str(folder / f"{k}.ppm"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        np.savetxt(folder / f"H_1_{k}", H, fmt="%.12g")
    return folder


def write_hpatches_dataset(root: str | Path, num_illumination: int = 2, num_viewpoint: int = 2,
                           image_size: tuple[int, int] = (320, 240), seed: int = 0,
                           textures: Sequence[np.ndarray] | None = None) -> list[Path]:
    """Write ``i_synthNNN`` and ``v_synthNNN`` sequences under ``root`` (HPatches-sequences-release layout).

    ``textures`` (e.g. :func:`load_textures` of a photo folder) are used as scenes in turn instead
    of procedural textures. Returns the sequence folders.
    """
    rng = np.random.default_rng(seed)
    folders = []
    for kind, count in (("i", num_illumination), ("v", num_viewpoint)):
        for n in range(count):
            src = textures[(len(folders)) % len(textures)] if textures else None
            folders.append(write_hpatches_sequence(Path(root) / f"{kind}_synth{n:03d}", kind,
                                                   np.random.default_rng(rng.integers(2**63)), image_size, src))
    logger.info("Wrote %d HPatches-format sequences to %s", len(folders), root)
    return folders


def read_hpatches_sequence(folder: str | Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Read an HPatches sequence: RGB images ``[1.ppm, ...]`` and ``[I, H_1_2, ...]``."""
    folder = Path(folder)
    images, Hs = [], [np.eye(3)]
    for k in range(1, 100):
        path = folder / f"{k}.ppm"
        if not path.exists():
            break
        images.append(cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
        if k > 1:
            Hs.append(np.loadtxt(folder / f"H_1_{k}"))
    return images, Hs
