"""The end of a run: the journals merged into hloc's features and matches files, written as
complete new files and committed by rename (a crash in between is rolled forward by
:func:`sgformer_hloc.dense.recovery.recover`)."""

from __future__ import annotations

import logging
import time
from collections import Counter, OrderedDict
from pathlib import Path

import h5py
import numpy as np
from scipy.spatial import cKDTree

from .. import io as hio
from .base import DenseStats, Pair
from .keypoints import ImageBins, matches_to_matches0, nearest_keypoints, side_rule, to_cpts
from .plan import Plan, RunSpec
from .recovery import Crash, start_copy, work_dir, write_provenance

logger = logging.getLogger(__name__)

#: keypoints of a built image: (keypoints, scores, cell id -> keypoint index, the cells when
#: queries stay unquantized (max_kps None), else None)
Built = tuple[np.ndarray, np.ndarray, np.ndarray, "ImageBins | None"]


def load_fixed(names: set[str], ref_names: dict[str, Path], features_q: Path) -> dict[str, np.ndarray]:
    """Keypoints of the images that are not rebuilt, from the reference files or the features file."""
    out: dict[str, np.ndarray] = {}
    by_file: dict[Path, list[str]] = {}
    for name in names:
        by_file.setdefault(ref_names.get(name, features_q), []).append(name)
    for path, group in by_file.items():
        with hio.open_h5(path, "r") as fd:
            for name in group:
                out[name] = fd[name]["keypoints"][()].reshape(-1, 2)
    return out


def stale_pairs(fd: h5py.File, rebuilt: set[str], keep: set[Pair]) -> list[str]:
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


def aggregate(conf: dict, pending: list[Pair], journal: hio.JournalSet, required: set[str],
              max_kps: int | None) -> tuple[dict[str, Built], dict[str, float]]:
    """Keypoints of the images being built, in hloc's order (fewest pairs first); and each
    image's resize factor (the keypoints' uncertainty)."""
    counts = Counter(n for p in pending for n in p)
    order = sorted(pending, key=lambda p: (min(counts[p[0]], counts[p[1]]), p))
    bins: dict[str, ImageBins] = {}
    built: dict[str, Built] = {}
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
            ps, pb = side_rule(conf, upd, other, max_kps)
            k = arrays[f"keypoints{side}"]
            bins.setdefault(name, ImageBins()).add(to_cpts(k, ps), to_cpts(k, pb), arrays["scores"],
                                                   k if conf["cell_keypoint"] == "mean" else None)
            scales.setdefault(name, float(np.mean(info[f"scale{side}"])))
        for name in (name0, name1):
            remaining[name] -= 1
            if remaining[name] == 0 and name in bins:
                cells = bins.pop(name)
                built[name] = (*cells.finalize(max_kps), cells if max_kps is None else None)
    return built, scales


def write_features(run: RunSpec, built: dict[str, Built], scales: dict[str, float], run_conf: dict,
                   crash: Crash, version: str) -> Path:
    """The features file with the built images (re)written, as a temporary file."""
    tmp = start_copy(run.features)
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
        write_provenance(fd, run_conf, run.fingerprint, run.weights_sha, version)
    hio.fsync_path(tmp)
    return tmp


def _drop_replaced(fd: h5py.File, plan: Plan) -> None:
    """``overwrite``: the stored versions of the listed pairs, and the stored pairs of rebuilt
    images that are not listed (their keypoint indices would be stale)."""
    for p in plan.done:
        for key, _ in hio.pair_keys(*p):
            if hio._has_group(fd, key):
                del fd[key]
    rebuilt = plan.required & plan.existing_q
    stale = stale_pairs(fd, rebuilt, set(plan.pending)) if rebuilt else []
    for key in stale:
        del fd[key]
    if stale:
        logger.warning("Dropped %d stored pairs of rebuilt images that are not in the pairs list "
                       "(their keypoint indices would be stale).", len(stale))


