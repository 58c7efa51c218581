"""Localize query images against a COLMAP reference model (hloc's ``localize_sfm``, on pycolmap 4.2.1).

::

    python -m pipelines.localize --reference MODEL --images DIR \\
        --queries "queries/*_time_queries_with_intrinsics.txt" --outputs OUT \\
        [--query-pairs pairs-query-netvlad50.txt] [--ground-truth poses.txt]

Steps (``notes/hloc-interop.md`` sections 3.4-3.7 and 6):

1. **Reference.** The model gives cameras and poses. Unless ``--features/--matches`` of a model that
   was built from them are given (e.g. the output of ``pipelines.reconstruct``), the model is
   re-triangulated with the chosen matcher: db pairs from covisibility (top ``--num-covis``, images
   without covisible partners get their nearest cameras; a model without points uses poses only),
   dense matching (reference pass, conf ``sgformer_aachen``: 8 px cells, at most 8192 keypoints per
   image), known-pose verification writing **CALIBRATED** two-view geometries (pycolmap 4.2.1 skips
   UNDEFINED ones, hloc's trap) and ``pycolmap.triangulate_points``. Outputs are reused on a rerun
   (dense matching resumes per pair; triangulation is redone only when its inputs changed) unless
   ``--overwrite``.
2. **Query pairs** from a retrieval pairs file (``--query-pairs``, e.g. hloc's
   ``pairs-query-netvlad50.txt``; ``--num-loc`` keeps the first k per query) or the built-in
   retrieval (VLAD over RootSIFT, vocabulary learned on the db images; :mod:`sgformer_hloc.retrieval`).
3. **Matching** of the query pairs (localization pass: db keypoints fixed, query keypoints not
   quantized).
4. **Pose**: every query keypoint matched to a db keypoint with a 3D point is a 2D-3D
   correspondence; ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC, ``--ransac-thresh``
   12 px, seeded with ``--seed``) with the query's intrinsics from the queries-with-intrinsics list
   (``name MODEL W H params...``). With ``--covisibility-clustering`` the retrieved db images are
   split into covisibility clusters, each is tried, the pose with most inliers wins (hloc).
5. **Outputs**: the submission file ``<name>.txt`` (``name qw qx qy qz tx ty tz``, world-to-camera,
   file name only; checked by :func:`validate_submission`), ``<name>_report.json`` (settings,
   counts, the failed queries and per-query details) and, with ground-truth poses (same format as
   the submission), recall at ``--thresholds`` (default Aachen's (0.25 m, 2 deg), (0.5 m, 5 deg),
   (5 m, 10 deg); ``paper`` = (0.25, 2), (0.5, 5), (1, 10)) and median errors, per condition
   (day / night, from the query list file names).

Failed queries (too few correspondences or no RANSAC model) are counted and listed in the log and
the report. They are left out of the submission unless ``--fill-failed``, which writes the pose of
the best retrieved db image instead (hloc's behaviour without clustering; an Aachen submission must
list every query).
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import logging
import sys
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import PIL.Image  # noqa: F401  (before pycolmap, whose bundled zlib breaks later PNG writes)
import pycolmap
import torch

import sgformer_hloc
from sgformer_hloc import colmap, confs, dense, matchers, retrieval
from sgformer_hloc import io as hio
from sgformer_hloc import metrics as M
from sgformer_hloc.images import ImageError
from sgformer_hloc.progress import progress

from ._common import DatasetError, setup_logging

logger = logging.getLogger("sgformer_hloc.pipelines.localize")

JOB = "localize"
THRESHOLD_SETS = {
    "aachen": ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0)),
    "paper": ((0.25, 2.0), (0.5, 5.0), (1.0, 10.0)),
}
MATCHER_NAMES = ("sgformer", "sift") + matchers.BASELINES


class LocalizationError(DatasetError):
    """Bad localization inputs (query lists, pairs, models); the message names the files."""


class SubmissionError(ValueError):
    """A submission file that breaks the format rules (the message lists every problem)."""


# =============================================================================================
# Matcher set-up: one dense pipeline, SGFormer or SIFT through the same aggregation
# =============================================================================================
def _tensor_to_uint8(t: torch.Tensor) -> np.ndarray:
    a = t.detach().float().cpu().numpy()[0]
    a = a[0] if a.shape[0] == 1 else np.transpose(a, (1, 2, 0))
    return np.clip(np.round(a * 255.0), 0, 255).astype(np.uint8)


class SiftHook:
    """OpenCV SIFT + mutual NN + ratio test (:class:`sgformer_hloc.matchers.SIFTMatcher`) with the
    dense-matcher interface of :func:`sgformer_hloc.dense.main` (its ``matcher`` hook): the same
    aggregation, files and resume logic as SGFormer. Detections are cached per image content."""

    def __init__(self, ratio: float = 0.8, max_keypoints: int = 0, cache_size: int = 64):
        self.sift = matchers.SIFTMatcher(resize_max=None, match_threshold=ratio,
                                         max_keypoints=max_keypoints)
        self._detect = self.sift.detect
        self._cache: OrderedDict[str, Any] = OrderedDict()
        self.cache_size = cache_size
        self.sift.detect = self._cached_detect  # SIFTMatcher.match calls self.detect
        self.provenance = {"matcher": "sift-opencv", "ratio": ratio, "max_keypoints": max_keypoints,
                           "format": 1}

    def _cached_detect(self, image: np.ndarray):
        key = hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest() + str(image.shape)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        out = self._detect(image)
        self._cache[key] = out
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return out

    def __call__(self, data: dict) -> dict:
        out = self.sift.match(_tensor_to_uint8(data["image0"]), _tensor_to_uint8(data["image1"]))
        return {k: torch.from_numpy(np.asarray(v)) for k, v in out.items()}


class SparseHook:
    """A pretrained sparse baseline (:mod:`sgformer_hloc.baselines`: ``disk_lg``, ``aliked_lg``,
    ``xfeat``, ``xfeat_lg``) with the dense-matcher interface, as :class:`SiftHook`: each image is
    detected once (the matcher caches detections by content) and its keypoints are the detector's,
    so the files hold what hloc's ``extract_features`` + ``match_features`` would write."""

    def __init__(self, name: str, device: str | None = None):
        self.matcher = matchers.load(name, resize_max=None, device=device)  # images arrive resized by the conf
        self.provenance = {"matcher": name, "weights_sha256": self.matcher.weights_sha256,
                           "match_threshold": self.matcher.match_threshold,
                           "max_keypoints": self.matcher.max_keypoints, "format": 1}

    def __call__(self, data: dict) -> dict:
        out = self.matcher.match(_tensor_to_uint8(data["image0"]), _tensor_to_uint8(data["image1"]))
        return {k: torch.from_numpy(np.asarray(v)) for k, v in out.items()}


