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

A run is checked before it writes anything (conf, weights, pairs, stored files, every image and
its resized size), journals raw results per pair, and commits complete new files by rename
(:mod:`.recovery`): a run killed at any point leaves the previous files intact, and the rerun skips
the pairs already journaled. Provenance (conf, weights sha256, version) is stored as root
attributes; a rerun with another conf or weights into the same files is refused.

Sharding (``torchrun --nproc_per_node N -m sgformer_hloc.dense ...`` or ``main(..., world_size,
rank)``): rank 0 plans under the run locks and broadcasts the plan; rank ``r`` matches pairs
``r, r + N, ...`` of those still to do into ``journal.rank<r>.bin``; rank 0 merges every journal
of the work folder with the single-process code path, so the files are those one process writes.
A refusal or failure on any rank stops every rank with the reason; a rerun with any world size
uses every journal it finds.

The package: :mod:`.model` (the network), :mod:`.images` (preprocessing, image checks),
:mod:`.keypoints` (hloc's quantization), :mod:`.plan` (checks and plan), :mod:`.match` (the
matching loop), :mod:`.commit` (the files), :mod:`.recovery` (journals, roll-forward, provenance,
fault injection), ``__main__`` (the command line).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import torch

from .. import __version__, distributed
from .. import io as hio
from .base import DenseMatchingError, DenseStats, Matcher, Pair
from .commit import merge
from .images import PairDataset, check_images, default_num_workers, preprocess
from .keypoints import ImageBins, matches_to_matches0, nearest_keypoints, quantization, to_cpts
from .match import match_pairs
from .model import RANDOM_WEIGHTS_ID, DenseModel, resolve_weights, weights_id
from .plan import Plan, RunSpec, plan_run
from .recovery import (CRASH_EXIT_CODE, ENV_CRASH_AFTER, ENV_CRASH_IN, ENV_CRASH_RANK,
                       PROVENANCE_ATTRS, Crash, journal_files, journal_name, recover,
                       remove_journals, work_dir)

logger = logging.getLogger(__name__)

#: collective timeout of sharded runs: the ranks wait for rank 0's image checks and merge, which
#: take many minutes at Aachen scale (a dead rank is noticed at once: torchrun stops the others)
DIST_TIMEOUT_MIN = 12 * 60
#: DataLoader workers decode images only on runs of at least this many pairs (a spawned worker
#: costs 2-4 s of start-up)
MIN_PAIRS_FOR_WORKERS = 16
last_stats: DenseStats | None = None  # statistics of the latest run in this process


@dataclasses.dataclass
class _Failure:
    """A rank's exception, as text for the others."""

    message: str

    @classmethod
    def of(cls, err: BaseException) -> _Failure:
        return cls(f"{type(err).__name__}: {err}")


def _on_rank0(dinfo: distributed.DistInfo, fn: Callable[[], Any], what: str) -> Any:
    """``fn()`` on rank 0, its result broadcast to every rank; a failure there stops every rank
    (rank 0 raises it, the others a :class:`DenseMatchingError`: "Rank 0 <what>: <its error>")."""
    result: Any = None
    error: BaseException | None = None
    if dinfo.is_main:
        try:
            result = fn()
        except Exception as err:
            if not dinfo.enabled:
                raise
            error = err
    shared = distributed.broadcast(_Failure.of(error) if error is not None else result, dinfo)
    if error is not None:
        raise error
    if isinstance(shared, _Failure):
        raise DenseMatchingError(f"Rank 0 {what}: {shared.message}")
    return shared


def _match_share(run: RunSpec, mine: list[Pair], image_dir: Path, plan: Plan, matcher: Matcher | None,
                 dinfo: distributed.DistInfo, device: torch.device, amp: bool | None,
                 num_workers: int, crash: Crash, stats: DenseStats) -> None:
    """This rank's pairs into its journal, opened only once the matcher is built (weights loaded)."""
    t0 = time.perf_counter()
    call: Callable = matcher if matcher is not None else DenseModel(run.conf["model"], amp=amp).eval().to(device)
    stats.model_build = time.perf_counter() - t0 if matcher is None else 0.0
    journal = hio.PairJournal(work_dir(run.matches) / journal_name(dinfo.world_size, dinfo.rank),
                              run.journal_meta).open()
    journal._crash_hook = crash.journal_hook()
    try:
        stats.forward += match_pairs(call, mine, image_dir, run.conf["preprocessing"], plan.fixed,
                                     journal, device, num_workers, crash, matcher is not None,
                                     MIN_PAIRS_FOR_WORKERS)
        journal.sync()
    finally:
        journal.close()


