"""Localization of query images against a COLMAP reference model (hloc's ``localize_sfm``, on
pycolmap 4.2.1): the flow :func:`localize` of the localize and aachen jobs and its parts.

Steps of :func:`localize` (``notes/hloc-interop.md`` sections 3.4-3.7 and 6):

1. **Reference** (:func:`build_reference`). The model gives cameras and poses. Unless the
   ``features/matches`` of a model that was built from them are given (e.g. the output of
   ``pipelines.reconstruct``), the model is re-triangulated with the chosen matcher: db pairs
   (:func:`reference_pairs`: covisibility, top ``num_covis``, images without covisible partners
   get their nearest cameras; a model without points uses poses only), dense matching (reference
   pass, conf ``sgformer_aachen``: 8 px cells, at most 8192 keypoints per image), known-pose
   verification writing **CALIBRATED** two-view geometries (pycolmap 4.2.1 skips UNDEFINED ones,
   hloc's trap) and ``pycolmap.triangulate_points``. Outputs are reused on a rerun (dense
   matching resumes per pair; triangulation is redone only when its inputs changed).
2. **Query pairs** from a retrieval pairs file (:func:`read_query_pairs`, e.g. hloc's
   ``pairs-query-netvlad50.txt``; ``num_loc`` keeps the first k per query) or the built-in
   retrieval (VLAD over RootSIFT; :mod:`sgformer_hloc.retrieval`; ``num_retrieved`` capped by the
   number of db images). Both are known before any matching: :func:`matching_plan` logs the pairs
   to match and the time estimated from the first ones.
3. **Matching** of the query pairs (localization pass: db keypoints fixed).
4. **Pose** (:func:`localize_queries`): every query keypoint matched to a db keypoint with a 3D
   point is a 2D-3D correspondence; ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC,
   ``ransac_thresh`` 12 px, seeded) with the query's intrinsics (:func:`read_queries`); with
   ``covisibility_clustering`` each covisibility cluster of the retrieved images is tried, the
   pose with most inliers wins (hloc). A query is **localized** only when its pose passes the
   inlier rule (:func:`pose_support`: ``min_inliers``, ``min_inlier_ratio``).
5. **Outputs**: the submission ``<name>.txt`` (``name qw qx qy qz tx ty tz``, world-to-camera,
   file name only; :func:`~sgformer_hloc.submissions.validate_submission`), ``<name>_report.json``
   (settings, the matching plan, counts, the failed queries, per-query details) and, with
   ground-truth poses, the submission scored by :mod:`sgformer_hloc.submissions` (recall at
   ``thresholds``, median errors per condition, localized / failed; the scorer's recall table).

Failed queries (too few correspondences, no RANSAC model, or a pose the rule refuses) are counted
and listed in the log and the report, and left out of the submission unless ``fill_failed``,
which writes the pose of the best retrieved db image (:func:`fill_failed_poses`; hloc's behaviour
without clustering; an Aachen submission must list every query).
"""

from __future__ import annotations

import glob
import hashlib
import json
import logging
import re
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from . import __version__, colmap, dense, retrieval
from . import io as hio
from .errors import LocalizationError
from .matching import MatchingSetup, matches_fingerprint, matching_setup, run_dense
from .progress import progress
# the submission's reading, validation, scoring and recall table live in .submissions; the names
# stay importable from here, where the localize flow documents them
from .submissions import (THRESHOLD_SETS, evaluate, parse_thresholds, query_conditions,  # noqa: F401
                          read_ground_truth, recall_table, score_submission, validate_submission)

logger = logging.getLogger(__name__)