class RotationTTA:
    """Test-time rotation augmentation of a pair: the dense model runs on (image0, image1) and on
    (image0, image1 rotated by 180 deg); the orientation with more matches wins (ties: upright) and
    image-1 keypoints are rotated back (``x -> W - 1 - x``, hloc frame). SGFormer, like LoFTR, is not
    rotation invariant; this recovers pairs where one view is upside down (Middlebury temple)."""

    def __init__(self, model: dense.DenseModel):
        self.model = model
        self.provenance = {**model.provenance, "rotation_tta": [0, 180]}
        self.rotated = 0
        self.calls = 0

    def __call__(self, data: dict) -> dict:
        self.calls += 1
        up = self.model({"image0": data["image0"], "image1": data["image1"]})
        rot = self.model({"image0": data["image0"], "image1": torch.flip(data["image1"], (-2, -1))})
        if len(rot["scores"]) <= len(up["scores"]):
            return up
        self.rotated += 1
        h, w = data["image1"].shape[-2:]
        k1 = rot["keypoints1"].clone()
        k1[:, 0] = (w - 1) - k1[:, 0]
        k1[:, 1] = (h - 1) - k1[:, 1]
        return {"keypoints0": rot["keypoints0"], "keypoints1": k1, "scores": rot["scores"]}


@dataclass
class MatchingSetup:
    """What :func:`run_dense` needs: the dense conf and, for SIFT / rotation TTA, the hook."""

    name: str
    label: str
    conf: dict
    hook: Callable | None = None
    info: dict = field(default_factory=dict)


def missing_demo_weights_message(path: Path | None = None) -> str:
    path = matchers.DEMO_WEIGHTS if path is None else path
    return (f"The shipped SGFormer demo weights are missing: {path}. Train or copy a checkpoint "
            "there, pass another one with --weights PATH, or use --preset tiny for randomly "
            "initialised weights (meaningless matches; for testing the pipeline only).")


def matching_setup(matcher: str = "sgformer", conf_name: str = "sgformer_aachen",
                   weights: str | Path | None = "demo", preset: str | None = None,
                   match_threshold: float | None = None, rotation_tta: bool = False,
                   device: str | None = None, resize_max: int | None = None) -> MatchingSetup:
    """Dense conf + hook for ``matcher`` = ``sgformer`` (the network; ``weights`` "demo", a path,
    or None with ``preset`` for random weights), ``sift`` (OpenCV SIFT through the same dense
    aggregation, exact keypoints: 0.5 px cells, no sub-bins) or a pretrained sparse baseline
    (``disk_lg``, ``aliked_lg``, ``xfeat``, ``xfeat_lg``; same rule as SIFT). ``resize_max`` overrides the conf's
    longest image side (1024)."""
    if matcher not in MATCHER_NAMES:
        raise LocalizationError(f"--matcher must be one of {MATCHER_NAMES}, not {matcher!r}")
    if conf_name not in confs:
        raise LocalizationError(f"Unknown dense conf {conf_name!r}; known: {sorted(confs.confs)}")
    conf = confs.get(conf_name)
    if resize_max is not None:
        conf["preprocessing"]["resize_max"] = int(resize_max)
    if matcher == "sift":
        conf["output"] = conf["output"].replace("sgformer", "sift")
        conf["max_error"], conf["cell_size"] = 0.5, 0.5
        conf["model"] = {**conf["model"], "name": "sift", "weights": None}
        return MatchingSetup("sift", "sift", conf, SiftHook(), {"matcher": "sift-opencv"})
    if matcher in matchers.BASELINES:
        try:
            hook = SparseHook(matcher, device)
        except matchers.MatcherError as err:
            raise LocalizationError(str(err)) from None
        conf["output"] = conf["output"].replace("sgformer", matcher)
        conf["max_error"], conf["cell_size"] = 0.5, 0.5  # detector keypoints, kept as detected
        conf["preprocessing"]["grayscale"] = matcher.startswith("xfeat")  # DISK / ALIKED look at colour
        conf["preprocessing"]["dfactor"] = 8
        conf["model"] = {**conf["model"], "name": matcher, "weights": None}
        return MatchingSetup(matcher, matcher, conf, hook, dict(hook.provenance))
    if weights in (None, "") and preset is None:
        weights = "demo"
    if weights == "demo":
        if not matchers.DEMO_WEIGHTS.is_file():
            raise LocalizationError(missing_demo_weights_message())
        label = "sgformer"
    elif weights is not None:
        weights = str(Path(weights).expanduser().resolve())
        if not Path(weights).is_file():
            raise LocalizationError(f"SGFormer checkpoint not found: {weights}")
        label = f"sgformer:{Path(weights).name}"
    else:
        label = f"sgformer@{preset}(random)"
        logger.warning("SGFormer with randomly initialised weights (--preset %s without --weights): "
                       "the matches are meaningless; use this to test the pipeline only.", preset)
    conf["model"].update(weights=weights, preset=preset)
    if match_threshold is not None:
        conf["model"]["match_threshold"] = float(match_threshold)
    hook = None
    if rotation_tta:
        model = dense.DenseModel(conf["model"]).eval()
        if device is not None:
            model = model.to(device)
        hook = RotationTTA(model)
        conf["output"] += "-rot"
        label += "+rot180"
    return MatchingSetup("sgformer", label, conf, hook,
                         {"weights": weights, "preset": preset, "rotation_tta": rotation_tta})


