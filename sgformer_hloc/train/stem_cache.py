"""The training-side cache of a frozen stem's maps (model/stem.py): each training photo's map is
computed once at the training resolution and read back in every later epoch.

Only views that are the same every time they are drawn can be cached: samples that say so with
``views_fixed`` (the teacher, many-view and MegaDepth-format / rendered pairs: a photo resized and
padded, no augmentation of its pixels). Homography pairs are new warps with new illumination at
every draw, so their stem maps are computed in the step (warping a cached map instead would hand the
matcher exactly equivariant descriptors, which real viewpoint changes never give it).

Maps are kept in memory (most recent first, bounded in bytes) and, with a folder, on disk in
float16 (a unit descriptor loses < 1e-3 of its length): the cache survives a resumed run.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path
from typing import Any, MutableMapping

import torch

from ..model.stem import StemCache

logger = logging.getLogger(__name__)


class TrainStemCache:
    """Fills ``batch["stem0"]`` / ``batch["stem1"]`` for batches whose views are fixed."""

    def __init__(self, model: torch.nn.Module, folder: str | Path | None = None, max_bytes: int = 1 << 30):
        self.model = model
        self.folder = Path(folder) if folder else None
        if self.folder:
            self.folder.mkdir(parents=True, exist_ok=True)
        self.memory = StemCache(max_bytes)
        self.computed = self.read = 0

    def _path(self, key: tuple) -> Path | None:
        return self.folder / (hashlib.sha1(repr(key).encode()).hexdigest()[:20] + ".pt") if self.folder else None

    def _map(self, key: tuple, image: torch.Tensor) -> torch.Tensor:
        def compute() -> torch.Tensor:
            path = self._path(key)
            if path is not None and path.is_file():
                try:
                    stored = torch.load(path, map_location="cpu", weights_only=True)
                    if tuple(stored.shape[-2:]) == tuple(image.shape[-2:]):
                        self.read += 1
                        return stored.float()
                except Exception:  # an interrupted write: computed anew below
                    logger.warning("Stem cache entry %s unreadable: computed anew", path.name)
            self.computed += 1
            value = self.model.describe(image[None])[0]
            if path is not None:
                tmp = path.with_suffix(".tmp")
                torch.save(value.half(), tmp)
                tmp.replace(path)
                value = value.half().float()  # what a later read gives: every epoch sees the same map
            return value
        return self.memory.get(key, compute)

    def fill(self, batch: MutableMapping[str, Any]) -> bool:
        """Adds the stem maps to a batch of fixed views; False (nothing added) for any other batch."""
        fixed = batch.get("views_fixed")
        if not fixed or not all(fixed) or "pair_names" not in batch:
            return False
        names, datasets = batch["pair_names"], batch.get("dataset_name") or [""] * len(fixed)
        for i in (0, 1):
            images = batch[f"image{i}"]
            maps = [self._map((datasets[b], names[b][i], tuple(images.shape[-2:])), images[b])
                    for b in range(images.shape[0])]
            batch[f"stem{i}"] = torch.stack(maps).to(images.device)
        return True