#: The inlier rule (:func:`pose_support`; docs/localization_posed.md gives the measurements):
#: at least this many PnP inliers (RANSAC returns a pose for any 4 correspondences). Wrong poses
#: on hololens_room had 4-8 inliers (SIFT), 5-14 (ALIKED + LightGlue), 11-19 (SGFormer); right
#: SIFT poses 33 or more on it, 213 or more on fox.
MIN_INLIERS = 20
#: ... and at least this share of the 2D-3D correspondences: right poses had 0.32 or more on the
#: real scenes, wrong SIFT poses with 32 retrieved images 0.06-0.09; it guards dense matchers,
#: whose hundreds of correspondences can hold 20 chance inliers.
MIN_INLIER_RATIO = 0.1
#: Pairs matched up front (scratch folder) to estimate the matching time (:func:`matching_plan`).
ESTIMATE_PAIRS = 2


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
        for lineno, raw in enumerate(hio.read_text(path, "query list").splitlines(), 1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            parts = hio.split_quoted(line) or []  # a name with spaces is double-quoted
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
    """Names of the registered images (those with a pose)."""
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
    """Every image of ``pairs`` (read from ``path``) is registered in the model, or one error."""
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


@dataclass
class Reference:
    """A reference model to localize against, with the features and matches it was built from."""

    model: pycolmap.Reconstruction
    model_dir: Path
    features: Path
    matches: Path
    db_pairs: Path | None
    info: dict


def reference_pairs(rec: pycolmap.Reconstruction, reference_model: str | Path, outputs: Path,
                    num_covis: int = 20, db_pairs: Path | None = None) -> tuple[Path, list[tuple[str, str]]]:
    """The db pairs of the reference pass and their file: ``db_pairs`` (checked), else the top
    ``num_covis`` covisible images per db image, or for a model without points the nearest
    cameras (``pairs-db-covis<k>.txt`` / ``pairs-db-poses<k>.txt`` in ``outputs``)."""
    outputs.mkdir(parents=True, exist_ok=True)
    if db_pairs is None:
        if rec.num_points3D() > 0:
            pairs = retrieval.covisibility_pairs(rec, num_covis)
            db_pairs = outputs / f"pairs-db-covis{num_covis}.txt"
        else:
            logger.info("The reference model has no 3D points: db pairs from camera poses.")
            poses = retrieval.reconstruction_poses(rec)
            pairs = retrieval.pairs_from_poses(poses, num_covis, rotation_threshold=90.0)
            alone = sorted(set(poses) - {n for p in pairs for n in p})
            if alone:  # no camera within 90 deg (scattered views): the nearest ones, any direction
                logger.info("%d db images have no camera within 90 deg: paired with the %d nearest: %s",
                            len(alone), num_covis, alone[:5])
                pairs += retrieval.pairs_from_poses(poses, num_covis, alone, rotation_threshold=180.0)
            pairs = hio.unique_pairs(pairs)
            db_pairs = outputs / f"pairs-db-poses{num_covis}.txt"
        if not pairs:
            raise LocalizationError(f"No db pairs can be formed from {reference_model} "
                                    f"({rec.num_reg_images()} registered images)")
        hio.write_pairs(db_pairs, pairs)
    else:
        db_pairs = Path(db_pairs)
        pairs = hio.unique_pairs(hio.parse_pairs(db_pairs))
        check_pairs_in_model(pairs, rec, db_pairs)
    return db_pairs, pairs


def reference_files(outputs: Path, setup: MatchingSetup, db_pairs: Path) -> tuple[Path, Path]:
    """The features and matches files of the reference pass (hloc's names)."""
    return (outputs / f"feats_{setup.conf['output']}.h5",
            outputs / f"{setup.conf['output']}_{Path(db_pairs).stem}.h5")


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
    db_pairs, pairs = reference_pairs(rec, reference_model, outputs, num_covis, db_pairs)
    unpaired = sorted(model_names(rec) - {n for p in pairs for n in p})
    if unpaired:
        raise LocalizationError(f"{len(unpaired)} registered images of {reference_model} are in no "
                                f"db pair of {db_pairs}: {unpaired[:10]}")
    logger.info("Reference: %d registered images, %d db pairs (%s).", rec.num_reg_images(),
                len(pairs), db_pairs.name)
    features, matches = reference_files(outputs, setup, db_pairs)
    if overwrite:  # start from scratch: the localization pass must never rebuild db keypoints
        remove_match_files(features, matches)
    run_dense(setup, db_pairs, image_dir, features=features, matches=matches, max_kps=max_kps)
    sfm_dir = outputs / f"sfm_{setup.conf['output']}"
    marker = sfm_dir / "triangulation.json"
    stamp = {"reference": str(reference_model.resolve()),
             "reference_sha256": _file_digest(_model_files(reference_model)),
             "db_pairs_sha256": _file_digest([db_pairs]),
             "matches_fingerprint": matches_fingerprint(matches),
             "verification_max_error": verification_max_error, "two_view_tracks": two_view_tracks,
             "version": __version__}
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


def pose_support(num_inliers: int, num_correspondences: int, min_inliers: int = MIN_INLIERS,
                 min_inlier_ratio: float = MIN_INLIER_RATIO) -> str | None:
    """The inlier rule: None when a RANSAC pose with ``num_inliers`` PnP inliers among
    ``num_correspondences`` 2D-3D correspondences is supported (at least ``min_inliers`` inliers
    and an inlier ratio of at least ``min_inlier_ratio``), else why not. 0 and 0 turn it off."""
    ratio = num_inliers / num_correspondences if num_correspondences else 0.0
    why = ([f"{num_inliers} inliers < {min_inliers}"] if num_inliers < min_inliers else []) + \
        ([f"inlier ratio {ratio:.2f} < {min_inlier_ratio:g}"] if ratio < min_inlier_ratio else [])
    return (f"unsupported pose: {num_inliers} inliers of {num_correspondences} correspondences "
            f"({'; '.join(why)})") if why else None


def localize_queries(rec: pycolmap.Reconstruction, queries: Queries, retrieved: Mapping[str, list[str]],
                     features: Path, matches: Path, ransac_thresh: float = 12.0,
                     covisibility_clustering: bool = False, seed: int = 0,
                     refinement: dict | None = None, min_inliers: int = MIN_INLIERS,
                     min_inlier_ratio: float = MIN_INLIER_RATIO) -> dict[str, dict]:
    """Pose of every query (in the query-list order). Result per query: ``success``,
    ``cam_from_world`` (Rigid3d or None), ``num_inliers``, ``num_correspondences``, ``inlier_ratio``,
    ``db`` (the retrieved images), ``reason`` for failures. A pose the inlier rule refuses
    (:func:`pose_support`) is a failure, ``rejected``, kept as ``rejected_cam_from_world``."""
    estimation = {"ransac": {"max_error": float(ransac_thresh), "random_seed": int(seed)}}
    results: dict[str, dict] = {}
    for name in progress(queries.names, desc="localization", unit="query"):
        camera = queries.cameras[name]
        dbs = list(retrieved.get(name, []))
        entry: dict[str, Any] = {"success": False, "cam_from_world": None, "num_inliers": 0,
                                 "num_correspondences": 0, "inlier_ratio": 0.0, "rejected": False,
                                 "db": dbs, "condition": queries.condition[name]}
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
            inliers = int(ret["num_inliers"])
            entry.update(num_inliers=inliers, num_correspondences=n, inlier_ratio=inliers / n if n else 0.0)
            why = pose_support(inliers, n, min_inliers, min_inlier_ratio)
            if why is None:
                entry.update(success=True, cam_from_world=ret["cam_from_world"])
            else:
                entry.update(rejected=True, rejected_cam_from_world=ret["cam_from_world"], reason=why)
            if covisibility_clustering:
                entry.update(cluster=group, num_clusters=len(groups))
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


# =============================================================================================
# Settings, plan and time estimate
# =============================================================================================
def retrieval_tag(query_pairs: str | Path | None, num_loc: int | None, method: str, k: int) -> str:
    """The retrieval part of a submission's name, with the counts actually used: a pairs file's
    ``pairs-query-<tag>.txt`` (``-top<n>`` with ``num_loc``, n = the most db images a query kept),
    else the built-in ``<method><k>`` (k = ``num_retrieved`` capped by the database size)."""
    if query_pairs is not None:
        m = re.search(r"pairs-query-(.+)\.txt$", Path(query_pairs).name)
        tag = m.group(1) if m else Path(query_pairs).stem
        return tag + (f"-top{num_loc}" if num_loc else "")
    return f"{method}{k}"


def pending_pairs(pairs: Sequence[tuple[str, str]], matches: Path, overwrite: bool = False
                  ) -> list[tuple[str, str]]:
    """The pairs that a run will match: those not in ``matches`` yet (all with ``overwrite``)."""
    if overwrite or not Path(matches).is_file():
        return list(pairs)
    with hio.open_h5(matches, "r") as fd:
        return [p for p in pairs if not hio.has_pair(fd, *p)]


def matching_plan(setup: MatchingSetup, image_dir: Path, db_pending: Sequence[tuple[str, str]],
                  query_pending: Sequence[tuple[str, str]], num_db: int, num_query: int,
                  estimate: bool = True) -> dict:
    """Log the pairs a run will match (db pairs of the reference pass, query pairs of the
    localization pass, those already matched) and, with ``estimate`` and more than
    ``4 * ESTIMATE_PAIRS`` to match, the matching time estimated from the first ``ESTIMATE_PAIRS``
    pending pairs, matched in a scratch folder (the model build not counted; SIFT and the sparse
    baselines cache detections per image, so their full runs are faster than estimated). The dense
    passes then log their progress lines (rate and ETA)."""
    todo = len(db_pending) + len(query_pending)
    plan = {"db_pairs": num_db, "query_pairs": num_query, "pairs_to_match": todo,
            "pairs_reused": num_db + num_query - todo, "seconds_per_pair": None, "estimated_matching_s": None}
    logger.info("Matching plan (%s): %d db pairs (reference pass) + %d query pairs (localization pass); "
                "%d pairs to match, %d already matched.", setup.label, num_db, num_query, todo,
                plan["pairs_reused"])
    first = (list(db_pending) + list(query_pending))[:ESTIMATE_PAIRS]
    if not estimate or todo <= 4 * ESTIMATE_PAIRS:
        return plan
    disabled = logging.root.manager.disable  # the scratch run's own log lines would mislead
    with tempfile.TemporaryDirectory(prefix="sgformer-estimate-") as tmp:
        hio.write_pairs(Path(tmp) / "pairs.txt", first)
        try:
            logging.disable(logging.INFO)
            run_dense(setup, Path(tmp) / "pairs.txt", image_dir, features=Path(tmp) / "f.h5",
                      matches=Path(tmp) / "m.h5", num_workers=0)
        finally:
            logging.disable(disabled)
    stats = dense.last_stats
    if stats is not None and stats.pairs_matched:
        per_pair = stats.loop / stats.pairs_matched
        plan.update(seconds_per_pair=per_pair, estimated_matching_s=per_pair * todo)
        logger.info("Estimated matching time: about %.1f min for %d pairs (%.2f s/pair on the first %d "
                    "pairs; the dense matching progress lines give the running ETA).",
                    per_pair * todo / 60, todo, per_pair, len(first))
    return plan


# =============================================================================================
# The localize flow
# =============================================================================================
def localize(reference: str | Path, image_dir: str | Path, queries: str | Path | Sequence[str | Path],
             outputs: str | Path, query_pairs: str | Path | None = None, matcher: str = "sgformer",
             weights: str | Path | None = "demo", preset: str | None = None,
             conf_name: str = "sgformer_aachen", features: str | Path | None = None,
             matches: str | Path | None = None, num_covis: int = 20, db_pairs: str | Path | None = None,
             num_loc: int | None = None, retrieval_method: str = "vlad", num_retrieved: int = 20,
             ransac_thresh: float = 12.0, covisibility_clustering: bool = False,
             fill_failed: bool = False, ground_truth: str | Path | Mapping | None = None,
             thresholds: str | Sequence[tuple[float, float]] = "aachen", seed: int = 0,
             results_name: str | None = None, overwrite: bool = False, match_threshold: float | None = None,
             two_view_tracks: bool = True, setup: MatchingSetup | None = None,
             min_inliers: int = MIN_INLIERS, min_inlier_ratio: float = MIN_INLIER_RATIO,
             estimate: bool = True) -> dict:
    """Localize the queries against the reference model (the steps are in the module docstring);
    returns the report dict (also written as ``<results_name>_report.json`` next to the
    submission ``<results_name>.txt``; ``{retrieval}`` in ``results_name`` becomes
    :func:`retrieval_tag`). ``setup`` (:func:`~sgformer_hloc.matching.matching_setup`) replaces
    ``matcher``, ``weights``, ``preset``, ``conf_name`` and ``match_threshold``; ``min_inliers``,
    ``min_inlier_ratio``: :func:`pose_support`; ``estimate``: :func:`matching_plan`."""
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
    if features is not None:
        features, matches = Path(features), Path(matches)
        for p in (features, matches):
            if not p.is_file():
                raise LocalizationError(f"Reference file not found: {p}")
        if input_model.num_points3D() == 0:
            raise LocalizationError(f"The reference model {reference} has no 3D points to localize "
                                    "against")
        db_pairs_list: list[tuple[str, str]] = []
    else:
        db_pairs, db_pairs_list = reference_pairs(input_model, reference, outputs, num_covis,
                                                  Path(db_pairs) if db_pairs else None)
        features, matches = reference_files(outputs, setup, db_pairs)
    db_names = sorted(model_names(input_model))  # triangulation keeps the registered images

    # query pairs (before any matching: the plan counts them)
    if retrieved is not None:
        pair_source = str(query_pairs)
        k = max(len(v) for v in retrieved.values())
        tag = retrieval_tag(query_pairs, k if num_loc else None, retrieval_method, k)
    else:
        k = min(num_retrieved, len(db_names))
        if k < num_retrieved:
            logger.info("Built-in retrieval: top %d (--num-retrieved %d capped by the %d db images).",
                        k, num_retrieved, len(db_names))
        pairs = retrieval.retrieve(image_dir, q.names, db_names, k,
                                   descriptors=outputs / f"global-{retrieval_method}.h5",
                                   method=retrieval_method, seed=seed, overwrite=overwrite)
        retrieved = {}
        for a, b in pairs:
            retrieved.setdefault(a, []).append(b)
        pair_source = f"built-in retrieval ({retrieval_method}, top {k})"
        tag = retrieval_tag(None, None, retrieval_method, k)
    loc_pairs_path = outputs / f"pairs-query-{setup.conf['output']}.txt"
    loc_pairs = [(a, b) for a in q.names for b in retrieved.get(a, [])]
    if not loc_pairs:
        raise LocalizationError(f"No query pairs ({pair_source})")
    hio.write_pairs(loc_pairs_path, loc_pairs)
    logger.info("Query pairs: %d (%d queries) from %s.", len(loc_pairs), len(retrieved), pair_source)
    plan = matching_plan(setup, image_dir, pending_pairs(db_pairs_list, matches, overwrite),
                         pending_pairs(loc_pairs, matches, overwrite and bool(db_pairs_list)),
                         len(db_pairs_list), len(loc_pairs), estimate)

    t_match = time.perf_counter()  # 1. reference model
    if db_pairs_list:
        ref = build_reference(reference, image_dir, outputs, setup, num_covis, db_pairs,
                              two_view_tracks=two_view_tracks, overwrite=overwrite)
    else:
        ref = Reference(input_model, Path(reference), features, matches, None,
                        {"num_reg_images": input_model.num_reg_images(),
                         "num_points3D": input_model.num_points3D(), "given": True})
    rec = ref.model
    # 3. matching (localization pass) and 4. poses
    run_dense(setup, loc_pairs_path, image_dir, features=ref.features, matches=ref.matches,
              max_kps=None)  # never overwrite here: it would rebuild the db keypoints
    plan["reference_and_matching_s"] = time.perf_counter() - t_match
    results = localize_queries(rec, q, retrieved, ref.features, ref.matches, ransac_thresh,
                               covisibility_clustering, seed, min_inliers=min_inliers,
                               min_inlier_ratio=min_inlier_ratio)
    failed = [n for n, r in results.items() if not r["success"]]
    rejected = [n for n in failed if results[n]["rejected"]]
    filled = fill_failed_poses(results, rec) if fill_failed else []
    n_ok = len(results) - len(failed)
    logger.info("Localized %d / %d queries (%d failed: %d without a pose, %d with an unsupported pose "
                "(< %d inliers or inlier ratio < %g)%s).", n_ok, len(results), len(failed),
                len(failed) - len(rejected), len(rejected), min_inliers, min_inlier_ratio,
                f"; {len(filled)} filled with the best retrieved db pose" if fill_failed else "")
    for name in failed:
        logger.info("  failed: %s (%s)%s", name, results[name].get("reason", ""),
                    f" -> filled from {results[name]['filled_from']}" if name in filled else "")

    # 5. submission, validation, evaluation, report
    results_name = (results_name or f"results_{setup.conf['output']}").replace("{retrieval}", tag)
    submission = outputs / f"{results_name}.txt"
    poses = {n: r["cam_from_world"] for n, r in results.items() if r["cam_from_world"] is not None}
    colmap.write_poses(poses, submission)
    unfilled = sorted(set(failed) - set(filled))
    num_lines = validate_submission(submission, q.names, allow_missing=unfilled)
    logger.info("Wrote %s (%d lines, validated%s).", submission, num_lines,
                f"; {len(unfilled)} failed queries left out, --fill-failed writes them" if unfilled else "")
    evals, scored = {}, None
    if ground_truth is not None:  # scored as the scorer does; the failed queries are this run's
        scored = score_submission(submission, ground_truth, q, thresholds,
                                  report={"queries": results, "failed": failed})
        evals = scored["evaluation"]
        for cond, r in evals.items():
            logger.info("Recall %s: %s, median %.3f m / %.2f deg", cond,
                        ", ".join(f"{100 * v:.1f}% @ ({m:g} m, {d:g} deg)"
                                  for v, (m, d) in zip(r["recall"], thresholds)),
                        r["median_t"], r["median_R"])
    own = {"name": setup.conf["model"]["name"], **getattr(setup.hook, "provenance", {})}  # SIFT, baselines
    conf = setup.conf if setup.hook is None or setup.name == "sgformer" else {**setup.conf, "model": own}
    report = {
        "job": "localize", "version": __version__, "matcher": setup.label,
        "settings": {"reference": str(reference), "image_dir": str(image_dir),
                     "queries": [str(p) for p in dict.fromkeys(q.source.values())],
                     "query_pairs": pair_source, "num_loc": num_loc,
                     "num_retrieved": None if query_pairs is not None else num_retrieved,
                     "num_retrieved_used": k, "retrieval_tag": tag, "ransac_thresh": ransac_thresh,
                     "min_inliers": min_inliers, "min_inlier_ratio": min_inlier_ratio,
                     "covisibility_clustering": covisibility_clustering, "fill_failed": fill_failed,
                     "seed": seed, "conf": conf, "thresholds": thresholds, **setup.info},
        "reference": ref.info, "reference_model": str(ref.model_dir),
        "reference_features": str(ref.features), "reference_matches": str(ref.matches),
        "query_pairs_file": str(loc_pairs_path), "matching_plan": plan, "num_queries": len(results),
        "num_localized": n_ok, "num_failed": len(failed), "num_rejected": len(rejected), "failed": failed,
        "rejected": rejected, "filled": filled, "submission": str(submission), "submission_lines": num_lines,
        "evaluation": evals, "seconds": time.perf_counter() - t_start,
        "queries": {n: {k: v for k, v in r.items()} for n, r in results.items()},
    }
    report_path = outputs / f"{results_name}_report.json"
    hio.write_json_atomic(report_path, hio.jsonable(report))
    report["report_path"] = report_path
    report["table"] = recall_table({setup.label: scored}) if evals else ""
    return report