def run_dense(setup: MatchingSetup, pairs: Path, image_dir: Path, export_dir: Path | None = None,
              features: Path | None = None, matches: Path | None = None, max_kps: int | None = 8192,
              overwrite: bool = False, num_workers: int | None = None) -> tuple[Path, Path]:
    """:func:`sgformer_hloc.dense.main` with the set-up's conf and hook. Images are decoded by
    dense's spawned DataLoader workers on runs of 16 pairs or more (``num_workers`` None: the
    machine's default; 0: in this process)."""
    return dense.main(setup.conf, pairs, image_dir, export_dir=export_dir, features=features,
                      matches=matches, max_kps=max_kps, overwrite=overwrite, matcher=setup.hook,
                      num_workers=num_workers)


# =============================================================================================
# Inputs: query lists, models, pairs
# =============================================================================================
def expand_paths(patterns: str | Path | Sequence[str | Path]) -> list[Path]:
    """Files named by paths or glob patterns (sorted per pattern); a pattern matching nothing is an
    error naming it."""
    if isinstance(patterns, (str, Path)):
        patterns = [patterns]
    out: list[Path] = []
    for p in patterns:
        p = str(p)
        hits = sorted(glob.glob(p)) if any(c in p for c in "*?[") else ([p] if Path(p).is_file() else [])
        if not hits:
            raise LocalizationError(f"No query list found at {p}")
        out.extend(Path(h) for h in hits)
    return list(dict.fromkeys(out))


def condition_of(list_path: Path) -> str:
    """``day_time_queries_with_intrinsics.txt`` -> ``day`` (the condition a query list holds)."""
    stem = list_path.name
    for suffix in ("_time_queries_with_intrinsics.txt", "_queries_with_intrinsics.txt", ".txt"):
        if stem.endswith(suffix):
            return stem[: -len(suffix)] or stem
    return stem


@dataclass
class Queries:
    """Queries with intrinsics: {name: pycolmap.Camera}, their condition and source list."""

    cameras: dict[str, pycolmap.Camera]
    condition: dict[str, str]
    source: dict[str, Path]

    @property
    def names(self) -> list[str]:
        return list(self.cameras)


def read_queries(paths: str | Path | Sequence[str | Path]) -> Queries:
    """Parse queries-with-intrinsics lists (``name MODEL W H p1 p2 ...``; blank and ``#`` lines
    skipped). Bad lines, unknown camera models, wrong parameter counts and duplicate names raise one
    :class:`LocalizationError` listing them with file and line."""
    files = expand_paths(paths)
    cameras: dict[str, pycolmap.Camera] = {}
    condition: dict[str, str] = {}
    source: dict[str, Path] = {}
    bad: list[str] = []
    for path in files:
        for lineno, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            where = f"{path}:{lineno}"
            if len(parts) < 5:
                bad.append(f"  {where}: expected 'name MODEL WIDTH HEIGHT params...', got {raw!r}")
                continue
            name, model = parts[0], parts[1]
            try:
                width, height = int(parts[2]), int(parts[3])
                params = np.array([float(v) for v in parts[4:]], np.float64)
                expected = len(pycolmap.Camera.create_from_model_name(0, model, 1.0, width, height).params)
            except (ValueError, TypeError, RuntimeError):
                bad.append(f"  {where}: unknown camera model or bad numbers in {raw!r}")
                continue
            if len(params) != expected:
                bad.append(f"  {where}: {model} takes {expected} parameters, got {len(params)} in {raw!r}")
                continue
            cam = pycolmap.Camera(model=model, width=width, height=height, params=params)
            if name in cameras:
                bad.append(f"  {where}: duplicate query {name} (first in {source[name]})")
                continue
            cameras[name], condition[name], source[name] = cam, condition_of(path), path
    if bad:
        raise LocalizationError(f"{len(bad)} bad line(s) in the query list(s):\n" + "\n".join(bad[:30]))
    if not cameras:
        raise LocalizationError(f"No queries in {', '.join(map(str, files))}")
    basenames: dict[str, str] = {}
    clashes = []
    for name in cameras:
        other = basenames.setdefault(Path(name).name, name)
        if other != name:
            clashes.append(f"  {other} and {name}")
    if clashes:
        raise LocalizationError("Submission files name queries by file name only, but these queries "
                                "share one:\n" + "\n".join(clashes[:20]))
    return Queries(cameras, condition, source)


def check_query_images(queries: Queries, image_dir: Path) -> None:
    """Every query image exists under ``image_dir`` (one error naming the missing ones and their lists)."""
    missing = [n for n in queries.names if not (image_dir / n).is_file()]
    if missing:
        lists = sorted({str(queries.source[n]) for n in missing})
        shown = "\n".join(f"  {image_dir / n}" for n in missing[:20])
        more = f"\n  ... and {len(missing) - 20} more" if len(missing) > 20 else ""
        raise LocalizationError(f"{len(missing)} of {len(queries.names)} queries listed in "
                                f"{', '.join(lists)} have no image:\n{shown}{more}")


def load_model(path: str | Path, what: str = "reference model") -> pycolmap.Reconstruction:
    """A COLMAP model (binary or text) with at least one registered image, or a clear error."""
    path = Path(path)
    if not path.is_dir():
        raise LocalizationError(f"The {what} {path} does not exist (expected a COLMAP model folder "
                                "with cameras, images and points3D .bin or .txt)")
    has = {p.name for p in path.iterdir()}
    if not ({"cameras.bin", "images.bin"} <= has or {"cameras.txt", "images.txt"} <= has):
        raise LocalizationError(f"The {what} {path} holds no COLMAP model (expected cameras.bin, "
                                f"images.bin, points3D.bin or the .txt versions; found "
                                f"{sorted(has)[:10]})")
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises plain RuntimeError / ValueError
        raise LocalizationError(f"Cannot read the {what} {path}: {err}") from None
    if rec.num_reg_images() == 0:
        raise LocalizationError(f"The {what} {path} has no registered images "
                                f"({rec.num_images()} images, none with a pose)")
    return rec


def model_names(rec: pycolmap.Reconstruction) -> set[str]:
    return {im.name for im in rec.images.values() if im.has_pose}


