"""Shared data plumbing: image preparation, batch collation, mixed datasets, scene-balanced sampling.

Every dataset returns un-batched samples with the docs/data_contract.md fields; :func:`collate_pairs` stacks
them, zero-pads images, masks and depth maps to the largest in the batch, and fills the fields of the other kind of
pair when a batch mixes depth and homography pairs (depth 0, K and T identity, ``H_0to1`` all zero,
which :mod:`..supervision` reads as "no homography").

Sampling is deterministic and resumable: :class:`BalancedSampler` yields ``(global_index, seed)``
tuples, where ``seed`` drives every random choice of that sample (augmentations), so a sample does
not depend on the worker that loads it, and the sampler position is a plain integer.
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ...images import read_image, resize_to
from ..supervision import INVALID_COORD
from .constants import MAX_CORR

_FILL = {
    "depth0": lambda: torch.zeros(1, 1), "depth1": lambda: torch.zeros(1, 1),
    "K0": lambda: torch.eye(3), "K1": lambda: torch.eye(3),
    "T_0to1": lambda: torch.eye(4), "T_1to0": lambda: torch.eye(4),
    "H_0to1": lambda: torch.zeros(3, 3),
    # teacher pairs (.teacher): sparse correspondences; all rows invalid for the other kinds
    "corr0": lambda: _invalid_corr(), "corr1": lambda: _invalid_corr(),
    "scale0": lambda: torch.ones(2), "scale1": lambda: torch.ones(2),
    "views_fixed": lambda: False,  # augmented views: no cached stem maps (train/stem_cache.py)
}


def _invalid_corr() -> torch.Tensor:
    return torch.full((MAX_CORR, 2), INVALID_COORD)


def resize_pad(image: np.ndarray, resize: int | None, df: int = 8, pad_to: int | None = None,
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """LoFTR's ``read_megadepth_gray`` resize: longest side -> ``resize`` (up or down), both sides
    floored to a multiple of ``df``, then zero-padded bottom-right to a ``pad_to`` square.

    Returns ``(image (1, S, S) float [0, 1], mask (S, S) bool, scale (2,) = [w/w_new, h/h_new])``.
    """
    h, w = image.shape[:2]
    if resize is not None:
        s = resize / max(h, w)
        w_new, h_new = max(df, round(w * s) // df * df), max(df, round(h * s) // df * df)
    else:
        w_new, h_new = w // df * df, h // df * df
    image = resize_to(image, (w_new, h_new))
    t = torch.from_numpy(np.ascontiguousarray(image)).float() / 255.0
    side_h, side_w = (pad_to, pad_to) if pad_to else (h_new, w_new)
    if side_h < h_new or side_w < w_new:
        raise ValueError(f"pad_to={pad_to} is smaller than the resized image {w_new}x{h_new}")
    out = torch.zeros(1, side_h, side_w)
    out[0, :h_new, :w_new] = t
    mask = torch.zeros(side_h, side_w, dtype=torch.bool)
    mask[:h_new, :w_new] = True
    return out, mask, torch.tensor([w / w_new, h / h_new], dtype=torch.float32)


def read_gray(path: str | Path) -> np.ndarray:
    """uint8 gray image (project reader: EXIF orientation ignored, as COLMAP does)."""
    return read_image(path, grayscale=True)


def collate_pairs(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack samples into a docs/data_contract.md batch (see module docstring)."""
    keys = set().union(*(s.keys() for s in samples))
    batch: dict[str, Any] = {}
    for key in sorted(keys):
        if key in ("dataset_name", "pair_names", "scene_id"):
            batch[key] = [s.get(key) for s in samples]
            continue
        values = [s[key] if key in s else _FILL[key]() for s in samples]
        if key in ("depth0", "depth1", "image0", "image1", "mask0", "mask1"):
            batch[key] = _stack_padded(values)
        elif isinstance(values[0], torch.Tensor):
            batch[key] = torch.stack(values)
        else:
            batch[key] = values
    if "pair_names" in batch:
        batch["pair_names"] = [tuple(p) for p in batch["pair_names"]]
    return batch


def _stack_padded(values: Sequence[torch.Tensor]) -> torch.Tensor:
    """Stack tensors whose last two dims may differ, zero-padding them bottom-right (masks: False)."""
    hm, wm = max(v.shape[-2] for v in values), max(v.shape[-1] for v in values)
    if all(v.shape[-2:] == (hm, wm) for v in values):
        return torch.stack(list(values))
    out = values[0].new_zeros((len(values), *values[0].shape[:-2], hm, wm))
    for k, v in enumerate(values):
        out[k, ..., :v.shape[-2], :v.shape[-1]] = v
    return out