def _merge_journals(run: RunSpec, plan: Plan, reports: list, failed: BaseException | None,
                    dinfo: distributed.DistInfo, max_kps: int | None, overwrite: bool, crash: Crash,
                    stats: DenseStats) -> None:
    """Rank 0: every rank's journal into the files, once every rank has matched its share."""
    if failed is not None:
        raise failed
    for r, (msg, _) in enumerate(reports):
        if msg is not None:
            raise DenseMatchingError(
                f"Rank {r} failed: {msg}\nThe pairs matched so far are journaled in "
                f"{work_dir(run.matches)}; rerun the same command to finish.")
    if dinfo.enabled:
        stats.merge_ranks([s for _, s in reports])
    crash.before_finalize()
    paths = journal_files(work_dir(run.matches))
    journals = hio.JournalSet([hio.PairJournal(p, run.journal_meta).open() for p in paths])
    try:
        merge(run, plan, journals, max_kps, overwrite, crash, stats, __version__,
              sum(p.stat().st_size for p in paths))
    finally:
        journals.close()
    remove_journals(work_dir(run.matches))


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
            resized frame (torch or numpy); an optional ``provenance`` attribute identifies it.
        num_workers: DataLoader workers decoding images (default :func:`default_num_workers`).
        device, amp: default CUDA when available (several ranks: ``cuda:LOCAL_RANK``), with autocast.
        world_size, rank: sharding over processes (default: torchrun's ``WORLD_SIZE`` / ``RANK``,
            else one process); every rank calls ``main`` with the same arguments (module docstring).
    """
    global last_stats
    t_start = time.perf_counter()
    stats = DenseStats()
    # check: the conf, the outputs' names and the weights, before anything else
    run = RunSpec.create(conf, pairs, export_dir, matches, features, features_ref, max_error,
                         cell_size, matcher)
    pairs, image_dir = Path(pairs), Path(image_dir)
    dinfo = distributed.setup(str(device) if device is not None else "auto", DIST_TIMEOUT_MIN,
                              world_size, rank)
    device = torch.device(dinfo.device if dinfo.enabled else
                          device or ("cuda" if torch.cuda.is_available() else "cpu"))
    num_workers = default_num_workers() if num_workers is None else int(num_workers)
    crash = Crash(dinfo.rank)
    if dinfo.is_main:
        logger.info("Dense matching with conf %s%s", json.dumps(run.conf, default=str),
                    f" on {dinfo.world_size} processes" if dinfo.enabled else "")

    with ExitStack() as stack:
        stack.callback(dinfo.close)
        # plan: rank 0, under the run locks (stored pairs, journals, every image checked)
        plan: Plan = _on_rank0(dinfo, lambda: plan_run(stack, run, pairs, image_dir, overwrite,
                                                       num_workers, __version__), "refused the run")
        stats.pairs_total, stats.pairs_from_journal = plan.pairs_total, plan.pairs_from_journal
        if not plan.pending:
            if dinfo.is_main:
                logger.info("All pairs exist. Skipping dense matching.")
            stats.wall = time.perf_counter() - t_start
            last_stats = stats
            return run.features, run.matches
        stats.setup = time.perf_counter() - t_start

        # match: this rank's share of the pairs still to do, into this rank's journal
        mine = plan.to_match[dinfo.rank::dinfo.world_size]
        t_match = time.perf_counter()
        failed: BaseException | None = None
        try:
            if mine:
                _match_share(run, mine, image_dir, plan, matcher, dinfo, device, amp, num_workers,
                             crash, stats)
        except Exception as err:
            if not dinfo.enabled:
                raise
            failed = err
        stats.pairs_matched = len(mine)
        stats.matching = time.perf_counter() - t_match
        stats.loop = stats.matching - stats.model_build
        reports = distributed.gather((None if failed is None else _Failure.of(failed).message,
                                      dataclasses.asdict(stats)), dinfo)

        # merge and commit: rank 0 writes every journal into the files
        try:
            _on_rank0(dinfo, lambda: _merge_journals(run, plan, reports, failed, dinfo, max_kps,
                                                     overwrite, crash, stats), "failed to write the files")
        except DenseMatchingError:
            if failed is not None:  # this rank's own failure says more than rank 0's report of it
                raise failed from None
            raise
        if failed is not None:
            raise failed
    stats.wall = time.perf_counter() - t_start
    last_stats = stats
    if dinfo.is_main:
        logger.info("Dense matching done: %s", stats.summary())
    return run.features, run.matches


__all__ = ["main", "DenseModel", "DenseMatchingError", "DenseStats", "PairDataset", "ImageBins",
           "check_images", "default_num_workers", "preprocess", "quantization", "to_cpts",
           "nearest_keypoints", "matches_to_matches0", "recover", "journal_name", "resolve_weights",
           "weights_id", "RANDOM_WEIGHTS_ID", "MIN_PAIRS_FOR_WORKERS", "ENV_CRASH_AFTER",
           "ENV_CRASH_IN", "ENV_CRASH_RANK", "CRASH_EXIT_CODE", "PROVENANCE_ATTRS", "last_stats"]