def read_query_pairs(path: Path, queries: Queries, rec: pycolmap.Reconstruction,
                     num_loc: int | None = None) -> dict[str, list[str]]:
    """{query: [db, ...]} from a retrieval pairs file, first ``num_loc`` per query. Pairs of images
    that are not queries are ignored (logged); db images absent from the model are an error
    naming the file."""
    retrieved = hio.parse_retrieval(path)
    in_model = model_names(rec)
    out: dict[str, list[str]] = {}
    absent: set[str] = set()
    ignored = 0
    for q, dbs in retrieved.items():
        if q not in queries.cameras:
            ignored += 1
            continue
        dbs = list(dict.fromkeys(dbs))
        absent |= {d for d in dbs if d not in in_model}
        out[q] = dbs[:num_loc] if num_loc else dbs
    if absent:
        shown = sorted(absent)
        raise LocalizationError(f"{path} pairs queries with {len(shown)} images that are not "
                                f"registered in the reference model: {shown[:10]}"
                                f"{' ...' if len(shown) > 10 else ''}")
    if ignored:
        logger.info("%s: ignored the pairs of %d images that are not in the query lists.", path, ignored)
    if not out:
        raise LocalizationError(f"{path} holds no pair of a listed query (first query: "
                                f"{queries.names[0]})")
    return out


def check_pairs_in_model(pairs: Sequence[tuple[str, str]], rec: pycolmap.Reconstruction,
                         path: Path | str) -> None:
    absent = sorted({n for p in pairs for n in p} - model_names(rec))
    if absent:
        raise LocalizationError(f"{path} names {len(absent)} images that are not registered in the "
                                f"reference model: {absent[:10]}{' ...' if len(absent) > 10 else ''}")


# =============================================================================================
# Reference model: dense matching + known-pose triangulation
# =============================================================================================
def remove_match_files(features: Path, matches: Path) -> None:
    """Delete a run's features and matches files and the matches journal (``--overwrite``)."""
    import shutil

    for p in (features, matches):
        if p.exists():
            p.unlink()
    work = matches.with_name(matches.name + ".sgformer-work")
    if work.is_dir():
        shutil.rmtree(work)


def _file_digest(paths: Iterable[Path]) -> str:
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _model_files(path: Path) -> list[Path]:
    return [p for p in Path(path).iterdir() if p.suffix in (".bin", ".txt") and
            p.stem in ("cameras", "images", "points3D", "rigs", "frames")]


def _matches_fingerprint(matches: Path) -> str:
    with hio.open_h5(matches, "r") as fd:
        v = fd.attrs.get("sgformer_fingerprint", "")
    return v.decode() if isinstance(v, bytes) else str(v)


@dataclass
class Reference:
    model: pycolmap.Reconstruction
    model_dir: Path
    features: Path
    matches: Path
    db_pairs: Path | None
    info: dict


def build_reference(reference_model: str | Path, image_dir: Path, outputs: Path,
                    setup: MatchingSetup, num_covis: int = 20, db_pairs: Path | None = None,
                    max_kps: int = 8192, verification_max_error: float = 4.0,
                    two_view_tracks: bool = True, overwrite: bool = False) -> Reference:
    """Re-triangulate a reference model with the matcher (known poses). Reuses matches and the
    triangulated model when nothing changed, unless ``overwrite``.

    ``two_view_tracks``: keep 3D points seen by two db images only. COLMAP's triangulator drops
    them by default (``ignore_two_view_tracks``); with known, verified poses they are sound, and on
    small db sets they are most of the points (rendered 8-view world: 290 points instead of 33)."""
    t0 = time.perf_counter()
    reference_model = Path(reference_model)
    rec = load_model(reference_model)
    outputs.mkdir(parents=True, exist_ok=True)
    if db_pairs is None:
        if rec.num_points3D() > 0:
            pairs = retrieval.covisibility_pairs(rec, num_covis)
            db_pairs = outputs / f"pairs-db-covis{num_covis}.txt"
        else:
            logger.info("The reference model has no 3D points: db pairs from camera poses.")
            pairs = hio.unique_pairs(retrieval.pairs_from_poses(
                retrieval.reconstruction_poses(rec), num_covis, rotation_threshold=90.0))
            db_pairs = outputs / f"pairs-db-poses{num_covis}.txt"
        if not pairs:
            raise LocalizationError(f"No db pairs can be formed from {reference_model} "
                                    f"({rec.num_reg_images()} registered images)")
        hio.write_pairs(db_pairs, pairs)
    else:
        pairs = hio.unique_pairs(hio.parse_pairs(db_pairs))
        check_pairs_in_model(pairs, rec, db_pairs)
    unpaired = sorted(model_names(rec) - {n for p in pairs for n in p})
    if unpaired:
        raise LocalizationError(f"{len(unpaired)} registered images of {reference_model} are in no "
                                f"db pair of {db_pairs}: {unpaired[:10]}")
    logger.info("Reference: %d registered images, %d db pairs (%s).", rec.num_reg_images(),
                len(pairs), db_pairs.name)
    features = outputs / f"feats_{setup.conf['output']}.h5"
    matches = outputs / f"{setup.conf['output']}_{db_pairs.stem}.h5"
    if overwrite:  # start from scratch: the localization pass must never rebuild db keypoints
        remove_match_files(features, matches)
    run_dense(setup, db_pairs, image_dir, features=features, matches=matches, max_kps=max_kps)
    sfm_dir = outputs / f"sfm_{setup.conf['output']}"
    marker = sfm_dir / "triangulation.json"
    stamp = {"reference": str(reference_model.resolve()),
             "reference_sha256": _file_digest(_model_files(reference_model)),
             "db_pairs_sha256": _file_digest([db_pairs]),
             "matches_fingerprint": _matches_fingerprint(matches),
             "verification_max_error": verification_max_error, "two_view_tracks": two_view_tracks,
             "version": sgformer_hloc.__version__}
    mapper_options = {"triangulation": {"ignore_two_view_tracks": not two_view_tracks}}
    reused = False
    if not overwrite and marker.exists() and (sfm_dir / "points3D.bin").exists():
        try:
            reused = json.loads(marker.read_text())["inputs"] == stamp
        except (json.JSONDecodeError, KeyError):
            reused = False
    if reused:
        model = pycolmap.Reconstruction(str(sfm_dir))
        logger.info("Reusing the triangulated model %s (%d points; --overwrite to redo).", sfm_dir,
                    model.num_points3D())
    else:
        if marker.exists():
            marker.unlink()
        model = colmap.triangulation_from_reference(sfm_dir, reference_model, image_dir, db_pairs,
                                                    features, matches, verification="poses",
                                                    max_error=verification_max_error,
                                                    mapper_options=mapper_options)
        hio.write_json_atomic(marker, {"inputs": stamp, "num_points3D": model.num_points3D()})
    info = {"num_reg_images": model.num_reg_images(), "num_points3D": model.num_points3D(),
            "mean_track_length": float(model.compute_mean_track_length()) if model.num_points3D() else 0.0,
            "mean_reprojection_error": float(model.compute_mean_reprojection_error())
            if model.num_points3D() else float("nan"),
            "num_db_pairs": len(pairs), "reused": reused, "seconds": time.perf_counter() - t0}
    logger.info("Reference model %s: %d images, %d points, mean track %.2f, reprojection error "
                "%.2f px.", sfm_dir, info["num_reg_images"], info["num_points3D"],
                info["mean_track_length"], info["mean_reprojection_error"])
    if model.num_points3D() == 0:
        logger.warning("Triangulation produced no 3D point: every query will fail. Check the "
                       "matches (%s) and the reference poses.", matches)
    return Reference(model, sfm_dir, features, matches, db_pairs, info)


