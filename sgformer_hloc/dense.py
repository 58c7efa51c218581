"""hloc-compatible dense matching with SGFormer (the counterpart of ``hloc.match_dense``).

:func:`main` has the signature and meaning of ``hloc.match_dense.main`` (``notes/hloc-interop.md``
section 2.5) and writes hloc's exact HDF5 layout:

- **reference pass** (``max_kps=8192``): every pair is matched densely; the matches of each image are
  aggregated into keypoints by hloc's quantization (cell ``max(cell_size, max_error)`` px, sub-bin
  ``int(max_error)`` px, the sub-bin with the highest summed score becomes the cell's keypoint), the
  top ``max_kps`` cells per image are kept, and every match is re-assigned to the nearest final
  keypoint within ``max_error``.
- **localization pass** (``features=<reference features>, matches=<reference matches>,
  max_kps=None``): reference keypoints are fixed (nearest keypoint within ``max_error``), query
  keypoints are not quantized (only exact duplicates merge), the new pairs and query keypoints are
  added to the existing files.
- **features_ref** (e.g. SuperPoint keypoints): images listed there keep those keypoints and the
  dense matches are assigned to them.

Side convention (as hloc's LoFTR wrapper): ``keypoints0`` of a pair is the sub-pixel refined side,
``keypoints1`` lies on the coarse 8-px grid. The network refines its image 1, so
:class:`DenseModel` swaps the images around it. As in hloc, a pair whose first image already has
fixed keypoints is run flipped, so that the refined side is the image being built.

Differences from hloc, all deliberate:

- the "do not quantize the query" rule (localization, ``max_kps=None``) applies to whichever side of
  a pair is the image being built, not only to ``name0``;
- pairs are processed in pairs-file order (hloc uses a set), ties in top-k and unique-match
  selection are broken by first appearance, so reruns are bit-identical;
- ``overwrite=True`` rebuilds the keypoints of every image of the listed pairs from scratch and
  drops stored pairs of those images that are not in the list (their indices would be stale);
- an image with no matches gets ``keypoints`` of shape (0, 2) (hloc writes shape (0,));
- a cell's keypoint is the score-weighted mean of the raw points in its best sub-bin, not the
  sub-bin's centre: hloc's rule ``round((k + 0.5) / 2) * 2 - 0.5`` puts SGFormer's (and LoFTR's)
  grid-side points at ``8 n`` on a sub-bin edge and moves every one of them by -0.5 px, a
  systematic shift of the whole keypoint set (measured on a generated pair with a known homography
  and exact grid-shaped matches: median match error vector (-0.51, -0.50) px with hloc's rule,
  (0.00, 0.00) px with the mean; ``tests/test_dense.py::test_quantization_keeps_keypoints_unbiased``);
  the cells, sub-bins and their selection are hloc's; conf ``cell_keypoint: center`` restores
  hloc's exact rule;
- self-pairs are skipped; two pairs whose hloc keys collide (``a/b.jpg`` vs ``a-b.jpg``) are an error;
- ``keypoints`` carry an ``uncertainty`` attribute in original-image pixels (the resize factor,
  like hloc's detectors with ``detection_noise=1``), which ``hloc.triangulation`` reads.

Crash safety: raw results go to an append-only journal (``<matches>.sgformer-work/journal.bin``,
one CRC-checked record per pair, flushed after each pair). The HDF5 outputs are only ever written as
complete new files next to the old ones and renamed into place (two-phase commit with a marker, so a
crash between the two renames is rolled forward). A run killed at any point leaves the previous
files intact; the rerun skips the pairs already in the journal and completes the files. Provenance
(conf, weights sha256, version) is stored as root attributes; a rerun with another conf or weights
into the same files is refused.

Sharding (``torchrun --nproc_per_node N -m sgformer_hloc.dense ...`` or ``main(..., world_size,
rank)``): rank 0 plans under the run locks (stored pairs, journals, image checks) and broadcasts
the plan; rank ``r`` matches pairs ``r, r + N, ...`` of those still to do into
``journal.rank<r>.bin``; rank 0 merges every journal of the work folder with the single-process
code path, so the files are those one process writes. A refusal or failure on any rank stops every
rank with the reason; a rerun with any world size uses every journal it finds.

Fault injection for tests: ``SGFORMER_DENSE_CRASH_AFTER=K`` exits hard (``os._exit``) after K pairs
were journaled; ``SGFORMER_DENSE_CRASH_IN=journal`` exits in the middle of writing record K+1,
``=features`` / ``=matches`` in the middle of writing that HDF5 file, ``=commit`` between the two
renames; ``SGFORMER_DENSE_CRASH_RANK=r`` limits both to rank ``r`` of a sharded run.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import logging
import os
import shutil
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack, nullcontext
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np
import torch
from scipy.spatial import cKDTree

from . import distributed
from . import io as hio
from .confs import MODEL_DEFAULTS, PREPROCESSING_DEFAULTS
from .images import ImageError, read_image, resize_tensor
from .progress import progress

logger = logging.getLogger(__name__)

ENV_CRASH_AFTER = "SGFORMER_DENSE_CRASH_AFTER"
ENV_CRASH_IN = "SGFORMER_DENSE_CRASH_IN"
ENV_CRASH_RANK = "SGFORMER_DENSE_CRASH_RANK"
CRASH_EXIT_CODE = 75
PROVENANCE_ATTRS = ("sgformer_conf", "sgformer_fingerprint", "sgformer_weights_sha256",
                    "sgformer_version")
#: collective timeout of sharded runs: the ranks wait for rank 0's image checks and merge, which
#: take many minutes at Aachen scale (a dead rank is noticed at once: torchrun stops the others)
DIST_TIMEOUT_MIN = 12 * 60
Pair = tuple[str, str]
Matcher = Callable[[dict], dict]


class DenseMatchingError(RuntimeError):
    """Bad inputs or outputs of a dense-matching run (images, provenance, paths)."""


# ----------------------------------------------------------------------------------------------
# The network, hloc-facing


RANDOM_WEIGHTS_ID = "random-init-seed0"


def resolve_weights(weights: str | Path | None) -> Path | None:
    """Path of a named ("demo") or given checkpoint; None for random initialisation."""
    if weights is None:
        return None
    from .model import resolve_weights as _resolve
    return _resolve(weights)


def weights_id(weights: str | Path | None) -> str:
    """sha256 of the checkpoint file, or a fixed id for (seeded) random weights."""
    path = resolve_weights(weights)
    if path is None:
        return RANDOM_WEIGHTS_ID
    if not path.is_file():
        raise DenseMatchingError(f"Checkpoint not found: {path}")
    return hio.file_sha256(path)


class DenseModel(torch.nn.Module):
    """SGFormer with hloc's dense-matcher interface.

    ``forward({"image0": (1,C,H,W), "image1": ...})`` returns unbatched torch tensors
    ``keypoints0`` (N, 2) sub-pixel refined, ``keypoints1`` (N, 2) on the coarse grid (both in the
    input tensors' pixel frame) and ``scores`` (N,). ``conf`` is the model part of a conf
    (:data:`sgformer_hloc.confs.MODEL_DEFAULTS`); random weights (``weights=None``) are seeded, so
    two builds give the same network. AMP (bf16, else fp16) is used on CUDA unless ``amp=False``.
    """

    def __init__(self, conf: dict | None = None, amp: bool | None = None):
        super().__init__()
        from . import build_model
        self.conf = conf = {**MODEL_DEFAULTS, **(conf or {})}
        overrides = {"match_threshold": conf["match_threshold"]}
        if conf["weights"] is None:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(0)
                self.net = build_model(preset=conf["preset"], weights=None, **overrides)
        else:
            self.net = build_model(preset=conf["preset"], weights=conf["weights"], **overrides)
        self.net.eval()
        self.amp = amp
        self.weights_sha256 = weights_id(conf["weights"])

    @property
    def provenance(self) -> dict:
        """What determines this model's output (compared between runs)."""
        return {"name": self.conf["name"], "preset": self.net.conf.get("preset"),
                "match_threshold": self.conf["match_threshold"],
                "max_num_matches": self.conf["max_num_matches"],
                "weights_sha256": self.weights_sha256}

    def forward(self, data: dict) -> dict:
        image0, image1 = data["image0"], data["image1"]
        net_data = {"image0": image1, "image1": image0}  # the network refines its image 1
        for i in (0, 1):
            if data.get(f"mask{i}") is not None:
                net_data[f"mask{1 - i}"] = data[f"mask{i}"]
        use_amp = image0.is_cuda and (self.amp is None or self.amp)
        dtype = torch.bfloat16 if use_amp and torch.cuda.is_bf16_supported() else torch.float16
        ctx = torch.autocast("cuda", dtype=dtype) if use_amp else nullcontext()
        with ctx:
            pred = self.net(net_data)
        keep = pred["batch_ids"] == 0 if "batch_ids" in pred else slice(None)
        kpts0 = pred["keypoints1"][keep].float()
        kpts1 = pred["keypoints0"][keep].float()
        scores = pred["scores"][keep].float()
        top_k = self.conf["max_num_matches"]
        if top_k is not None and len(scores) > top_k:
            idx = torch.argsort(scores, descending=True)[:top_k]
            kpts0, kpts1, scores = kpts0[idx], kpts1[idx], scores[idx]
        return {"keypoints0": kpts0, "keypoints1": kpts1, "scores": scores}


# ----------------------------------------------------------------------------------------------
# Preprocessing (hloc's ImagePairDataset.preprocess, without torchvision)


def preprocess(image: np.ndarray, conf: dict) -> tuple[torch.Tensor, np.ndarray]:
    """uint8 (H, W[, 3]) -> float (1, C, H', W') in [0, 1] and scale (W/W', H/H') (float64).

    hloc's rule: cv2 INTER_AREA to ``round(side * resize_max / max side)`` (never upscale), then an
    antialiased bilinear resize to sides floored to a multiple of ``dfactor``.
    """
    h, w = image.shape[:2]
    img = image.astype(np.float32, copy=False)
    resize_max = conf.get("resize_max")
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


MIN_PAIRS_FOR_WORKERS = 16


def _worker_init(_: int) -> None:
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


def check_images(image_dir: Path, names: Iterable[str], num_threads: int = 1) -> dict[str, tuple[int, int]]:
    """Decode every image once; raise one :class:`DenseMatchingError` listing all bad ones.

    Returns {name: (W, H)}.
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
        return name, (image.shape[1], image.shape[0])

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


# ----------------------------------------------------------------------------------------------
# Quantization and assignment (hloc's rules)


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


# ----------------------------------------------------------------------------------------------
# Run description and fault injection


@dataclasses.dataclass
class DenseStats:
    """Timings (s) and counts of one run; ``outside_forward`` is the share of wall time spent
    outside the network forward (data loading stalls, aggregation, writing, setup)."""

    pairs_total: int = 0
    pairs_matched: int = 0
    pairs_from_journal: int = 0
    images_built: int = 0
    keypoints_per_image: float = 0.0
    wall: float = 0.0
    forward: float = 0.0
    setup: float = 0.0
    model_build: float = 0.0
    matching: float = 0.0
    aggregation: float = 0.0
    writing: float = 0.0
    loop: float = 0.0  # matching loop without the model build (sharded: the slowest rank's)
    world_size: int = 1

    @property
    def pairs_per_s(self) -> float:
        return self.pairs_matched / self.loop if self.loop > 0 else float("nan")

    @property
    def outside_forward(self) -> float:
        """Share of the processes' time outside the forward (sharded: over all ranks)."""
        busy = self.wall * self.world_size
        return 1.0 - self.forward / busy if busy > 0 else float("nan")

    def merge_ranks(self, ranks: list[dict]) -> None:
        """Rank 0's view of a sharded run: pairs and forward time of all ranks, the slowest loop."""
        self.world_size = len(ranks)
        self.pairs_matched = sum(r["pairs_matched"] for r in ranks)
        self.forward = sum(r["forward"] for r in ranks)
        self.loop = max(r["loop"] for r in ranks)
        self.matching = max(r["matching"] for r in ranks)
        self.model_build = max(r["model_build"] for r in ranks)


last_stats: DenseStats | None = None  # statistics of the latest run in this process


class _Crash:
    """Deterministic hard exits for the kill tests (see the module docstring)."""

    def __init__(self, rank: int = 0) -> None:
        after = os.environ.get(ENV_CRASH_AFTER)
        self.after = int(after) if after not in (None, "") else None
        self.where = os.environ.get(ENV_CRASH_IN, "").strip().lower() or None
        if self.where not in (None, "journal", "features", "matches", "commit"):
            raise ValueError(f"{ENV_CRASH_IN} must be journal|features|matches|commit, "
                             f"not {self.where!r}")
        self.count = 0
        only = os.environ.get(ENV_CRASH_RANK, "")
        if only != "" and int(only) != rank:  # sharded runs: crash one rank only
            self.after = self.where = None

    @staticmethod
    def exit(what: str) -> None:
        logger.error("Injected crash (%s).", what)
        logging.shutdown()
        os._exit(CRASH_EXIT_CODE)

    def journal_hook(self):  # noqa: ANN201
        if self.where != "journal":
            return None
        target = self.after or 0

        def hook(f: Any, blob: bytes) -> None:
            if self.count == target:
                f.write(blob[: len(blob) // 2])
                f.flush()
                self.exit(f"in the middle of journal record {target + 1}")
        return hook

    def pair_done(self) -> None:
        self.count += 1
        if self.where is None and self.after is not None and self.count >= self.after:
            self.exit(f"after {self.count} pairs")

    def before_finalize(self) -> None:
        if self.where is None and self.after is not None and self.count < self.after:
            self.exit(f"before writing ({self.count} pairs matched)")

    def in_write(self, which: str) -> None:
        if self.where == which:
            self.exit(f"in the middle of writing the {which} file")


# ----------------------------------------------------------------------------------------------
# Provenance


def _read_provenance(fd: h5py.File) -> dict | None:
    if "sgformer_fingerprint" not in fd.attrs:
        return None
    return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in fd.attrs.items()
            if k in PROVENANCE_ATTRS}


def _check_provenance(path: Path, fd: h5py.File, fingerprint: str, version: str) -> None:
    stored = _read_provenance(fd)
    if stored is None:
        if len(fd.keys()) == 0:
            return
        raise DenseMatchingError(
            f"{path} was not written by sgformer_hloc.dense (it has no provenance attributes), "
            "refusing to add SGFormer results to it. Write to another file or export_dir.")
    if stored["sgformer_fingerprint"] != fingerprint:
        raise DenseMatchingError(
            f"{path} was written with a different configuration or weights; refusing to mix them "
            f"in one file.\n  stored: {stored['sgformer_fingerprint']}\n  now:    {fingerprint}\n"
            "Use another output name / export_dir, or delete the file to start over.")
    if stored.get("sgformer_version") != version:
        logger.warning("%s was written by sgformer_hloc %s (this is %s).", path,
                       stored.get("sgformer_version"), version)


def _write_provenance(fd: h5py.File, conf: dict, fingerprint: str, weights_sha: str,
                      version: str) -> None:
    fd.attrs["sgformer_conf"] = json.dumps(conf, sort_keys=True, default=str)
    fd.attrs["sgformer_fingerprint"] = fingerprint
    fd.attrs["sgformer_weights_sha256"] = weights_sha
    fd.attrs["sgformer_version"] = version


# ----------------------------------------------------------------------------------------------
# Main


def _resolve_paths(conf: dict, pairs: Path, export_dir: Path | None, matches: Any, features: Any
                   ) -> tuple[Path, Path]:
    """hloc's rules: ``features`` is a Path (then ``matches`` must be given) or a name prefix."""
    if features is None:
        features = "feats_"
    if isinstance(features, Path):
        if matches is None:
            raise ValueError("Either provide both features and matches as Path or both as names.")
        return features, Path(matches)
    if export_dir is None:
        raise ValueError("Provide an export_dir if features and matches are not file paths: "
                         f"{features}, {matches}.")
    features_q = Path(export_dir, f"{features}{conf['output']}.h5")
    if matches is None:
        matches = Path(export_dir, f"{conf['output']}_{Path(pairs).stem}.h5")
    return features_q, Path(matches)


def _resolved_preset(model_conf: dict) -> str | None:
    """The preset a model conf builds: given, else the checkpoint's, else build_model's default."""
    if model_conf.get("preset") is not None:
        return model_conf["preset"]
    if model_conf.get("weights") is None:
        return "outdoor"
    from .model import load_checkpoint
    return load_checkpoint(model_conf["weights"])[1].get("preset")


def _h5_names(fd: h5py.File) -> list[str]:
    names: set[str] = set()

    def visit(_: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            names.add(obj.parent.name.strip("/"))
    fd.visititems(visit)
    return sorted(names)


def _work_dir(matches: Path) -> Path:
    return matches.with_name(matches.name + ".sgformer-work")


def _tmp_path(path: Path) -> Path:
    return path.with_name(path.name + ".sgformer-tmp")


def recover(matches: Path, features: Path | None = None) -> bool:
    """Finish a commit that a killed run left half done (roll forward), remove stale temp files.

    Returns True if a commit was rolled forward. Called by :func:`main` under the run locks.
    """
    work = _work_dir(matches)
    marker = work / "commit.json"
    rolled = False
    if marker.exists():
        plan = json.loads(marker.read_text(encoding="utf-8"))
        for tmp, final in plan["replace"]:
            if Path(tmp).exists():
                hio.replace_file(tmp, final)
        logger.info("Completed the interrupted commit of %s.", matches)
        marker.unlink()
        _remove_journals(work)
        rolled = True
    for tmp in [_tmp_path(matches)] + ([_tmp_path(features)] if features is not None else []):
        if tmp.exists():
            tmp.unlink()
    if work.exists() and not any(work.iterdir()):
        work.rmdir()
    return rolled


def _normalize_refs(features_ref: Any) -> list[Path]:
    if features_ref is None:
        return []
    if isinstance(features_ref, (str, Path)):
        return [Path(features_ref)]
    if isinstance(features_ref, (list, tuple)):
        return [Path(p) for p in features_ref]
    raise TypeError(f"features_ref must be a Path or a list of Paths, not {type(features_ref)}")


def journal_name(world_size: int, rank: int) -> str:
    """A rank's journal in the run's work folder (every ``journal*.bin`` there is the run's)."""
    return "journal.bin" if world_size == 1 else f"journal.rank{rank}.bin"


def _journal_files(work: Path) -> list[Path]:
    return sorted(work.glob("journal*.bin")) if work.is_dir() else []


def _remove_journals(work: Path) -> None:
    for path in _journal_files(work):
        path.unlink()
    if work.exists() and not any(work.iterdir()):
        work.rmdir()


@dataclasses.dataclass
class _Plan:
    """What rank 0 found in the files and journals, and what is to do (broadcast to every rank)."""

    pending: list[Pair]
    done: set[Pair]
    to_match: list[Pair]
    ref_names: dict[str, Path]
    existing_q: set[str]
    required: set[str]
    fixed: set[str]
    pairs_total: int
    pairs_from_journal: int


def _plan_run(stack: ExitStack, pairs: Path, image_dir: Path, features_q: Path, matches_path: Path,
              refs: list[Path], fingerprint: str, journal_meta: dict, overwrite: bool,
              num_workers: int, version: str) -> _Plan:
    """Take the run locks, finish a half-done commit, read what is stored and journaled, check the
    images still to match (all bad ones in one error). Writes nothing: a refused run leaves nothing."""
    stack.enter_context(hio.RunLock(matches_path))
    if features_q.resolve() != matches_path.resolve():
        stack.enter_context(hio.RunLock(features_q))
    recover(matches_path, features_q)

    all_pairs = hio.unique_pairs(hio.parse_pairs(pairs))
    if not all_pairs:
        raise hio.PairsFileError(f"{pairs} lists no image pairs (only blank lines, comments or "
                                 "pairs of an image with itself): nothing to match.")
    hio.check_pair_keys(all_pairs)
    ref_names: dict[str, Path] = {}
    for path in refs:
        for name in hio.list_h5_names(path):
            ref_names.setdefault(name, path)
    existing_q: set[str] = set()
    done: set[Pair] = set()
    for path in (features_q, matches_path):
        if not path.exists():
            continue
        with hio.open_h5(path, "r") as fd:
            _check_provenance(path, fd, fingerprint, version)
            if path == matches_path:
                done = {p for p in all_pairs if hio.has_pair(fd, *p)}
            elif len(fd.keys()):
                existing_q = set(_h5_names(fd))
    pending = list(all_pairs) if overwrite else [p for p in all_pairs if p not in done]
    images = {n for p in pending for n in p}
    required = images - set(ref_names)
    if not overwrite:
        required -= existing_q
    fixed = (set(ref_names) | existing_q) - required

    in_journal: set[Pair] = set()
    for path in _journal_files(_work_dir(matches_path)) if pending else []:
        journal = hio.PairJournal(path, journal_meta)
        try:
            journal.open()  # checks the run's configuration, cuts a torn last record
        except hio.JournalError as err:
            raise DenseMatchingError(str(err)) from None
        in_journal.update(p for p in pending if p in journal)
        journal.close()
    to_match = [p for p in pending if p not in in_journal]
    if in_journal:
        logger.info("Resuming: %d of %d pairs are already matched in %s.", len(in_journal),
                    len(pending), _work_dir(matches_path))
    if to_match:
        check_images(image_dir, {n for p in to_match for n in p}, max(1, num_workers))
    return _Plan(pending, done, to_match, ref_names, existing_q, required, fixed, len(all_pairs),
                 len(in_journal))


def _failure(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}"


@torch.no_grad()
def main(conf: dict, pairs: Path, image_dir: Path, export_dir: Path | None = None,
         matches: Path | None = None, features: Path | str | None = None,
         features_ref: Path | list[Path] | None = None, max_error: float | None = None,
         cell_size: float | None = None, max_kps: int | None = 8192, overwrite: bool = False,
         *, matcher: Matcher | None = None, num_workers: int | None = None,
         device: str | torch.device | None = None, amp: bool | None = None,
         world_size: int | None = None, rank: int | None = None) -> tuple[Path, Path]:
    """Dense matching with hloc's ``match_dense.main`` meaning; returns ``(features, matches)``.

    Args:
        conf: an :mod:`sgformer_hloc.confs` entry (``output``, ``model``, ``preprocessing``,
            ``max_error``, ``cell_size``).
        pairs: pairs file (see :func:`sgformer_hloc.io.parse_pairs`).
        image_dir: folder the pair names are relative to.
        export_dir, matches, features: output paths as in hloc (``features`` a Path, then
            ``matches`` too, or a file-name prefix, default ``"feats_"``).
        features_ref: feature file(s) with fixed keypoints (e.g. SuperPoint's).
        max_error, cell_size: override the conf's values.
        max_kps: keypoints kept per built image; None = no top-k and no re-assignment
            (localization: queries then stay unquantized).
        overwrite: recompute listed pairs that are already stored.
        matcher: replaces the network (tests, other matchers): called like an hloc dense model with
            ``{"image0", "image1"}`` (1, C, H, W) tensors plus ``name0``, ``name1``, ``scale0``,
            ``scale1``, returning ``keypoints0`` (refined side), ``keypoints1``, ``scores`` in the
            resized frame (torch or numpy). An optional ``provenance`` attribute (JSON-able)
            identifies it in the files.
        num_workers: DataLoader workers decoding images (default :func:`default_num_workers`).
        device: default CUDA when available, else CPU (several ranks: ``cuda:LOCAL_RANK``).
            amp: CUDA autocast (default on).
        world_size, rank: sharding over processes (default: torchrun's ``WORLD_SIZE`` / ``RANK``,
            else one process). Every rank calls ``main`` with the same arguments; rank 0 plans
            (locks, stored pairs, journals, image checks), each rank matches every
            ``world_size``-th pair still to do into its own journal, and rank 0 merges all journals
            into the same files a single process writes. A killed rank or merge loses no
            journaled pair: rerunning the same command (any world size) completes the files.
    """
    global last_stats
    from . import __version__
    t_start = time.perf_counter()
    stats = DenseStats()

    conf = copy.deepcopy(conf)
    conf["model"] = {**MODEL_DEFAULTS, **conf.get("model", {})}
    conf["preprocessing"] = {**PREPROCESSING_DEFAULTS, **conf.get("preprocessing", {})}
    if max_error is not None:
        conf["max_error"] = max_error
    if cell_size is not None:
        conf["cell_size"] = cell_size
    for key in ("output", "max_error", "cell_size"):
        if key not in conf:
            raise ValueError(f"conf lacks {key!r}: {conf}")
    if conf["max_error"] < 0:
        raise ValueError(f"max_error must be >= 0, got {conf['max_error']}")
    conf.setdefault("cell_keypoint", "mean")
    if conf["cell_keypoint"] not in ("mean", "center"):
        raise ValueError(f"cell_keypoint must be 'mean' (default) or 'center' (hloc's rule), got {conf['cell_keypoint']!r}")
    pairs, image_dir = Path(pairs), Path(image_dir)
    features_q, matches_path = _resolve_paths(conf, pairs, export_dir, matches, features)
    refs = _normalize_refs(features_ref)
    for path in refs:
        if not path.exists():
            raise FileNotFoundError(f"Reference feature file {path}.")

    if matcher is not None:
        model_prov = getattr(matcher, "provenance", None) or {
            "matcher": f"{type(matcher).__module__}.{type(matcher).__qualname__}"}
        weights_sha = "custom-matcher"
    else:
        weights_sha = weights_id(conf["model"]["weights"])
        model_prov = {k: conf["model"][k] for k in ("name", "preset", "match_threshold",
                                                    "max_num_matches")}
        model_prov["preset"] = _resolved_preset(conf["model"])
        model_prov["weights_sha256"] = weights_sha
    fingerprint_obj = {"model": model_prov, "preprocessing": conf["preprocessing"],
                       "max_error": conf["max_error"], "cell_size": conf["cell_size"],
                       "cell_keypoint": conf["cell_keypoint"]}
    fingerprint = json.dumps(fingerprint_obj, sort_keys=True, default=str)
    journal_meta = {"fingerprint": fingerprint_obj}
    dinfo = distributed.setup(str(device) if device is not None else "auto", DIST_TIMEOUT_MIN,
                              world_size, rank)
    if dinfo.enabled:
        device = dinfo.device
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    num_workers = default_num_workers() if num_workers is None else int(num_workers)
    crash = _Crash(dinfo.rank)
    if dinfo.is_main:
        logger.info("Dense matching with conf %s%s", json.dumps(conf, default=str),
                    f" on {dinfo.world_size} processes" if dinfo.enabled else "")

    with ExitStack() as stack:
        stack.callback(dinfo.close)
        # ---- rank 0 plans; every rank gets the plan or rank 0's refusal
        plan: _Plan | None = None
        refusal: BaseException | None = None
        if dinfo.is_main:
            try:
                plan = _plan_run(stack, pairs, image_dir, features_q, matches_path, refs,
                                 fingerprint, journal_meta, overwrite, num_workers, __version__)
            except Exception as err:
                if not dinfo.enabled:
                    raise
                refusal = err
        shared = distributed.broadcast(plan if refusal is None else _failure(refusal), dinfo)
        if refusal is not None:
            raise refusal
        if isinstance(shared, str):
            raise DenseMatchingError(f"Rank 0 refused the run: {shared}")
        plan = shared
        stats.pairs_total, stats.pairs_from_journal = plan.pairs_total, plan.pairs_from_journal
        if not plan.pending:
            if dinfo.is_main:
                logger.info("All pairs exist. Skipping dense matching.")
            stats.wall = time.perf_counter() - t_start
            last_stats = stats
            return features_q, matches_path
        stats.setup = time.perf_counter() - t_start

        # ---- dense matching: this rank's share of the pairs into this rank's journal
        work = _work_dir(matches_path)
        mine = plan.to_match[dinfo.rank::dinfo.world_size]
        t_match = time.perf_counter()
        failed: BaseException | None = None
        try:
            if mine:
                journal = hio.PairJournal(work / journal_name(dinfo.world_size, dinfo.rank),
                                          journal_meta).open()
                journal._crash_hook = crash.journal_hook()
                try:
                    if matcher is None:
                        call: Callable = DenseModel(conf["model"], amp=amp).eval().to(device)
                        stats.model_build = time.perf_counter() - t_match
                    else:
                        call = matcher
                    stats.forward += _match_pairs(call, mine, image_dir, conf["preprocessing"],
                                                  plan.fixed, journal, device, num_workers, crash,
                                                  pass_names=matcher is not None)
                    del call
                    journal.sync()
                finally:
                    journal.close()
        except Exception as err:
            if not dinfo.enabled:
                raise
            failed = err
        stats.pairs_matched = len(mine)
        stats.matching = time.perf_counter() - t_match
        stats.loop = stats.matching - stats.model_build
        reports = distributed.gather((None if failed is None else _failure(failed),
                                      dataclasses.asdict(stats)), dinfo)

        # ---- rank 0 merges every journal into the files; the other ranks wait for the outcome
        merge_failed: BaseException | None = None
        if dinfo.is_main:
            try:
                if failed is not None:
                    raise failed
                for r, (msg, _) in enumerate(reports):
                    if msg is not None:
                        raise DenseMatchingError(
                            f"Rank {r} failed: {msg}\nThe pairs matched so far are journaled in {work}; "
                            "rerun the same command to finish.")
                if dinfo.enabled:
                    stats.merge_ranks([s for _, s in reports])
                crash.before_finalize()
                journals = hio.JournalSet([hio.PairJournal(p, journal_meta).open()
                                           for p in _journal_files(work)])
                try:
                    _finalize(conf, plan.pending, journals, features_q, matches_path,
                              plan.ref_names, plan.existing_q, plan.required,
                              plan.done if overwrite else set(), max_kps, overwrite, crash, stats,
                              fingerprint, weights_sha, __version__)
                finally:
                    journals.close()
                _remove_journals(work)
            except Exception as err:
                if not dinfo.enabled:
                    raise
                merge_failed = err
        outcome = distributed.broadcast(None if merge_failed is None else _failure(merge_failed),
                                        dinfo)
        if merge_failed is not None:
            raise merge_failed
        if failed is not None:
            raise failed
        if outcome is not None:
            raise DenseMatchingError(f"Rank 0 failed to write the files: {outcome}")
    stats.wall = time.perf_counter() - t_start
    last_stats = stats
    if dinfo.is_main:
        logger.info("Dense matching done: %d pairs (%d matched now%s) in %.1f s, %.2f pairs/s, "
                    "%.1f%% of the time outside the network forward.", stats.pairs_total,
                    stats.pairs_matched, f" by {dinfo.world_size} processes" if dinfo.enabled else "",
                    stats.wall, stats.pairs_per_s, 100 * stats.outside_forward)
    return features_q, matches_path


def _to_numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().float().cpu().numpy()
    return np.asarray(x, dtype=np.float32)


def _match_pairs(call: Callable, pairs: list[Pair], image_dir: Path, preprocessing: dict,
                 fixed: set[str], journal: hio.PairJournal, device: torch.device,
                 num_workers: int, crash: _Crash, pass_names: bool) -> float:
    """Run the matcher over ``pairs`` and journal the raw results; returns forward seconds."""
    dataset = PairDataset(image_dir, pairs, preprocessing)
    # workers pay for their start-up (a fresh interpreter each, about 2-4 s) on longer runs only
    workers = min(num_workers, len(pairs)) if len(pairs) >= MIN_PAIRS_FOR_WORKERS else 0
    # "spawn", not fork: a forked worker inherits OpenCV's (and OpenMP's) thread-pool state
    # without its threads, and its first cv2 call can hang forever once the parent has used that
    # pool (SIFT, retrieval, resizing before matching). A spawned worker starts clean.
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=None, shuffle=False, num_workers=workers,
        pin_memory=device.type == "cuda", prefetch_factor=2 if workers else None,
        multiprocessing_context="spawn" if workers else None,
        worker_init_fn=_worker_init if workers else None, persistent_workers=False)
    forward = 0.0
    for item in progress(loader, total=len(pairs), unit="pair", smoothing=0.1, desc="dense matching"):
        name0, name1 = pairs[item["index"]]
        image0 = item["image0"].to(device, non_blocking=True)
        image1 = item["image1"].to(device, non_blocking=True)
        scale0, scale1 = np.asarray(item["scale0"]), np.asarray(item["scale1"])
        flip = name0 in fixed  # hloc: refine the side whose keypoints are not fixed yet
        t0 = time.perf_counter()
        if flip:
            data = {"image0": image1, "image1": image0}
            if pass_names:
                data.update(name0=name1, name1=name0, scale0=scale1, scale1=scale0)
            pred = call(data)
            pred = {**pred, "keypoints0": pred["keypoints1"], "keypoints1": pred["keypoints0"]}
        else:
            data = {"image0": image0, "image1": image1}
            if pass_names:
                data.update(name0=name0, name1=name1, scale0=scale0, scale1=scale1)
            pred = call(data)
        kpts0 = _to_numpy(pred["keypoints0"]).reshape(-1, 2)
        kpts1 = _to_numpy(pred["keypoints1"]).reshape(-1, 2)
        scores = _to_numpy(pred["scores"]).reshape(-1)
        forward += time.perf_counter() - t0
        if not (len(kpts0) == len(kpts1) == len(scores)):
            raise DenseMatchingError(f"matcher returned inconsistent lengths for {(name0, name1)}")
        kpts0 = ((kpts0 + 0.5) * scale0.astype(np.float32) - 0.5).astype(np.float32)
        kpts1 = ((kpts1 + 0.5) * scale1.astype(np.float32) - 0.5).astype(np.float32)
        journal.append(name0, name1, {"keypoints0": kpts0, "keypoints1": kpts1,
                                      "scores": scores.astype(np.float32)},
                       scale0=scale0.tolist(), scale1=scale1.tolist(), flipped=flip)
        crash.pair_done()
    return forward


def _side_rule(conf: dict, build_this: bool, build_other: bool, max_kps: int | None
               ) -> tuple[float, int]:
    """(cell size, sub-bin) for a side being built; 0 = keep raw coordinates (localization)."""
    if build_this and not build_other and max_kps is None:
        return 0.0, 0
    return quantization(conf["max_error"], conf["cell_size"])


def _load_fixed(names: set[str], ref_names: dict[str, Path], features_q: Path,
                existing_q: set[str]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    by_file: dict[Path, list[str]] = {}
    for name in names:
        by_file.setdefault(ref_names.get(name, features_q), []).append(name)
    for path, group in by_file.items():
        with hio.open_h5(path, "r") as fd:
            for name in group:
                out[name] = fd[name]["keypoints"][()].reshape(-1, 2)
    return out


def _stale_pairs(fd: h5py.File, rebuilt: set[str], keep: set[Pair]) -> list[str]:
    """Keys of stored pairs (new key format) that involve a rebuilt image and are not in ``keep``."""
    flat = {n.replace("/", "-") for n in rebuilt}
    keep_keys = {hio.names_to_pair(*p) for p in keep} | {hio.names_to_pair(b, a) for a, b in keep}
    stale = []
    for g0, grp in fd.items():
        if not isinstance(grp, h5py.Group):
            continue
        for g1, sub in grp.items():
            key = f"{g0}/{g1}"
            if isinstance(sub, h5py.Group) and (g0 in flat or g1 in flat) and key not in keep_keys:
                stale.append(key)
    return stale


def _finalize(conf: dict, pending: list[Pair], journal: hio.JournalSet, features_q: Path,
              matches_path: Path, ref_names: dict[str, Path], existing_q: set[str],
              required: set[str], replaced_pairs: set[Pair], max_kps: int | None,
              overwrite: bool, crash: _Crash, stats: DenseStats, fingerprint: str,
              weights_sha: str, version: str) -> None:
    t0 = time.perf_counter()
    images = {n for p in pending for n in p}
    fixed_names = images - required
    fixed_kpts = _load_fixed(fixed_names, ref_names, features_q, existing_q)

    # pass 1: aggregate the images being built, in hloc's order (fewest pairs first)
    counts = Counter(n for p in pending for n in p)
    order = sorted(pending, key=lambda p: (min(counts[p[0]], counts[p[1]]), p))
    bins: dict[str, ImageBins] = {}
    built: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    scales: dict[str, float] = {}
    remaining = Counter(counts)
    for name0, name1 in order:
        if not ({name0, name1} & required):
            continue
        arrays, info = journal.read(name0, name1)
        upd0, upd1 = name0 in required, name1 in required
        for name, side, upd, other in ((name0, 0, upd0, upd1), (name1, 1, upd1, upd0)):
            if not upd:
                continue
            ps, pb = _side_rule(conf, upd, other, max_kps)
            k = arrays[f"keypoints{side}"]
            bins.setdefault(name, ImageBins()).add(to_cpts(k, ps), to_cpts(k, pb), arrays["scores"],
                                                   k if conf["cell_keypoint"] == "mean" else None)
            scales.setdefault(name, float(np.mean(info[f"scale{side}"])))
        for name in (name0, name1):
            remaining[name] -= 1
            if remaining[name] == 0 and name in bins:
                cells = bins.pop(name)
                built[name] = (*cells.finalize(max_kps), cells if max_kps is None else None)
    n_kps = sum(len(v[0]) for v in built.values())
    stats.images_built = len(built)
    stats.keypoints_per_image = n_kps / len(built) if built else 0.0
    if built:
        logger.info("Built keypoints of %d images: %.1f keypoints/image (avg.), total %d.",
                    len(built), stats.keypoints_per_image, n_kps)
    stats.aggregation = time.perf_counter() - t0

    # features file (only if images were built)
    t1 = time.perf_counter()
    replace_plan: list[list[str]] = []
    run_conf = {**conf, "max_kps": max_kps}
    if built:
        tmp = _tmp_path(features_q)
        features_q.parent.mkdir(parents=True, exist_ok=True)
        if features_q.exists():
            shutil.copyfile(features_q, tmp)
        with h5py.File(str(tmp), "a") as fd:
            for i, name in enumerate(sorted(built)):
                if i == len(built) // 2:
                    crash.in_write("features")
                if name in fd:
                    del fd[name]
                kpts, score, _, _ = built[name]
                grp = fd.create_group(name)
                dset = grp.create_dataset("keypoints", data=kpts)
                dset.attrs["uncertainty"] = scales.get(name, 1.0)
                grp.create_dataset("score", data=score)
            _write_provenance(fd, run_conf, fingerprint, weights_sha, version)
        hio.fsync_path(tmp)
        replace_plan.append([str(tmp), str(features_q)])

    # pass 2: matches of every pending pair
    final_kpts = {**fixed_kpts, **{n: v[0] for n, v in built.items()}}
    trees: OrderedDict[str, cKDTree | None] = OrderedDict()

    def tree_of(name: str) -> cKDTree | None:
        if name in trees:
            trees.move_to_end(name)
            return trees[name]
        kp = final_kpts[name]
        tree = cKDTree(np.asarray(kp, dtype=np.float64)) if len(kp) else None
        trees[name] = tree
        if len(trees) > 64:
            trees.popitem(last=False)
        return tree

    tmp = _tmp_path(matches_path)
    matches_path.parent.mkdir(parents=True, exist_ok=True)
    if matches_path.exists():
        shutil.copyfile(matches_path, tmp)
    rebuilt = required & existing_q if overwrite else set()
    with h5py.File(str(tmp), "a") as fd:
        if overwrite:
            for p in replaced_pairs:
                for key, _ in hio.pair_keys(*p):
                    if hio._has_group(fd, key):
                        del fd[key]
            if rebuilt:
                stale = _stale_pairs(fd, rebuilt, set(pending))
                for key in stale:
                    del fd[key]
                if stale:
                    logger.warning("Dropped %d stored pairs of rebuilt images that are not in the "
                                   "pairs list (their keypoint indices would be stale).", len(stale))
        for i, (name0, name1) in enumerate(pending):
            if i == len(pending) // 2:
                crash.in_write("matches")
            arrays, _ = journal.read(name0, name1)
            k0, k1, sc = arrays["keypoints0"], arrays["keypoints1"], arrays["scores"]
            ids = []
            for name, k, other in ((name0, k0, name1), (name1, k1, name0)):
                if max_kps is not None or name not in required:
                    ids.append(nearest_keypoints(k, tree_of(name), conf["max_error"]))
                else:  # no re-assignment: the keypoint of the match's own cell (hloc)
                    ps, _ = _side_rule(conf, True, other in required, max_kps)
                    _, _, cell_to_kp, cells = built[name]
                    cid = cells.lookup(to_cpts(k, ps), add=False)
                    ids.append(np.where(cid >= 0, cell_to_kp[np.maximum(cid, 0)], -1)
                               if len(cid) else cid)
            matches0, scores0 = matches_to_matches0(ids[0], ids[1], sc)
            key = hio.names_to_pair(name0, name1)
            if key in fd:
                del fd[key]
            grp = fd.create_group(key)
            grp.create_dataset("keypoints0", data=k0)
            grp.create_dataset("keypoints1", data=k1)
            grp.create_dataset("scores", data=sc)
            grp.create_dataset("matches0", data=matches0)
            grp.create_dataset("matching_scores0", data=scores0)
        _write_provenance(fd, run_conf, fingerprint, weights_sha, version)
    hio.fsync_path(tmp)
    replace_plan.append([str(tmp), str(matches_path)])

    # commit: marker first, then the renames (a crash in between is rolled forward by recover())
    work = _work_dir(matches_path)
    work.mkdir(parents=True, exist_ok=True)
    hio.write_json_atomic(work / "commit.json", {"replace": replace_plan})
    for i, (src, dst) in enumerate(replace_plan):
        hio.replace_file(src, dst)
        if i == 0 and len(replace_plan) > 1:
            crash.in_write("commit")
    (work / "commit.json").unlink()
    stats.writing = time.perf_counter() - t1


# ----------------------------------------------------------------------------------------------
# Command line: ``python -m sgformer_hloc.dense`` (one process) or ``torchrun --nproc_per_node N
# -m sgformer_hloc.dense`` (sharded)

CLI_DOC = """Dense matching of a pairs file into hloc's features + matches HDF5 files (hloc's match_dense).

One process, or several with torchrun (every rank matches every N-th pair still to do, rank 0
merges them into the same two files a single process writes). A killed run loses no matched pair:
rerun the same command, with any number of processes.
"""

CLI_EPILOG = """examples:
  python -m sgformer_hloc.dense --pairs pairs-db.txt --images datasets/aachen/images_upright \\
      --export-dir outputs/aachen
  torchrun --nproc_per_node 2 -m sgformer_hloc.dense --pairs pairs-db.txt \\
      --images datasets/aachen/images_upright --export-dir outputs/aachen --resize-max 640

outputs (hloc's names): EXPORT_DIR/feats_<conf output>.h5 and
EXPORT_DIR/<conf output>_<pairs file stem>.h5; --features / --matches change them.
On a CPU, torchrun gives each process one torch thread (OMP_NUM_THREADS=1) unless set otherwise.
"""


def cli(argv: Sequence[str] | None = None) -> tuple[Path, Path]:
    """``python -m sgformer_hloc.dense``: parse, set up the matcher, run :func:`main`."""
    from . import jobs
    from .matching import matching_setup

    parser = jobs.job_parser("dense", CLI_DOC, CLI_EPILOG, prog="python -m sgformer_hloc.dense")
    parser.add_argument("--pairs", type=Path, required=True, help="pairs file (one 'name0 name1' per line)")
    parser.add_argument("--images", type=Path, required=True, help="folder the pair names are relative to")
    parser.add_argument("--export-dir", type=Path, default=None,
                        help="output folder of the two HDF5 files (needed unless --features and "
                             "--matches are file paths)")
    parser.add_argument("--features", default=None,
                        help="features file-name prefix (default 'feats_'), or a path ending in .h5 "
                             "(then --matches too)")
    parser.add_argument("--matches", type=Path, default=None, help="matches file path (default: hloc's name)")
    parser.add_argument("--features-ref", type=Path, nargs="+", default=None,
                        help="feature files whose keypoints stay fixed (localization: the reference "
                             "model's features)")
    parser.add_argument("--max-kps", default="8192",
                        help="keypoints kept per built image (default 8192, hloc's reference pass); "
                             "'none': no top-k, queries stay unquantized (hloc's localization pass)")
    parser.add_argument("--max-error", type=float, default=None, help="quantization: sub-bin size in px (default: the conf's)")
    parser.add_argument("--cell-size", type=float, default=None, help="quantization: cell size in px (default: the conf's)")
    parser.add_argument("--overwrite", action="store_true", help="recompute pairs that are already stored")
    parser.add_argument("--rotation-tta", action="store_true",
                        help="SGFormer on each pair and on image 1 rotated by 180 deg, the orientation with "
                             "more matches wins")
    parser.add_argument("--num-workers", type=int, default=None,
                        help="image-decoding workers per process (default: the cores per process minus 1, "
                             "at least 1; used on runs of 16 pairs or more)")
    parser.add_argument("--device", default=None,
                        help="torch device (default: cuda if available, else cpu; with torchrun cuda:LOCAL_RANK)")
    parser.add_argument("--stats", type=Path, default=None,
                        help="write the run's timings and counts as JSON to this file (rank 0)")
    jobs.add_matcher_arguments(parser)
    jobs.add_logging_arguments(parser)
    args = jobs.parse_job_args(parser, argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:  # every rank logs: say which
        fmt = logging.Formatter(f"[%(asctime)s rank {os.environ.get('RANK', '0')} %(name)s "
                                "%(levelname)s] %(message)s", "%H:%M:%S")
        for handler in logging.getLogger().handlers:
            handler.setFormatter(fmt)
    if args.max_kps.lower() == "none":
        max_kps = None
    else:
        try:
            max_kps = int(args.max_kps)
        except ValueError:
            parser.error(f"--max-kps must be an integer or 'none', not {args.max_kps!r}")
    features: Path | str | None = args.features
    if features is not None and str(features).endswith(".h5"):
        features = Path(features)

    device = args.device
    if device is None and torch.cuda.is_available():  # this rank's GPU, for the matcher hooks too
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"

    def run() -> tuple[Path, Path]:
        setup = matching_setup(args.matcher, args.conf, args.weights, args.preset,
                               args.match_threshold, rotation_tta=args.rotation_tta,
                               device=device, resize_max=args.resize_max)
        out = main(setup.conf, args.pairs, args.images, export_dir=args.export_dir,
                   matches=args.matches, features=features, features_ref=args.features_ref,
                   max_error=args.max_error, cell_size=args.cell_size, max_kps=max_kps,
                   overwrite=args.overwrite, matcher=setup.hook, num_workers=args.num_workers,
                   device=device)
        if int(os.environ.get("RANK", "0")) == 0:
            if args.stats is not None and last_stats is not None:
                s = last_stats
                hio.write_json_atomic(args.stats, {**dataclasses.asdict(s), "pairs_per_s": s.pairs_per_s,
                                                   "outside_forward": s.outside_forward})
            print(f"features: {out[0]}\nmatches:  {out[1]}")
        return out

    return jobs.run_cli("dense", run, jobs.CLI_ERRORS + (ValueError,))


if __name__ == "__main__":  # run the imported module's cli, not a second copy of this one
    from sgformer_hloc.dense import cli as _cli

    _cli()
