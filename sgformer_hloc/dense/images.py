"""The images of a dense-matching run: hloc's preprocessing (without torchvision), the pair
dataset its DataLoader decodes in workers, and the check of every image before a run starts."""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from ..confs import PREPROCESSING_DEFAULTS
from ..images import (ImageError, check_resize_max, read_image, resize_tensor, resized_size,
                      size_problem)
from .base import DenseMatchingError, Pair


def preprocess(image: np.ndarray, conf: dict) -> tuple[torch.Tensor, np.ndarray]:
    """uint8 (H, W[, 3]) -> float (1, C, H', W') in [0, 1] and scale (W/W', H/H') (float64).

    hloc's rule: cv2 INTER_AREA to ``round(side * resize_max / max side)`` (never upscale), then an
    antialiased bilinear resize to sides floored to a multiple of ``dfactor``.
    """
    h, w = image.shape[:2]
    img = image.astype(np.float32, copy=False)
    resize_max = check_resize_max(conf.get("resize_max"))
    if resize_max and resize_max / max(w, h) < 1.0:
        s = resize_max / max(w, h)
        img = cv2.resize(img, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_AREA)
    tensor = torch.from_numpy(np.ascontiguousarray(img)) / 255.0
    tensor = tensor[None, None] if tensor.ndim == 2 else tensor.permute(2, 0, 1)[None]
    dfactor = int(conf.get("dfactor", 16))
    hh, ww = tensor.shape[-2:]
    size = (max(dfactor, hh // dfactor * dfactor), max(dfactor, ww // dfactor * dfactor))
    tensor = resize_tensor(tensor, size).contiguous()
    return tensor, np.array([w / size[1], h / size[0]], dtype=np.float64)


class PairDataset(torch.utils.data.Dataset):
    """Decodes and resizes the two images of a pair (in DataLoader workers); small per-worker
    cache, so consecutive pairs that share an image read it once."""

    def __init__(self, image_dir: Path, pairs: Sequence[Pair], conf: dict, cache_size: int = 4):
        self.image_dir = Path(image_dir)
        self.pairs = list(pairs)
        self.conf = {**PREPROCESSING_DEFAULTS, **conf}
        self.cache: OrderedDict[str, tuple[torch.Tensor, np.ndarray]] = OrderedDict()
        self.cache_size = cache_size

    def __len__(self) -> int:
        return len(self.pairs)

    def load(self, name: str) -> tuple[torch.Tensor, np.ndarray]:
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        image = read_image(self.image_dir / name, grayscale=self.conf["grayscale"])
        item = preprocess(image, self.conf)
        self.cache[name] = item
        if len(self.cache) > self.cache_size:
            self.cache.popitem(last=False)
        return item

    def __getitem__(self, idx: int) -> dict:
        name0, name1 = self.pairs[idx]
        (image0, scale0), (image1, scale1) = self.load(name0), self.load(name1)
        return {"index": idx, "image0": image0, "image1": image1, "scale0": scale0,
                "scale1": scale1}

def worker_init(_: int) -> None:
    """A decoding worker (spawned): one OpenCV and one torch thread, so workers do not
    oversubscribe the cores the main process computes on."""
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def default_num_workers() -> int:
    """DataLoader workers fitted to the machine: one core is left to each process on the node
    (torchrun's ``LOCAL_WORLD_SIZE``), at least 1, at most 8."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    local = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    return max(1, min(8, cores // local - 1))


def _size_problem(width: int, height: int, preprocessing: dict, max_cells: int | None) -> str | None:
    """Why an image of (width, height) px cannot be matched after ``preprocessing``, or None."""
    resize_max = check_resize_max(preprocessing.get("resize_max"))
    w, h = resized_size(width, height, resize_max, int(preprocessing.get("dfactor", 16)))
    small = size_problem(width, height, (w, h), resize_max)
    if small:
        return small
    cells = (w // 8) * (h // 8)
    if max_cells is not None and cells > max_cells:
        return (f"too large: {width}x{height} px, {w}x{h} px after resizing (resize_max {resize_max}) give {cells} coarse cells, above the model's "
                f"max_coarse_tokens={max_cells} (set a smaller resize_max)")
    return None


def check_images(image_dir: Path, names: Iterable[str], num_threads: int = 1, *,
                 preprocessing: dict | None = None, max_cells: int | None = None
                 ) -> dict[str, tuple[int, int]]:
    """Decode every image once; raise one :class:`DenseMatchingError` listing all bad ones.

    With ``preprocessing`` (a conf's) an image is also bad when its resized size is below
    :data:`sgformer_hloc.images.MIN_SIDE` or gives more than ``max_cells`` coarse cells (the model would refuse it in
    the middle of the run). Returns {name: (W, H)}.
    """
    image_dir = Path(image_dir)
    names = sorted(set(names))

    def check(name: str) -> tuple[str, Any]:
        path = image_dir / name
        if not path.exists():
            return name, "missing"
        try:
            image = read_image(path, grayscale=True)
        except (ImageError, OSError, ValueError, cv2.error) as err:
            return name, f"unreadable ({err})"
        size = (image.shape[1], image.shape[0])
        problem = None if preprocessing is None else _size_problem(*size, preprocessing, max_cells)
        return name, problem or size

    if num_threads > 1 and len(names) > 1:
        with ThreadPoolExecutor(num_threads) as pool:
            results = list(pool.map(check, names))
    else:
        results = [check(n) for n in names]
    bad = [(n, r) for n, r in results if isinstance(r, str)]
    if bad:
        lines = "\n".join(f"  {n}: {r}" for n, r in bad[:50])
        more = f"\n  ... and {len(bad) - 50} more" if len(bad) > 50 else ""
        raise DenseMatchingError(
            f"{len(bad)} of {len(names)} images of the pairs cannot be used (image_dir = "
            f"{image_dir}); nothing was matched:\n{lines}{more}")
    return dict(results)