# =============================================================================================
# Localization
# =============================================================================================
def covisibility_clusters(rec: pycolmap.Reconstruction, db_names: Sequence[str]) -> list[list[str]]:
    """Connected components of the db images that share 3D points (hloc's
    ``do_covisibility_clustering``), largest first, ties by first retrieval rank."""
    images = {n: rec.find_image_with_name(n) for n in db_names}
    points = {n: {p.point3D_id for p in im.points2D if p.has_point3D()} if im is not None else set()
              for n, im in images.items()}
    parent = {n: n for n in db_names}

    def find(x: str) -> str:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    owner: dict[int, str] = {}
    for n in db_names:
        for pid in points[n]:
            other = owner.setdefault(pid, n)
            if other != n:
                ra, rb = find(other), find(n)
                if ra != rb:
                    parent[rb] = ra
    groups: dict[str, list[str]] = {}
    for n in db_names:
        groups.setdefault(find(n), []).append(n)
    rank = {n: i for i, n in enumerate(db_names)}
    return sorted(groups.values(), key=lambda g: (-len(g), rank[g[0]]))


def localize_queries(rec: pycolmap.Reconstruction, queries: Queries, retrieved: Mapping[str, list[str]],
                     features: Path, matches: Path, ransac_thresh: float = 12.0,
                     covisibility_clustering: bool = False, seed: int = 0,
                     refinement: dict | None = None) -> dict[str, dict]:
    """Pose of every query (in the query-list order). Result per query: ``success``,
    ``cam_from_world`` (Rigid3d or None), ``num_inliers``, ``num_correspondences``, ``db`` (the
    retrieved images), ``reason`` for failures."""
    estimation = {"ransac": {"max_error": float(ransac_thresh), "random_seed": int(seed)}}
    results: dict[str, dict] = {}
    for name in progress(queries.names, desc="localization", unit="query"):
        camera = queries.cameras[name]
        dbs = list(retrieved.get(name, []))
        entry: dict[str, Any] = {"success": False, "cam_from_world": None, "num_inliers": 0,
                                 "num_correspondences": 0, "db": dbs, "condition": queries.condition[name]}
        if not dbs:
            entry["reason"] = "no retrieved db image"
            results[name] = entry
            continue
        groups = covisibility_clusters(rec, dbs) if covisibility_clustering else [dbs]
        best = None
        for group in groups:
            p2d, p3d, _ = colmap.query_2d3d(rec, features, matches, name, group)
            entry["num_correspondences"] = max(entry["num_correspondences"], len(p2d))
            ret = colmap.localize(rec, camera, p2d, p3d, ransac_thresh, estimation=estimation,
                                  refinement=refinement)
            if ret is not None and (best is None or ret["num_inliers"] > best[0]["num_inliers"]):
                best = (ret, group, len(p2d))
        if best is None:
            entry["reason"] = (f"{entry['num_correspondences']} 2D-3D correspondences, no pose"
                               if entry["num_correspondences"] >= 4 else
                               f"only {entry['num_correspondences']} 2D-3D correspondences")
        else:
            ret, group, n = best
            entry.update(success=True, cam_from_world=ret["cam_from_world"],
                         num_inliers=int(ret["num_inliers"]), num_correspondences=n)
            if covisibility_clustering:
                entry["cluster"] = group
                entry["num_clusters"] = len(groups)
        results[name] = entry
    return results


def fill_failed_poses(results: dict[str, dict], rec: pycolmap.Reconstruction) -> list[str]:
    """Give each failed query the pose of its best retrieved registered db image; returns the names."""
    filled = []
    for name, r in results.items():
        if r["success"]:
            continue
        for db in r["db"]:
            image = rec.find_image_with_name(db)
            if image is not None and image.has_pose:
                r["cam_from_world"] = image.cam_from_world()
                r["filled_from"] = db
                filled.append(name)
                break
    return filled


def validate_submission(path: str | Path, query_names: Sequence[str],
                        allow_missing: Iterable[str] = ()) -> int:
    """Check an Aachen / visuallocalization.net submission: lines ``name qw qx qy qz tx ty tz``,
    names are file names only, each listed query exactly once (except ``allow_missing``), no other
    names, finite numbers, unit quaternions. Returns the number of lines; raises
    :class:`SubmissionError` listing every problem."""
    path = Path(path)
    expected = {Path(n).name for n in query_names}
    may_miss = {Path(n).name for n in allow_missing}
    seen: dict[str, int] = {}
    problems: list[str] = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for lineno, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            problems.append(f"line {lineno}: empty line")
            continue
        if len(parts) != 8:
            problems.append(f"line {lineno}: {len(parts)} fields, expected 8 (name qw qx qy qz tx ty tz)")
            continue
        name = parts[0]
        if "/" in name or "\\" in name:
            problems.append(f"line {lineno}: {name!r} is a path; write the file name only")
        if name in seen:
            problems.append(f"line {lineno}: {name} listed again (first on line {seen[name]})")
        seen.setdefault(name, lineno)
        if Path(name).name not in expected:
            problems.append(f"line {lineno}: {name} is not a listed query")
        try:
            values = np.array([float(v) for v in parts[1:]])
        except ValueError:
            problems.append(f"line {lineno}: non-numeric pose values")
            continue
        if not np.all(np.isfinite(values)):
            problems.append(f"line {lineno}: non-finite pose values")
        elif abs(np.linalg.norm(values[:4]) - 1.0) > 1e-6:
            problems.append(f"line {lineno}: quaternion norm {np.linalg.norm(values[:4]):.9f} != 1")
    missing = sorted(expected - {Path(n).name for n in seen} - may_miss)
    if missing:
        problems.append(f"{len(missing)} listed queries have no line: {missing[:10]}"
                        f"{' ...' if len(missing) > 10 else ''}")
    if problems:
        raise SubmissionError(f"{path} is not a valid submission ({len(problems)} problems):\n  "
                              + "\n  ".join(problems[:30]))
    return len(lines)