def sample_rng(seed: int) -> np.random.Generator:
    """The numpy generator of one sample."""
    return np.random.default_rng(seed)


class PairDataset(Dataset):
    """Base class: ``get(index, seed)`` builds one sample; ``__getitem__`` accepts an int (seed =
    index) or the ``(index, seed)`` tuples of :class:`BalancedSampler`."""

    def get(self, index: int, seed: int) -> dict[str, Any]:
        raise NotImplementedError  # pragma: no cover - abstract

    def __getitem__(self, item: int | tuple[int, int]) -> dict[str, Any]:
        index, seed = item if isinstance(item, tuple) else (item, item)
        return self.get(int(index), int(seed))


class MixedDataset(PairDataset):
    """Concatenation of :class:`PairDataset` subsets (scenes, homography sources, ...)."""

    def __init__(self, subsets: Sequence[PairDataset]):
        self.subsets = [s for s in subsets if len(s) > 0]
        if not self.subsets:
            raise ValueError("MixedDataset: all subsets are empty")
        self.offsets = np.cumsum([0] + [len(s) for s in self.subsets]).tolist()

    def __len__(self) -> int:
        return self.offsets[-1]

    @property
    def subset_sizes(self) -> list[int]:
        return [len(s) for s in self.subsets]

    def get(self, index: int, seed: int) -> dict[str, Any]:
        k = bisect.bisect_right(self.offsets, index) - 1
        return self.subsets[k].get(index - self.offsets[k], seed)


class BalancedSampler(Sampler):
    """LoFTR's scene-balanced sampling (``RandomConcatSampler``), seeded and resumable, DDP-aware.

    Each epoch draws ``n_per_subset`` indices from every subset (with replacement, or a permutation
    when ``replacement=False``, cycling if the subset is smaller), concatenates them, shuffles the
    whole list, repeats it ``repeat`` times, pads it to a multiple of ``world_size`` and gives rank r
    the entries ``r::world_size``. ``n_per_subset`` may be one value or one per subset; None takes
    the subset whole, once, without replacement (no balancing).
    Yields ``(global_index, sample_seed)``; the draws depend only on (seed, epoch).
    """

    def __init__(self, subset_sizes: Sequence[int], n_per_subset: int | Sequence[int | None] | None = 100,
                 seed: int = 66,
                 shuffle: bool = True, replacement: bool = True, repeat: int = 1,
                 rank: int = 0, world_size: int = 1):
        self.subset_sizes = list(subset_sizes)
        n = n_per_subset if isinstance(n_per_subset, Sequence) else [n_per_subset] * len(self.subset_sizes)
        if len(n) != len(self.subset_sizes):
            raise ValueError("n_per_subset: one value per subset expected")
        self.n_per_subset = list(n)
        self.seed, self.shuffle, self.replacement, self.repeat = seed, shuffle, replacement, repeat
        self.rank, self.world_size = rank, world_size
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        """Select the epoch and skip its first ``start`` samples of this rank (resume)."""
        self.epoch, self.start = int(epoch), int(start)

    def _epoch_indices(self) -> list[tuple[int, int]]:
        rng = np.random.default_rng([self.seed, self.epoch])
        chunks, offset = [], 0
        for size, n in zip(self.subset_sizes, self.n_per_subset):
            if n is None:
                idx = np.arange(size)
            elif self.replacement:
                idx = rng.integers(0, size, n)
            else:
                idx = np.concatenate([rng.permutation(size) for _ in range(math.ceil(n / size))])[:n]
            chunks.append(idx + offset)
            offset += size
        order = np.concatenate(chunks)
        if self.shuffle:
            order = rng.permutation(order)
        order = np.tile(order, self.repeat)
        seeds = np.random.default_rng([self.seed, self.epoch, 1]).integers(0, 2**31 - 1, len(order))
        total = math.ceil(len(order) / self.world_size) * self.world_size
        pad = total - len(order)
        order, seeds = np.concatenate([order, order[:pad]]), np.concatenate([seeds, seeds[:pad]])
        return list(zip(order[self.rank::self.world_size].tolist(), seeds[self.rank::self.world_size].tolist()))

    def __len__(self) -> int:
        n = sum(size if k is None else k for size, k in zip(self.subset_sizes, self.n_per_subset))
        return math.ceil(n * self.repeat / self.world_size)

    def __iter__(self) -> Iterator[tuple[int, int]]:
        return iter(self._epoch_indices()[self.start:])
