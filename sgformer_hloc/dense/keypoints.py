"""Keypoints from dense matches, by hloc's rules: cell keys and quantization, the per-image cells
(:class:`ImageBins`), assignment to fixed keypoints and hloc's ``matches0``."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

def to_cpts(kpts: np.ndarray, ps: float) -> np.ndarray:
    """hloc's cell key of keypoints: ``round(round((k + 0.5) / ps) * ps - 0.5, 2)`` in float32
    (identity for ``ps == 0``)."""
    kpts = np.asarray(kpts, dtype=np.float32).reshape(-1, 2)
    if ps > 0.0:
        kpts = np.round(np.round((kpts + 0.5) / ps) * ps - 0.5, 2)
    return kpts


def quantization(max_error: float, cell_size: float | None) -> tuple[float, int]:
    """(cell size, sub-bin size) as hloc's ``assign_keypoints``: ``max(cell_size or max_error,
    max_error)`` and ``int(max_error)``."""
    ps = cell_size if cell_size is not None else max_error
    return max(ps, max_error), int(max_error)


def _row_keys(arr: np.ndarray) -> list[tuple[float, float]]:
    return list(map(tuple, arr.tolist()))


class ImageBins:
    """Keypoint cells of one image being built: cell ids in order of first appearance, summed
    scores per (cell, sub-bin); the best sub-bin of a cell becomes its keypoint, placed at the
    score-weighted mean of the raw points that fell into it (hloc places it at the sub-bin's
    centre, which moves points that sit on a sub-bin edge, such as SGFormer's grid side at 8 n,
    by half a sub-bin: see the module docstring)."""

    COMPACT_ROWS = 1 << 20

    def __init__(self) -> None:
        self.cell_ids: dict[tuple[float, float], int] = {}
        self.rows: list[tuple[np.ndarray, ...]] = []  # (cell id, bin xy, score, first seq, score * xy)
        self.n_rows = 0
        self.seq = 0

    def lookup(self, cells: np.ndarray, add: bool) -> np.ndarray:
        """Cell ids of ``cells`` (N, 2); unknown cells get new ids if ``add`` else -1."""
        if len(cells) == 0:
            return np.zeros(0, dtype=np.int64)
        uniq, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(first, kind="stable")  # first-appearance order, like hloc's loop
        ids = np.empty(len(uniq), dtype=np.int64)
        for u, key in zip(order, _row_keys(uniq[order])):
            cid = self.cell_ids.get(key)
            if cid is None:
                if add:
                    cid = self.cell_ids[key] = len(self.cell_ids)
                else:
                    cid = -1
            ids[u] = cid
        return ids[inverse.reshape(-1)]

    def add(self, cells: np.ndarray, bins: np.ndarray, scores: np.ndarray,
            points: np.ndarray | None = None) -> np.ndarray:
        """Add matches: their cells, sub-bins, scores and raw positions (default: the sub-bins)."""
        ids = self.lookup(cells, add=True)
        n = len(ids)
        if n:
            seq = np.arange(self.seq, self.seq + n, dtype=np.int64)
            scores = scores.astype(np.float64)
            pts = (bins if points is None else points).astype(np.float64).reshape(-1, 2)
            self.rows.append((ids, bins.astype(np.float32), scores, seq, pts * scores[:, None]))
            self.seq += n
            self.n_rows += n
            if self.n_rows > self.COMPACT_ROWS:
                self.rows = [self._grouped()]
                self.n_rows = len(self.rows[0][0])
        return ids

    def _grouped(self) -> tuple[np.ndarray, ...]:
        ids = np.concatenate([r[0] for r in self.rows])
        bins = np.concatenate([r[1] for r in self.rows])
        scores = np.concatenate([r[2] for r in self.rows])
        seq = np.concatenate([r[3] for r in self.rows])
        wpts = np.concatenate([r[4] for r in self.rows])
        order = np.lexsort((seq, bins[:, 1], bins[:, 0], ids))
        ids, bins, scores, seq, wpts = ids[order], bins[order], scores[order], seq[order], wpts[order]
        new = np.ones(len(ids), dtype=bool)
        new[1:] = (ids[1:] != ids[:-1]) | np.any(bins[1:] != bins[:-1], axis=1)
        starts = np.flatnonzero(new)
        return (ids[starts], bins[starts], np.add.reduceat(scores, starts), seq[starts],
                np.add.reduceat(wpts, starts, axis=0))

    def finalize(self, max_kps: int | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keypoints (K, 2) float32, score (K,) float32, cell id -> keypoint index or -1)."""
        n_cells = len(self.cell_ids)
        if n_cells == 0:
            return (np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
                    np.zeros(0, np.int64))
        ids, bins, sums, seq, wpts = self._grouped()
        # best sub-bin per cell: highest summed score, ties -> the sub-bin seen first
        order = np.lexsort((seq, -sums, ids))
        ids, bins, sums, wpts = ids[order], bins[order], sums[order], wpts[order]
        first = np.ones(len(ids), dtype=bool)
        first[1:] = ids[1:] != ids[:-1]
        kpts = np.empty((n_cells, 2), np.float32)
        score = np.empty(n_cells, np.float64)
        w = sums[first]
        mean = np.where(w[:, None] > 0, wpts[first] / np.where(w > 0, w, 1.0)[:, None], bins[first])
        kpts[ids[first]] = mean.astype(np.float32)
        score[ids[first]] = w
        cell_to_kp = np.arange(n_cells, dtype=np.int64)
        if max_kps:
            keep = np.argsort(-score, kind="stable")[:max_kps]
            cell_to_kp = np.full(n_cells, -1, dtype=np.int64)
            cell_to_kp[keep] = np.arange(len(keep))
            kpts, score = kpts[keep], score[keep]
        self.rows = []
        return kpts, score.astype(np.float32), cell_to_kp