def parse_thresholds(text: str | Sequence[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    """``aachen`` | ``paper`` | ``"0.25,2 0.5,5 5,10"`` -> ((m, deg), ...)."""
    if not isinstance(text, str):
        return tuple((float(a), float(b)) for a, b in text)
    if text in THRESHOLD_SETS:
        return THRESHOLD_SETS[text]
    try:
        out = tuple(tuple(float(v) for v in item.split(",")) for item in text.replace(";", " ").split())
    except ValueError:
        out = ()
    if not out or any(len(t) != 2 for t in out):
        raise LocalizationError(f"--thresholds takes 'aachen', 'paper' or 'M,DEG M,DEG ...', not {text!r}")
    return out  # type: ignore[return-value]


def evaluate(submission: Path, ground_truth: Path | Mapping[str, np.ndarray], queries: Queries,
             thresholds: Sequence[tuple[float, float]]) -> dict:
    """Recall and median errors of a submission file against ground-truth poses, per condition and
    overall; queries missing from the submission count as failures."""
    estimates = M.read_pose_file(submission)
    gt = M.read_pose_file(ground_truth) if isinstance(ground_truth, (str, Path)) else dict(ground_truth)
    gt_base = {Path(n).name: T for n, T in gt.items()}
    without = [n for n in queries.names if Path(n).name not in gt_base]
    if without:
        logger.warning("%d queries have no ground-truth pose and are not evaluated: %s", len(without),
                       without[:5])
    out: dict[str, dict] = {}
    conditions = list(dict.fromkeys(queries.condition[n] for n in queries.names))
    for cond in conditions + (["all"] if len(conditions) > 1 else []):
        names = [n for n in queries.names if (cond == "all" or queries.condition[n] == cond)
                 and Path(n).name in gt_base]
        if not names:
            continue
        r = M.localization_recall(estimates, {Path(n).name: gt_base[Path(n).name] for n in names},
                                  thresholds)
        r["errors"] = {k: [float(v) for v in e] for k, e in r["errors"].items()}
        out[cond] = r
    return out


def recall_table(evals: Mapping[str, Mapping[str, dict]], thresholds: Sequence[tuple[float, float]]) -> str:
    """Markdown table: one row per (method, condition), recall in % at each threshold + medians."""
    heads = [f"{m:g} m, {d:g} deg" for m, d in thresholds]
    lines = ["| method | condition | queries | " + " | ".join(heads) + " | median t (m) | median R (deg) |",
             "|---" * (5 + len(heads)) + "|"]
    for method, per in evals.items():
        for cond, r in per.items():
            vals = " | ".join(f"{100 * v:.1f}" for v in r["recall"])
            lines.append(f"| {method} | {cond} | {r['num_queries']} | {vals} | {r['median_t']:.3f} | "
                         f"{r['median_R']:.2f} |")
    return "\n".join(lines)


def _jsonable(x: Any) -> Any:
    if isinstance(x, pycolmap.Rigid3d):
        return {"qvec_wxyz": np.asarray(x.rotation.quat)[[3, 0, 1, 2]].tolist(),
                "tvec": np.asarray(x.translation).tolist()}
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


def main(reference: str | Path, image_dir: str | Path, queries: str | Path | Sequence[str | Path],
         outputs: str | Path, query_pairs: str | Path | None = None, matcher: str = "sgformer",
         weights: str | Path | None = "demo", preset: str | None = None,
         conf_name: str = "sgformer_aachen", features: str | Path | None = None,
         matches: str | Path | None = None, num_covis: int = 20, db_pairs: str | Path | None = None,
         num_loc: int | None = None, retrieval_method: str = "vlad", num_retrieved: int = 20,
         ransac_thresh: float = 12.0, covisibility_clustering: bool = False,
         fill_failed: bool = False, ground_truth: str | Path | Mapping | None = None,
         thresholds: str | Sequence[tuple[float, float]] = "aachen", seed: int = 0,
         results_name: str | None = None, overwrite: bool = False, match_threshold: float | None = None,
         two_view_tracks: bool = True, setup: MatchingSetup | None = None) -> dict:
    """Localize the queries against the reference model; returns the report dict (also written
    as ``<results_name>_report.json`` next to the submission ``<results_name>.txt``)."""
    t_start = time.perf_counter()
    image_dir, outputs = Path(image_dir), Path(outputs)
    if not image_dir.is_dir():
        raise LocalizationError(f"Image folder not found: {image_dir}")
    thresholds = parse_thresholds(thresholds)
    q = read_queries(queries)
    check_query_images(q, image_dir)
    setup = setup or matching_setup(matcher, conf_name, weights, preset, match_threshold)
    outputs.mkdir(parents=True, exist_ok=True)

    # inputs first: fail before any matching
    input_model = load_model(reference)
    clash = sorted(set(q.names) & model_names(input_model))
    if clash:
        raise LocalizationError(f"{len(clash)} queries are also images of the reference model: {clash[:5]}")
    retrieved = None
    if query_pairs is not None:
        query_pairs = Path(query_pairs)
        retrieved = read_query_pairs(query_pairs, q, input_model, num_loc)
    if (features is None) != (matches is None):
        raise LocalizationError("--features and --matches go together (the files the reference "
                                "model was built from)")

    # 1. reference model
    if features is not None:
        rec = input_model
        features, matches = Path(features), Path(matches)
        for p in (features, matches):
            if not p.is_file():
                raise LocalizationError(f"Reference file not found: {p}")
        ref = Reference(rec, Path(reference), features, matches, None,
                        {"num_reg_images": rec.num_reg_images(), "num_points3D": rec.num_points3D(),
                         "given": True})
        if rec.num_points3D() == 0:
            raise LocalizationError(f"The reference model {reference} has no 3D points to localize "
                                    "against")
    else:
        ref = build_reference(reference, image_dir, outputs, setup, num_covis,
                              Path(db_pairs) if db_pairs else None,
                              two_view_tracks=two_view_tracks, overwrite=overwrite)
    rec = ref.model
    db_names = sorted(model_names(rec))

    # 2. query pairs
    if retrieved is not None:
        pair_source = str(query_pairs)
    else:
        k = min(num_retrieved, len(db_names))
        pairs = retrieval.retrieve(image_dir, q.names, db_names, k,
                                   descriptors=outputs / f"global-{retrieval_method}.h5",
                                   method=retrieval_method, seed=seed, overwrite=overwrite)
        retrieved = {}
        for a, b in pairs:
            retrieved.setdefault(a, []).append(b)
        pair_source = f"built-in retrieval ({retrieval_method}, top {k})"
    loc_pairs_path = outputs / f"pairs-query-{setup.conf['output']}.txt"
    loc_pairs = [(a, b) for a in q.names for b in retrieved.get(a, [])]
    if not loc_pairs:
        raise LocalizationError(f"No query pairs ({pair_source})")
    hio.write_pairs(loc_pairs_path, loc_pairs)
    logger.info("Query pairs: %d (%d queries) from %s.", len(loc_pairs), len(retrieved), pair_source)

    # 3. matching (localization pass) and 4. poses
    run_dense(setup, loc_pairs_path, image_dir, features=ref.features, matches=ref.matches,
              max_kps=None)  # never overwrite here: it would rebuild the db keypoints
    results = localize_queries(rec, q, retrieved, ref.features, ref.matches, ransac_thresh,
                               covisibility_clustering, seed)
    failed = [n for n, r in results.items() if not r["success"]]
    filled = fill_failed_poses(results, rec) if fill_failed else []
    n_ok = len(results) - len(failed)
    logger.info("Localized %d / %d queries (%d failed%s).", n_ok, len(results), len(failed),
                f", {len(filled)} filled with the best retrieved db pose" if fill_failed else "")
    for name in failed:
        logger.info("  failed: %s (%s)%s", name, results[name].get("reason", ""),
                    f" -> filled from {results[name]['filled_from']}" if name in filled else "")

    # 5. submission, validation, evaluation, report
    results_name = results_name or f"results_{setup.conf['output']}"
    submission = outputs / f"{results_name}.txt"
    poses = {n: r["cam_from_world"] for n, r in results.items() if r["cam_from_world"] is not None}
    colmap.write_poses(poses, submission)
    unfilled = sorted(set(failed) - set(filled))
    num_lines = validate_submission(submission, q.names, allow_missing=unfilled)
    logger.info("Wrote %s (%d lines, validated%s).", submission, num_lines,
                f"; {len(unfilled)} failed queries left out, --fill-failed writes them" if unfilled else "")
    evals = {}
    if ground_truth is not None:
        evals = evaluate(submission, ground_truth, q, thresholds)
        for cond, r in evals.items():
            logger.info("Recall %s: %s, median %.3f m / %.2f deg", cond,
                        ", ".join(f"{100 * v:.1f}% @ ({m:g} m, {d:g} deg)"
                                  for v, (m, d) in zip(r["recall"], thresholds)),
                        r["median_t"], r["median_R"])
    report = {
        "job": JOB, "version": sgformer_hloc.__version__, "matcher": setup.label,
        "settings": {"reference": str(reference), "image_dir": str(image_dir),
                     "queries": [str(p) for p in dict.fromkeys(q.source.values())],
                     "query_pairs": pair_source, "num_loc": num_loc, "ransac_thresh": ransac_thresh,
                     "covisibility_clustering": covisibility_clustering, "fill_failed": fill_failed,
                     "seed": seed, "conf": setup.conf, "thresholds": thresholds, **setup.info},
        "reference": ref.info, "reference_model": str(ref.model_dir),
        "reference_features": str(ref.features), "reference_matches": str(ref.matches),
        "query_pairs_file": str(loc_pairs_path), "num_queries": len(results), "num_localized": n_ok,
        "num_failed": len(failed), "failed": failed, "filled": filled,
        "submission": str(submission), "submission_lines": num_lines,
        "evaluation": evals, "seconds": time.perf_counter() - t_start,
        "queries": {n: {k: v for k, v in r.items()} for n, r in results.items()},
    }
    report_path = outputs / f"{results_name}_report.json"
    hio.write_json_atomic(report_path, _jsonable(report))
    report["report_path"] = report_path
    report["table"] = recall_table({setup.label: evals}, thresholds) if evals else ""
    return report


# =============================================================================================
# CLI
# =============================================================================================
CLI_ERRORS = (DatasetError, SubmissionError, matchers.MatcherError, sgformer_hloc.CheckpointError,
              ImageError, hio.FileLockedError, hio.JournalError, hio.PairsFileError,
              dense.DenseMatchingError, retrieval.RetrievalError, FileNotFoundError)


def run_cli(job: str, fn: Callable[[], Any]) -> Any:
    """Input errors become one line on stderr and exit status 1 (``--verbose`` logs the traceback)."""
    try:
        return fn()
    except CLI_ERRORS as err:
        logger.debug("error", exc_info=True)
        sys.exit(f"{job}: error: {err}")


def add_matcher_arguments(parser: argparse.ArgumentParser, default_conf: str = "sgformer_aachen") -> None:
    g = parser.add_argument_group("matcher")
    g.add_argument("--matcher", choices=MATCHER_NAMES, default="sgformer",
                   help="sgformer (dense SGFormer, default), sift (OpenCV SIFT + mutual ratio test "
                        "through the same aggregation; the classical baseline), or a pretrained sparse "
                        "baseline: disk_lg, aliked_lg, xfeat, xfeat_lg (optional wheels, README 'Baselines')")
    g.add_argument("--weights", default=None,
                   help="SGFormer checkpoint: 'demo' (the shipped sgformer_hloc/weights/demo.pt, "
                        "default) or a path")
    g.add_argument("--preset", choices=["tiny", "outdoor"], default=None,
                   help="with no --weights: randomly initialised weights of this preset (pipeline "
                        "tests only; default: the checkpoint's preset)")
    g.add_argument("--conf", default=default_conf, choices=list(confs.confs),
                   help=f"dense-matching conf (default: {default_conf})")
    g.add_argument("--match-threshold", type=float, default=None,
                   help="SGFormer coarse confidence threshold (default: the conf's 0.2)")
    g.add_argument("--resize-max", type=int, default=None,
                   help="longest image side given to the matcher (default: the conf's, 1024)")


def setup_from_args(args: argparse.Namespace, rotation_tta: bool = False) -> MatchingSetup:
    weights = args.weights if args.weights is not None else (None if args.preset else "demo")
    return matching_setup(args.matcher, args.conf, weights, args.preset, args.match_threshold,
                          rotation_tta=rotation_tta, resize_max=args.resize_max)


def add_localization_arguments(parser: argparse.ArgumentParser, query_pairs_default: str =
                               "the built-in retrieval") -> None:
    g = parser.add_argument_group("localization")
    g.add_argument("--num-covis", type=int, default=20,
                   help="db pairs: top-k covisible images per db image (default: 20)")
    g.add_argument("--query-pairs", type=Path, default=None,
                   help="retrieval pairs file 'query db' (e.g. pairs-query-netvlad50.txt); default: "
                        f"{query_pairs_default}")
    g.add_argument("--num-loc", type=int, default=None,
                   help="keep the first k db images per query of --query-pairs (default: all)")
    g.add_argument("--retrieval", choices=retrieval.METHODS, default="vlad",
                   help="built-in retrieval: VLAD or bag of words over RootSIFT (default: vlad)")
    g.add_argument("--num-retrieved", type=int, default=20,
                   help="built-in retrieval: db images per query (default: 20; aachen: 50)")
    g.add_argument("--ignore-two-view-tracks", action="store_true",
                   help="triangulation: drop points seen by only two db images (COLMAP's default; "
                        "default here: keep them, the poses are known)")
    g.add_argument("--ransac-thresh", type=float, default=12.0,
                   help="absolute-pose RANSAC max reprojection error in px (default: 12, hloc)")
    g.add_argument("--covisibility-clustering", action="store_true",
                   help="try each covisibility cluster of the retrieved images, keep the pose with "
                        "most inliers (hloc; default: all retrieved images at once)")
    g.add_argument("--fill-failed", action="store_true",
                   help="write the best retrieved db image's pose for failed queries (default: "
                        "leave them out of the submission; they are listed in the report)")
    g.add_argument("--seed", type=int, default=0, help="RANSAC / retrieval seed (default: 0)")
    g.add_argument("--thresholds", default="aachen",
                   help="recall thresholds: 'aachen' = (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg) "
                        "(default), 'paper' = (0.25, 2), (0.5, 5), (1, 10), or 'M,DEG M,DEG ...'")
    g.add_argument("--overwrite", action="store_true",
                   help="recompute matches and the triangulation (default: reuse them)")
    g.add_argument("--verbose", action="store_true", help="debug logging (tracebacks of input errors)")
    g.add_argument("--quiet", action="store_true", help="warnings only")


def configure_logging(args: argparse.Namespace) -> None:
    setup_logging(getattr(args, "quiet", False))
    if getattr(args, "verbose", False):
        logging.getLogger("sgformer_hloc").setLevel(logging.DEBUG)


def cli(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        prog="python -m pipelines.localize", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Outputs in OUTPUTS: pairs files, feats_/matches- HDF5 (hloc layout), sfm_<conf>/ "
               "(triangulated model), <name>.txt (submission), <name>_report.json.")
    parser.add_argument("--reference", type=Path, required=True, help="COLMAP model folder (reference poses)")
    parser.add_argument("--images", type=Path, required=True,
                        help="image folder that db and query names are relative to")
    parser.add_argument("--queries", nargs="+", required=True,
                        help="queries-with-intrinsics list(s) or glob(s), 'name MODEL W H params...'")
    parser.add_argument("--outputs", type=Path, required=True, help="output folder")
    parser.add_argument("--features", type=Path, default=None,
                        help="keypoints the reference model was built from (with --matches): skip "
                             "re-triangulation (e.g. a pipelines.reconstruct output)")
    parser.add_argument("--matches", type=Path, default=None, help="matches of --features (HDF5)")
    parser.add_argument("--db-pairs", type=Path, default=None,
                        help="db pairs file for the triangulation (default: from covisibility)")
    parser.add_argument("--ground-truth", type=Path, default=None,
                        help="ground-truth poses 'name qw qx qy qz tx ty tz' (world-to-camera): recall")
    parser.add_argument("--results-name", default=None,
                        help="submission file name without .txt (default: results_<conf output>)")
    add_matcher_arguments(parser)
    add_localization_arguments(parser)
    args = parser.parse_args(argv)
    configure_logging(args)

    def run() -> dict:
        return main(args.reference, args.images, args.queries, args.outputs, args.query_pairs,
                    features=args.features, matches=args.matches, num_covis=args.num_covis,
                    db_pairs=args.db_pairs, num_loc=args.num_loc, retrieval_method=args.retrieval,
                    num_retrieved=args.num_retrieved, ransac_thresh=args.ransac_thresh,
                    covisibility_clustering=args.covisibility_clustering,
                    fill_failed=args.fill_failed, ground_truth=args.ground_truth,
                    thresholds=args.thresholds, seed=args.seed, results_name=args.results_name,
                    overwrite=args.overwrite, two_view_tracks=not args.ignore_two_view_tracks,
                    setup=setup_from_args(args))

    report = run_cli(JOB, run)
    print(f"Localized {report['num_localized']} / {report['num_queries']} queries; submission "
          f"{report['submission']}")
    if report["table"]:
        print(report["table"])
    return report


if __name__ == "__main__":
    cli()