def write_matches(run: RunSpec, plan: Plan, journal: hio.JournalSet, built: dict[str, Built],
                  fixed_kpts: dict[str, np.ndarray], max_kps: int | None, overwrite: bool,
                  run_conf: dict, crash: Crash, version: str) -> Path:
    """The matches file with every pending pair assigned to the final keypoints, as a temporary file."""
    conf = run.conf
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

    tmp = start_copy(run.matches)
    with h5py.File(str(tmp), "a") as fd:
        if overwrite:
            _drop_replaced(fd, plan)
        for i, (name0, name1) in enumerate(plan.pending):
            if i == len(plan.pending) // 2:
                crash.in_write("matches")
            arrays, _ = journal.read(name0, name1)
            k0, k1, sc = arrays["keypoints0"], arrays["keypoints1"], arrays["scores"]
            ids = []
            for name, k, other in ((name0, k0, name1), (name1, k1, name0)):
                if max_kps is not None or name not in plan.required:
                    ids.append(nearest_keypoints(k, tree_of(name), conf["max_error"]))
                else:  # no re-assignment: the keypoint of the match's own cell (hloc)
                    ps, _ = side_rule(conf, True, other in plan.required, max_kps)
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
        write_provenance(fd, run_conf, run.fingerprint, run.weights_sha, version)
    hio.fsync_path(tmp)
    return tmp


def commit(matches: Path, replace: list[tuple[Path, Path]], crash: Crash) -> None:
    """Marker first, then the renames: a crash in between is rolled forward by ``recover``."""
    work = work_dir(matches)
    work.mkdir(parents=True, exist_ok=True)
    hio.write_json_atomic(work / "commit.json", {"replace": [[str(a), str(b)] for a, b in replace]})
    for i, (src, dst) in enumerate(replace):
        hio.replace_file(src, dst)
        if i == 0 and len(replace) > 1:
            crash.in_write("commit")
    (work / "commit.json").unlink()


def space_needed(run: RunSpec, journal_bytes: int) -> int:
    """Bytes the new files take next to the old ones, from the journals' size: the copies of the
    stored files, the raw matches again, their indices and the keypoints (measured below 1.3x the
    journal), and a margin."""
    stored = sum(p.stat().st_size for p in {run.features, run.matches} if p.exists())
    return stored + int(1.5 * journal_bytes) + (4 << 20)


def merge(run: RunSpec, plan: Plan, journal: hio.JournalSet, max_kps: int | None, overwrite: bool,
          crash: Crash, stats: DenseStats, version: str, journal_bytes: int = 0) -> None:
    """Journals -> new features and matches files -> commit; refused before the first byte when the
    disk cannot hold the new files (the journals stay: free space and rerun)."""
    for folder in {run.features.parent, run.matches.parent}:
        hio.check_free_space(folder, space_needed(run, journal_bytes), "writing the features and matches files")
    t0 = time.perf_counter()
    images = {n for p in plan.pending for n in p}
    fixed_kpts = load_fixed(images - plan.required, plan.ref_names, run.features)
    built, scales = aggregate(run.conf, plan.pending, journal, plan.required, max_kps)
    n_kps = sum(len(v[0]) for v in built.values())
    stats.images_built = len(built)
    stats.keypoints_per_image = n_kps / len(built) if built else 0.0
    if built:
        logger.info("Built keypoints of %d images: %.1f keypoints/image (avg.), total %d.",
                    len(built), stats.keypoints_per_image, n_kps)
    stats.aggregation = time.perf_counter() - t0

    t1 = time.perf_counter()
    run_conf = {**run.conf, "max_kps": max_kps}
    replace = []
    if built:  # the features file changes only if images were built
        replace.append((write_features(run, built, scales, run_conf, crash, version), run.features))
    replace.append((write_matches(run, plan, journal, built, fixed_kpts, max_kps, overwrite,
                                  run_conf, crash, version), run.matches))
    commit(run.matches, replace, crash)
    stats.writing = time.perf_counter() - t1