def nearest_keypoints(kpts: np.ndarray, tree: cKDTree | None, max_error: float) -> np.ndarray:
    """Index of the nearest keypoint within ``max_error`` (else -1), hloc's fixed-image rule."""
    if tree is None or len(kpts) == 0:
        return np.full(len(kpts), -1, dtype=np.int64)
    dist, idx = tree.query(np.asarray(kpts, dtype=np.float64))
    idx = np.asarray(idx, dtype=np.int64)
    idx[~(dist <= max_error)] = -1
    return idx


def matches_to_matches0(ids0: np.ndarray, ids1: np.ndarray, scores: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Keypoint ids of raw matches -> hloc's ``matches0`` (int32) and ``matching_scores0``
    (float16): drop -1 on either side, keep one-to-one matches (the best score per keypoint on
    both sides, ties -> first match), length = max matched id0 + 1."""
    valid = (ids0 >= 0) & (ids1 >= 0)
    i0, i1, s = ids0[valid], ids1[valid], np.asarray(scores, dtype=np.float32)[valid]
    if len(i0) == 0:
        return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.float16)
    idx = np.arange(len(i0))
    keep = np.ones(len(i0), dtype=bool)
    for ids in (i0, i1):
        order = np.lexsort((idx, -s, ids))
        best = np.ones(len(order), dtype=bool)
        best[1:] = ids[order][1:] != ids[order][:-1]
        is_best = np.zeros(len(i0), dtype=bool)
        is_best[order[best]] = True
        keep &= is_best
    i0, i1, s = i0[keep], i1[keep], s[keep]
    matches0 = np.full(int(i0.max()) + 1, -1, dtype=np.int32)
    scores0 = np.zeros(len(matches0), dtype=np.float16)
    matches0[i0] = i1
    scores0[i0] = s.astype(np.float16)
    return matches0, scores0


def side_rule(conf: dict, build_this: bool, build_other: bool, max_kps: int | None
              ) -> tuple[float, int]:
    """(cell size, sub-bin) for a side being built; 0 = keep raw coordinates (localization)."""
    if build_this and not build_other and max_kps is None:
        return 0.0, 0
    return quantization(conf["max_error"], conf["cell_size"])
