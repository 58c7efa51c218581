"""Image and depth file writers shared by the dataset-format writers (JPEG/PNG images, MegaDepth
depth h5)."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np


def write_image(path: str | Path, image: np.ndarray, quality: int = 95) -> None:
    """Write an RGB (or gray) uint8 image; JPEG quality ``quality``; creates parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise OSError(f"Could not write {path}")


def write_depth_h5(path: str | Path, depth: np.ndarray) -> None:
    """MegaDepth depth file: h5 dataset ``depth`` (float32, 0 = invalid)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        f.create_dataset("depth", data=np.asarray(depth, np.float32))
