"""Image reading and preprocessing shared by the model API, dense matching and the pipelines."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F


class ImageError(RuntimeError):
    """An image that is missing, unreadable or not an image."""


#: the shortest side (px, after resizing) an image may have: SGFormer matches on an 8-px coarse
#: grid with 5x5 fine windows, so a side of fewer than 4 cells gives no match worth keeping (a
#: 20000x300 panorama at resize_max 1024 becomes 1024x15)
MIN_SIDE = 32
RESIZE_MAX_HELP = "longest image side in px (images are never upscaled); 0 or 'none': no resizing"


def check_resize_max(value: int | None) -> int | None:
    """One meaning of ``resize_max`` everywhere (hloc's): the longest side in px, images are never
    upscaled; None or 0 means no resizing. Negative values are refused (ValueError)."""
    if value is None:
        return None
    if isinstance(value, bool) or int(value) != value:
        raise ValueError(f"resize_max must be a whole number of pixels, 0 or None, not {value!r}")
    if value < 0:
        raise ValueError(f"resize_max must be >= 0 (0 or None: no resizing), not {value}")
    return int(value) or None


def parse_resize_max(text: str) -> int:
    """argparse ``type`` of every ``--resize-max``: an integer >= 0; 0 or 'none' (returned as 0)
    mean no resizing, so that a given value is never mistaken for "the default"."""
    import argparse  # only the CLIs parse

    if text.strip().lower() == "none":
        return 0
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"an integer >= 0 or 'none', not {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0 (0 or 'none': no resizing), not {value}")
    return value


def size_problem(width: int, height: int, resized: tuple[int, int], resize_max: int | None) -> str | None:
    """Why an image of (width, height) px, resized to ``resized`` (W, H), is too small to match."""
    if min(width, height, *resized) < MIN_SIDE:
        return (f"too small: {width}x{height} px, {resized[0]}x{resized[1]} px after resizing "
                f"(resize_max {resize_max}); the shorter side must be at least {MIN_SIDE} px")
    return None


def as_image_array(image: np.ndarray, name: str = "image") -> np.ndarray:
    """An array image as uint8 gray (H, W) or RGB (H, W, 3), or one clear ValueError.

    Accepted: uint8; floats in [0, 255], or in [0, 1] when the maximum is at most 1 (scaled by
    255); other integer types within [0, 255]. Shapes: (H, W), (H, W, 1) (gray), (H, W, 3) (RGB)
    and (H, W, 4) (RGBA, alpha dropped). Empty, two-channel, NaN or out-of-range images are refused.
    """
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] in (1, 3, 4):
        a = a[..., 0] if a.shape[2] == 1 else a[..., :3]
    elif a.ndim != 2:
        raise ValueError(f"{name} has shape {a.shape}: expected (H, W) gray, (H, W, 1), (H, W, 3) RGB "
                         "or (H, W, 4) RGBA")
    if a.size == 0:
        raise ValueError(f"{name} is empty (shape {np.asarray(image).shape})")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if a.dtype.kind not in "fiub":
        raise ValueError(f"{name} has dtype {a.dtype}: expected uint8 or a float / integer array")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{name} holds NaN or infinite values")
    lo, hi = float(a.min()), float(a.max())
    if lo < 0 or hi > 255:
        raise ValueError(f"{name} ({a.dtype}) has values in [{lo:g}, {hi:g}]: expected [0, 255] "
                         "(or [0, 1] for floats)")
    if a.dtype.kind == "f" and hi <= 1.0:
        a = a * 255.0
    return np.clip(np.rint(a), 0, 255).astype(np.uint8)


def read_image(path: str | Path, grayscale: bool = True) -> np.ndarray:
    """Read an image as uint8, (H, W) if ``grayscale`` else (H, W, 3) RGB.

    EXIF orientation is ignored, as COLMAP's (and pycolmap's) image reader ignores it, so that
    keypoints land in the same pixel frame as the COLMAP database. 16-bit images are scaled to
    8 bits, alpha is dropped, palette images are expanded (OpenCV decodes those to BGR).
    """
    path = Path(path)
    if not path.is_file():
        raise ImageError(f"Image not found: {path}")
    flags = cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION
    data = np.fromfile(str(path), dtype=np.uint8)  # np.fromfile handles unicode paths
    image = cv2.imdecode(data, flags) if data.size else None
    if image is None:
        raise ImageError(f"Cannot decode image (corrupt or unsupported format): {path}")
    if image.dtype == np.uint16:
        image = (image.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif image.dtype != np.uint8:
        image = cv2.normalize(image.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if grayscale:
        return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB) if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 RGB (H, W, 3) or gray (H, W) -> gray (H, W)."""
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return image


def resize_to(image: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """Resize with area interpolation when shrinking (hloc's ``cv2_area``), linear otherwise."""
    w, h = size_wh
    if (image.shape[1], image.shape[0]) == (w, h):
        return image
    shrink = w < image.shape[1] and h < image.shape[0]
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resized_size(width: int, height: int, resize_max: int | None = None, dfactor: int = 1,
                 short_side: int | None = None) -> tuple[int, int]:
    """Target (W, H): longest side capped at ``resize_max`` (never upscaled) or the shorter side
    set to ``short_side`` (if larger), then both sides floored to a multiple of ``dfactor``;
    ``resize_max`` None or 0: no cap (:func:`check_resize_max`)."""
    resize_max = check_resize_max(resize_max)
    scale = 1.0
    if resize_max is not None and max(width, height) > resize_max:
        scale = resize_max / max(width, height)
    if short_side is not None and min(width, height) > short_side:
        scale = short_side / min(width, height)
    w, h = round(width * scale), round(height * scale)
    w, h = max(dfactor, w // dfactor * dfactor), max(dfactor, h // dfactor * dfactor)
    return w, h


def image_to_tensor(image: np.ndarray) -> torch.Tensor:
    """uint8 (H, W) or (H, W, 3) -> float (1, C, H, W) in [0, 1]."""
    t = torch.from_numpy(np.ascontiguousarray(image)).float() / 255.0
    t = t[None] if t.ndim == 2 else t.permute(2, 0, 1)
    return t[None]


def resize_tensor(image: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    """Antialiased bilinear resize of a (B, C, H, W) tensor (our stand-in for torchvision's)."""
    if tuple(image.shape[-2:]) == tuple(size_hw):
        return image
    return F.interpolate(image, size=size_hw, mode="bilinear", align_corners=False, antialias=True)
