"""Structure from motion of a folder of photos (hloc's ``reconstruction``, on pycolmap 4.2.1).

::

    python -m pipelines.reconstruct --images DIR --outputs OUT [--matcher sgformer|sift|aliked_lg|...]
        [--pairs auto|exhaustive|sequential|retrieval] [--mapper incremental|global]
        [--reference MODEL_OR_PAR.txt_OR_POSED_cameras.txt]

Steps:

1. **Pairs** (the same for both matchers): ``exhaustive`` for small sets, ``retrieval`` (VLAD over
   RootSIFT, top ``--num-matched``) or ``sequential`` (``--overlap`` successors, for ordered
   captures; ``--loop`` closes a ring) for large ones; ``auto`` (default) is exhaustive up to
   ``--exhaustive-max`` (40) images, retrieval beyond.
2. **Matching**: ``--matcher sgformer`` (default): dense SGFormer, reference pass of
   :func:`sgformer_hloc.dense.main` with conf ``sgformer`` (1 px cells, <= 8192 keypoints per
   image); keypoints and matches are imported into a COLMAP database. ``--matcher sift``: the
   classical baseline, pycolmap's own SIFT extraction + matching on the same pairs.
3. **Verification**: ``pycolmap.verify_matches`` (RANSAC, seeded). Cameras: ``--camera-mode auto``
   (default) gives each folder of same-size images without EXIF focal length one shared camera
   (COLMAP's own auto would give each image its own, weakly constrained focal length).
3b. **Pair filter** (``--pair-filter rotations``, default; :mod:`sgformer_hloc.viewgraph`): the
   relative rotations of all verified pairs are checked against each other (RANSAC over spanning
   trees of the view graph, inlier-weighted, then rotation averaging), and the pairs that disagree
   with the consensus by more than 20 deg are dropped before mapping. Without EXIF, the focal length
   for these rotations is the median of a first mapping's (>= 3 images), refined by a second one
   on the pairs a first filter keeps; each round's result is kept in ``calibration.json``.
   Planar pairs are not judged.
4. **Mapping** (``--mapper incremental``, default): ``pycolmap.incremental_mapping`` with
   ``num_threads=1`` and the seed everywhere (mapper, triangulator), so the same input gives the
   same model. If the largest model misses images, mapping is retried from other initial pairs
   (the verified pairs with most inliers, up to ``--max-attempts``; a retry grows one model from
   its pair) and the largest model (registered images, then points) is kept; the summary says how
   many attempts it took; when no pair can start a model, the error says which of COLMAP's
   initial-pair tests the best pairs fail (:func:`initial_pair_test`). Two-view tracks
   (COLMAP ignores them by default) are kept for dense matches, whose keypoints are per pair (a
   point of image B matched in A-B and in B-C rarely lands in one 1 px cell, so most true points
   are two-view tracks: temple, 11 -> 14 of 16 views registered), and for any set under 10 images,
   without which a small set's initial pair has too few points and COLMAP discards it.
   ``--mapper global``: pycolmap's global SfM (GLOMAP, ``pycolmap.global_mapping``: rotation
   averaging, track establishment, global positioning, bundle adjustment, retriangulation) on the
   same database: same matches, verified geometries and pair filter, then the same fold check;
   CPU solvers, ``num_threads`` and the seed everywhere, so the same input gives the same model
   (:func:`global_mapping`; docs/sfm_mappers.md compares the two).
4b. **Fold check** (no reference needed): for each registered camera, the inlier mass of its
   verified pairs (filtered or not) whose two-view rotation agrees with the model, against the most
   that any one other orientation of that camera gets (the orientations its pairs imply); a camera
   whose pairs agree better on another orientation than on the model's is reported as a suspected
   fold (log warning, ``summary.json`` ``fold_check``). The wrong pairs of a symmetric scene each
   imply a different orientation, so they outvote a right camera only together, which this rule
   does not let them do.
4c. **Model check**: a result is a model only with >= :data:`MIN_REG_IMAGES` registered images
   and >= :data:`MIN_MULTIVIEW_POINTS` points seen in three or more images (two unrelated images
   always give a relative pose and two-view points); else the job fails with "no reliable model:
   ..." naming the test and its numbers (``summary.json`` ``model_check``, ``summary.md``).
5. **Outputs** in OUT: the model (``cameras/images/points3D/frames/rigs.bin``), ``database.db``,
   ``summary.json`` and ``summary.md`` (registered images, points, mean track length, mean
   reprojection error, attempts, the wall time of each phase: matching, verification, pair
   filter, mapping, checks), ``model_top.png`` (points and cameras seen from above:
   "up" is the cameras' mean up vector). With ``--reference`` (a COLMAP model folder, a
   Middlebury ``*_par.txt``: ``name k11..k33 r11..r33 t1 t2 t3``, P = K [R t], or a posed scene's
   ``cameras.txt``: ``name fx fy cx cy r11..r33 t1 t2 t3``, or its folder) the model is
   aligned to the reference camera centres by a similarity (robust, then refined on the inliers)
   and the camera-centre and rotation errors are reported.

**Images rotated by 180 deg** (Middlebury templeSparseRing views 12-16 were captured upside down):
SGFormer, like LoFTR, is not rotation invariant and finds few matches between an upright and an
upside-down view. ``--rotation-tta`` runs every pair twice, with image 1 upright and rotated by
180 deg, keeps the orientation with more matches and rotates its keypoints back (doubles the
matching time). SIFT is rotation invariant and needs nothing.

Reruns reuse the matches (per pair), the pair filter's calibration rounds (for either mapper) and
the mapping result when their inputs did not change, unless ``--overwrite``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

import sgformer_hloc  # before pycolmap: the package binds the zlib users first (its __init__)
import pycolmap
from sgformer_hloc import argtypes as A
from sgformer_hloc import colmap, datasets, jobs, localization, matching, retrieval, viewgraph, viz
from sgformer_hloc import geometry as geo
from sgformer_hloc import io as hio
from sgformer_hloc.errors import DatasetError, LocalizationError
from sgformer_hloc.images import RESIZE_MAX_HELP, parse_resize_max

logger = logging.getLogger("sgformer_hloc.pipelines.reconstruct")

JOB = "reconstruct"
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp", ".tif", ".tiff")
PAIR_STRATEGIES = ("auto", "exhaustive", "sequential", "retrieval")
PAIR_FILTERS = ("rotations", "none")
MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin")
#: ``--num-threads``: COLMAP reads -1 and 0 as every core
NUM_THREADS = A.int_in(-1)


class ReconstructionError(LocalizationError):
    """Bad SfM inputs, or no model could be reconstructed."""


# =============================================================================================
# Inputs
# =============================================================================================
def list_images(image_dir: Path, image_list: Path | Sequence[str] | None = None) -> list[str]:
    """Image names relative to ``image_dir`` (recursive, sorted), or the given list (checked)."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise ReconstructionError(f"Image folder not found: {image_dir}")
    if image_list is not None:
        names = ([line.strip() for line in Path(image_list).read_text().splitlines() if line.strip()]
                 if isinstance(image_list, (str, Path)) else list(image_list))
        missing = [n for n in names if not (image_dir / n).is_file()]
        if missing:
            raise ReconstructionError(f"{len(missing)} listed images are missing in {image_dir}: {missing[:10]}")
        return list(dict.fromkeys(names))
    names = sorted(p.relative_to(image_dir).as_posix() for p in image_dir.rglob("*")
                   if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    if len(names) < 2:
        raise ReconstructionError(f"{image_dir} holds {len(names)} images ({', '.join(IMAGE_EXTENSIONS)}); "
                                  "SfM needs at least 2")
    return names


def make_pairs(names: Sequence[str], strategy: str, image_dir: Path, outputs: Path,
               num_matched: int = 20, overlap: int = 10, loop: bool = False,
               exhaustive_max: int = 40, seed: int = 0) -> tuple[list[tuple[str, str]], str]:
    """(unique pairs, strategy used)."""
    if strategy not in PAIR_STRATEGIES:
        raise ReconstructionError(f"--pairs must be one of {PAIR_STRATEGIES}, not {strategy!r}")
    if strategy == "auto":
        strategy = "exhaustive" if len(names) <= exhaustive_max else "retrieval"
    if strategy == "exhaustive":
        pairs = retrieval.exhaustive_pairs(names)
    elif strategy == "sequential":
        pairs = retrieval.sequential_pairs(names, overlap, quadratic=False, loop=loop)
    else:
        pairs = retrieval.retrieve(image_dir, names, names, min(num_matched, len(names) - 1),
                                   descriptors=outputs / "global-vlad.h5", seed=seed)
    return hio.unique_pairs(pairs), strategy


# =============================================================================================
# Reference cameras and alignment
# =============================================================================================
def _is_posed_cameras(path: Path) -> bool:
    """Whether ``path`` is a posed scene's ``cameras.txt`` (:mod:`sgformer_hloc.datasets`: 17
    fields a line, ``#`` comments), not a Middlebury ``*_par.txt`` (22 fields)."""
    for raw in path.read_text(encoding="utf-8", errors="replace").splitlines():
        line = raw.strip()
        if line.startswith("#"):
            return "fx fy cx cy" in line
        if line:
            return len(line.split()) == 17
    return False


def read_reference_cameras(path: Path) -> dict[str, np.ndarray]:
    """{name: 3x4 world-to-camera} from a COLMAP model folder, a Middlebury ``*_par.txt``
    (``name k11..k33 r11..r33 t1 t2 t3``; an optional first line with the count), or a posed
    scene's ``cameras.txt`` (``name fx fy cx cy r11..r33 t1 t2 t3``, :func:`datasets.read_posed_cameras`)
    or the posed scene's folder."""
    path = Path(path)
    if path.is_dir() and datasets.is_posed_scene(path):
        path = path / datasets.POSED_CAMERAS
    if path.is_dir():
        rec = localization.load_model(path, "reference model")
        return retrieval.reconstruction_poses(rec)
    if not path.is_file():
        raise ReconstructionError(f"Reference cameras not found: {path}")
    if _is_posed_cameras(path):
        try:
            return {n: T[:3, :4] for n, (_, T) in datasets.read_posed_cameras(path).items()}
        except DatasetError as err:
            raise ReconstructionError(str(err)) from None
    out: dict[str, np.ndarray] = {}
    bad = []
    for lineno, raw in enumerate(hio.read_text(path, "reference cameras file").splitlines(), 1):
        parts = raw.split()
        if not parts or (lineno == 1 and len(parts) == 1 and parts[0].isdigit()):
            continue
        if len(parts) != 22:
            bad.append(f"  {path}:{lineno}: {len(parts)} fields, expected 22 (name k11..k33 r11..r33 t1 t2 t3)")
            continue
        try:
            v = np.array([float(x) for x in parts[1:]])
        except ValueError:
            bad.append(f"  {path}:{lineno}: non-numeric values")
            continue
        if parts[0] in out:
            bad.append(f"  {path}:{lineno}: {parts[0]} listed again")
        R, t = v[9:18].reshape(3, 3), v[18:21]
        out.setdefault(parts[0], np.concatenate([R, t[:, None]], 1))
    if bad:
        raise ReconstructionError("Bad reference camera lines:\n" + "\n".join(bad[:20]))
    if not out:
        raise ReconstructionError(f"No cameras in {path}")
    return out


def _centres(poses: Mapping[str, np.ndarray], names: Sequence[str]) -> np.ndarray:
    return np.stack([geo.camera_center(np.asarray(poses[n])) for n in names])


def _umeyama(src: np.ndarray, tgt: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity tgt = s R src + t (Umeyama 1991)."""
    mu_s, mu_t = src.mean(0), tgt.mean(0)
    xs, xt = src - mu_s, tgt - mu_t
    U, S, Vt = np.linalg.svd(xt.T @ xs / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / max((xs ** 2).sum() / len(src), 1e-18))
    return s, R, mu_t - s * R @ mu_s


def _augmented(poses: Mapping[str, np.ndarray], names: Sequence[str], arm: float) -> np.ndarray:
    """Per camera its centre and the points ``arm`` along its x, y and z axes (4 points), so that
    a similarity fitted to them also matches orientations (well posed for collinear centres)."""
    out = []
    for n in names:
        R, t = np.asarray(poses[n])[:3, :3], np.asarray(poses[n])[:3, 3]
        c = -R.T @ t
        out.extend([c, c + arm * R[0], c + arm * R[1], c + arm * R[2]])
    return np.array(out)


def camera_errors(rec: pycolmap.Reconstruction, reference: Mapping[str, np.ndarray],
                  inlier_fraction: float = 0.1, seed: int = 0) -> dict:
    """Similarity alignment of the registered cameras to the reference cameras, then camera-centre
    errors (reference units, and relative to the scene radius = median distance of the reference
    centres to their centroid) and rotation errors (deg).

    The similarity is a least-squares (Umeyama) fit to each camera's centre and three points along
    its axes (at 10% of the radius), so orientations count and a few near-collinear cameras still
    fix it; it is made robust by a seeded RANSAC over minimal sets of 2 cameras, inliers having a
    centre error below ``inlier_fraction`` x the radius, refitted on the inliers."""
    est = retrieval.reconstruction_poses(rec)
    by_base = {Path(n).name: n for n in est}
    common = [(n, by_base.get(Path(n).name, n)) for n in reference if by_base.get(Path(n).name, n) in est]
    out = {"num_reference": len(reference), "num_common": len(common)}
    if len(common) < 2:
        out["note"] = "fewer than 2 registered images with reference cameras: no alignment"
        return out
    ref_names, est_names = [a for a, _ in common], [b for _, b in common]
    tgt, src = _centres(reference, ref_names), _centres(est, est_names)
    radius = float(np.median(np.linalg.norm(tgt - tgt.mean(0), axis=1)))
    spread_src = float(np.median(np.linalg.norm(src - src.mean(0), axis=1)))
    arm_t = 0.1 * radius
    arm_s = arm_t * spread_src / max(radius, 1e-12)
    A_src = _augmented(est, est_names, arm_s)
    A_tgt = _augmented(reference, ref_names, arm_t)

    def fit(idx: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        rows = (idx[:, None] * 4 + np.arange(4)).ravel()
        return _umeyama(A_src[rows], A_tgt[rows])

    def centre_errors(sim: tuple[float, np.ndarray, np.ndarray]) -> np.ndarray:
        sc, R, t = sim
        return np.linalg.norm(src @ (sc * R).T + t - tgt, axis=1)

    n = len(common)
    best = np.ones(n, bool)
    if n >= 3:
        rng = np.random.default_rng(seed)
        best_count = -1
        combos = [(i, j) for i in range(n) for j in range(i + 1, n)]
        if len(combos) > 500:
            combos = [tuple(c) for c in rng.choice(n, (500, 2), replace=True) if c[0] != c[1]]
        for i, j in combos:
            inl = centre_errors(fit(np.array([i, j]))) <= inlier_fraction * radius
            if inl.sum() > best_count:
                best, best_count = inl, int(inl.sum())
        if best.sum() < 2:
            best = np.ones(n, bool)
    sim = fit(np.flatnonzero(best))
    s, R, t = sim
    dc = centre_errors(sim)
    dR = []
    for rn, en in common:
        R_est = np.asarray(est[en])[:3, :3] @ R.T  # camera-from-reference-world
        dR.append(geo.rotation_error(R_est, np.asarray(reference[rn])[:3, :3]))
    dR = np.array(dR)
    out.update({
        "scene_radius": radius, "alignment_inliers": int(best.sum()), "scale": s,
        "centre_error": {"median": float(np.median(dc)), "mean": float(np.mean(dc)), "max": float(np.max(dc))},
        "centre_error_relative": {"median": float(np.median(dc) / radius), "max": float(np.max(dc) / radius)},
        "rotation_error_deg": {"median": float(np.median(dR)), "mean": float(np.mean(dR)), "max": float(np.max(dR))},
        "per_image": {rn: {"centre": float(a), "rotation_deg": float(b)} for (rn, _), a, b in zip(common, dc, dR)},
        "missing": sorted(set(reference) - set(ref_names)),
    })
    return out


# =============================================================================================
# Database, verification, mapping
# =============================================================================================
SMALL_SET = 10  # images; below it, mapping keeps two-view tracks (see incremental_mapping)
MAPPERS = ("incremental", "global")
#: mapping options of dense matches (module docstring, step 4): per-pair keypoints, few long tracks
DENSE_MAPPER = {"triangulation": {"ignore_two_view_tracks": False}}
#: the same for the global mapper: its retriangulation keeps two-view tracks too (its track
#: establishment and global positioning use the tracks of >= 3 views either way)
DENSE_GLOBAL_MAPPER = {"mapper": {"retriangulation": {"ignore_two_view_tracks": False}}}

# The model check (module docstring, step 4c). Six images of random noise matched by SGFormer: all
# 15 pairs passed verification (about 10 % of their ~350 matches each: RANSAC always finds some
# epipolar geometry in random matches), and the mapping registered 2 of the 6 with 37-49 points,
# every one seen in exactly those two images. Nothing in two views tells such a model from a real
# one; a third view does: random matches do not chain through a third image.
#: registered images a model needs (a two-view model is a relative pose that any two images give);
#: an input of two images can only give two, and is held to that
MIN_REG_IMAGES = 3
#: 3D points seen in three or more images that a model needs: a third image registers on at
#: least COLMAP's abs_pose_min_num_inliers (30) 2D-3D inliers, each a point then seen in three
#: images, so a real model of >= 3 images has at least this many (the rendered 8-view facade with
#: SIFT: 505; the temple with SIFT: 1209), a model of unrelated images none
MIN_MULTIVIEW_POINTS = 30


def merged_options(base: Mapping | None, update: Mapping | None) -> dict:
    """``base`` updated by ``update``, nested option groups merged (at any depth), not replaced."""
    out = {k: merged_options(v, None) if isinstance(v, Mapping) else v for k, v in (base or {}).items()}
    for k, v in (update or {}).items():
        out[k] = (merged_options(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict)
                  else merged_options(v, None) if isinstance(v, Mapping) else v)
    return out


def verification_options(seed: int) -> dict:
    return {"ransac": {"max_num_trials": 20000, "min_inlier_ratio": 0.1, "random_seed": int(seed)}}


def mapper_options(seed: int, num_threads: int = 1, extra: Mapping | None = None) -> dict:
    opts = {"num_threads": int(num_threads), "random_seed": int(seed),
            "mapper": {"num_threads": int(num_threads), "random_seed": int(seed)},
            "triangulation": {"random_seed": int(seed)}}
    return merged_options(opts, extra)


def _reader_options(camera_model: str, camera_params: str | None) -> dict:
    opts = {"camera_model": camera_model}
    if camera_params:
        opts["camera_params"] = camera_params
    return opts


def database_sgformer(database: Path, image_dir: Path, names: Sequence[str], pairs_path: Path,
                      features: Path, matches: Path, camera_mode: str, camera_model: str,
                      seed: int, camera_params: str | None = None) -> dict[str, float]:
    """The database of dense (or sparse-baseline) matches + seeded verification; returns the wall
    time (s) of the import and of the verification."""
    t0 = time.perf_counter()
    colmap.create_empty_db(database)
    ids = colmap.import_images(database, image_dir, camera_mode, names,
                               options=_reader_options(camera_model, camera_params))
    missing = [n for n in names if n not in ids]
    if missing:
        raise ReconstructionError(f"COLMAP could not import {len(missing)} images: {missing[:10]}")
    colmap.import_features({n: ids[n] for n in names}, database, features)
    colmap.import_matches(ids, database, pairs_path, matches)
    t1 = time.perf_counter()
    colmap.verify_ransac(database, pairs_path, options=verification_options(seed))
    return {"import": t1 - t0, "verification": time.perf_counter() - t1}


def database_sift(database: Path, image_dir: Path, names: Sequence[str], pairs_path: Path,
                  camera_mode: str, camera_model: str, seed: int, num_threads: int = -1,
                  camera_params: str | None = None) -> dict[str, float]:
    """pycolmap SIFT extraction + matching of the listed pairs + seeded verification; returns the
    wall time (s) of each. Matching and verification run one after the other (the matcher's own
    verification skipped, then ``pycolmap.verify_matches`` with the same options, which gives the
    same geometries: checked pair by pair on the rendered facade set) so that each has its time."""
    colmap.create_empty_db(database)
    mode = getattr(pycolmap.CameraMode, camera_mode.upper())
    t0 = time.perf_counter()
    with colmap.quiet_colmap():
        pycolmap.extract_features(
            str(database), str(image_dir), image_names=list(names), camera_mode=mode,
            reader_options=pycolmap.ImageReaderOptions(_reader_options(camera_model, camera_params)),
            extraction_options=pycolmap.FeatureExtractionOptions({"num_threads": num_threads}),
            device=pycolmap.Device.cpu)
        t1 = time.perf_counter()
        with colmap.colmap_pairs_file(database, pairs_path) as colmap_pairs:  # names with spaces
            pycolmap.match_image_pairs(
                str(database),
                matching_options=pycolmap.FeatureMatchingOptions({"num_threads": num_threads,
                                                                  "skip_geometric_verification": True}),
                pairing_options=pycolmap.ImportedPairingOptions({"match_list_path": str(colmap_pairs)}),
                device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    ids = colmap.get_image_ids(database)
    missing = [n for n in names if n not in ids]
    if missing:
        raise ReconstructionError(f"COLMAP could not import {len(missing)} images: {missing[:10]}")
    colmap.verify_ransac(database, pairs_path, options=verification_options(seed))
    return {"extraction": t1 - t0, "matching": t2 - t1, "verification": time.perf_counter() - t2}


def verified_pairs(database: Path) -> list[tuple[int, int, int]]:
    """(id0, id1, inliers) of the verified pairs, most inliers first (ties by ids)."""
    with colmap.open_database(database) as db:
        out = [(a, b, len(g.inlier_matches)) for a, b, g in colmap.verified_two_view_geometries(db)]
    return sorted(out, key=lambda x: (-x[2], x[0], x[1]))


def _model_key(rec: pycolmap.Reconstruction) -> tuple[int, int]:
    return rec.num_reg_images(), rec.num_points3D()


def _start_mapping(sfm_dir: Path, database: Path) -> tuple[Path, list]:
    """What both mappers start with: an empty ``models`` folder and the verified pairs (none: the
    error that the images do not overlap)."""
    models_dir = sfm_dir / "models"
    if models_dir.exists():
        shutil.rmtree(models_dir)
    candidates = verified_pairs(database)
    logger.info("%d verified pairs (median %d inliers).", len(candidates),
                int(np.median([c[2] for c in candidates])) if candidates else 0)
    if not candidates:
        raise ReconstructionError(f"No image pair survived geometric verification ({database}): the "
                                  "images do not overlap enough, or the matcher found too few matches")
    return models_dir, candidates


def incremental_mapping(database: Path, image_dir: Path, sfm_dir: Path, num_images: int,
                        seed: int = 0, max_attempts: int = 3, num_threads: int = 1,
                        options: Mapping | None = None) -> tuple[pycolmap.Reconstruction, list[dict]]:
    """Mapping with retries over initial pairs; returns the largest model and the attempts."""
    models_dir, candidates = _start_mapping(sfm_dir, database)
    best: pycolmap.Reconstruction | None = None
    attempts: list[dict] = []
    tried: set[tuple[int, int]] = set()
    # COLMAP discards models under 10 images (min_model_size): small photo sets would never give one.
    # pycolmap 4 also triangulates the initial pair without two-view tracks (points seen by only
    # those two images) and drops a pair left with < abs_pose_min_num_inliers (30) points ("bad
    # initial pair"): in a small set most points are two-view tracks (4 maupertuis drone photos:
    # 14 points of 656 inliers, no model from either matcher), so small sets keep them.
    effective = incremental_options(num_images, seed, num_threads, options)
    for k in range(max(1, max_attempts)):
        opts = merged_options(effective, None)
        init = None
        relaxed = {}
        if k > 0:
            cand = next(((a, b, n) for a, b, n in candidates if (a, b) not in tried), None)
            if cand is None:
                break
            init = cand[:2]
            tried.add(init)
            opts["init_image_id1"], opts["init_image_id2"] = init
            opts["multiple_models"] = False  # one model grown from this pair (no search for others)
            # make the chosen pair admissible: COLMAP wants >= 100 inliers to start, >= 30 to register
            mapper = opts.setdefault("mapper", {})
            defaults = pycolmap.IncrementalMapperOptions()
            if cand[2] < defaults.init_min_num_inliers:
                relaxed = {"init_min_num_inliers": max(15, int(0.8 * cand[2])),
                           "abs_pose_min_num_inliers": min(defaults.abs_pose_min_num_inliers,
                                                           max(12, cand[2] // 3))}
                mapper.update(relaxed)
        out_dir = models_dir / f"attempt{k + 1}"
        out_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        with colmap.quiet_colmap():
            models = pycolmap.incremental_mapping(str(database), str(image_dir), str(out_dir),
                                                  options=pycolmap.IncrementalPipelineOptions(opts))
        largest = max(models.values(), key=_model_key) if models else None
        info = {"attempt": k + 1, "init_pair": list(init) if init else "colmap's choice",
                "relaxed": relaxed,
                "num_models": len(models), "seconds": time.perf_counter() - t0,
                "num_reg_images": largest.num_reg_images() if largest else 0,
                "num_points3D": largest.num_points3D() if largest else 0}
        attempts.append(info)
        logger.info("Mapping attempt %d (initial pair %s%s): %d models, largest %d / %d images, %d "
                    "points.", k + 1, info["init_pair"], f", relaxed {relaxed}" if relaxed else "",
                    len(models), info["num_reg_images"], num_images, info["num_points3D"])
        if largest is not None and (best is None or _model_key(largest) > _model_key(best)):
            best = largest
            if k == 0:
                tried.add(_first_pair(best, candidates))
        if best is not None and best.num_reg_images() >= num_images:
            break
    if best is None:
        why = initial_pair_report(database, candidates, effective, seed)
        raise ReconstructionError(
            f"Could not reconstruct any model from {database} in {len(attempts)} attempt(s): no usable "
            f"initial pair among {len(candidates)} verified pairs; {why}")
    return best, attempts


def incremental_options(num_images: int, seed: int = 0, num_threads: int = 1,
                        options: Mapping | None = None) -> dict:
    """The options of the first incremental mapping attempt (``pycolmap.IncrementalPipelineOptions``
    fields set on top of pycolmap's defaults; the retries add an initial pair and relaxations)."""
    base = merged_options({"min_model_size": min(10, max(2, num_images // 2)),
                           "triangulation": {"ignore_two_view_tracks": num_images >= SMALL_SET}}, options)
    return mapper_options(seed, num_threads, base)


# What an initial pair of incremental mapping must pass in pycolmap 4.2.1
# (IncrementalMapperImpl::EstimateInitialTwoViewGeometry, then IncrementalPipeline::
# InitializeReconstruction): its verified inlier matches re-estimated at ``init_max_error`` px, at
# least ``init_min_num_inliers`` inliers, forward motion |t_z| < ``init_max_forward_motion``, a median
# triangulation angle above ``init_min_tri_angle``, then at least ``abs_pose_min_num_inliers`` points
# triangulated at that angle. Without a model COLMAP relaxes the inlier count and the angle twice,
# each by half: the least it accepts is a quarter of each.
_RELAXED = 4


def _triangulation_angles(cam2_from_cam1: pycolmap.Rigid3d, rays1: np.ndarray, rays2: np.ndarray) -> np.ndarray:
    """Triangulation angles (deg) of the midpoints of matched rays (camera frames); NaN behind a camera."""
    R = np.asarray(cam2_from_cam1.rotation.matrix())
    c2 = -R.T @ np.asarray(cam2_from_cam1.translation)  # second centre in the first camera's frame
    d1, d2 = rays1, rays2 @ R  # both directions in the first camera's frame
    a, b, c = (d1 * d1).sum(1), (d1 * d2).sum(1), (d2 * d2).sum(1)
    d, e = d1 @ c2, d2 @ c2
    den = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s1, s2 = (c * d - b * e) / den, (b * d - a * e) / den
        X = 0.5 * (s1[:, None] * d1 + c2 + s2[:, None] * d2)
        u, v = X, X - c2
        cos = (u * v).sum(1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    angle = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    angle[~((s1 > 0) & (s2 > 0) & np.isfinite(angle))] = np.nan
    return angle


def initial_pair_test(database: Path, id0: int, id1: int, options: Mapping, seed: int = 0) -> dict:
    """COLMAP's initial-pair test (the comment above) re-run on one verified pair, at the most
    relaxed thresholds: {"names", "inliers", "tri_angle_deg", "forward_motion", "points", the
    thresholds, "failed": [what failed, in words]}."""
    defaults = pycolmap.IncrementalMapperOptions()
    m = dict(options.get("mapper", {}))
    least_inliers = int(m.get("init_min_num_inliers", defaults.init_min_num_inliers)) // _RELAXED
    least_angle = float(m.get("init_min_tri_angle", defaults.init_min_tri_angle)) / _RELAXED
    max_forward = float(m.get("init_max_forward_motion", defaults.init_max_forward_motion))
    min_points = int(m.get("abs_pose_min_num_inliers", defaults.abs_pose_min_num_inliers))
    with colmap.open_database(database) as db:
        im0, im1 = db.read_image(id0), db.read_image(id1)
        cam0, cam1 = db.read_camera(im0.camera_id), db.read_camera(im1.camera_id)
        k0 = np.asarray(db.read_keypoints(id0))[:, :2].astype(np.float64)
        k1 = np.asarray(db.read_keypoints(id1))[:, :2].astype(np.float64)
        verified = np.asarray(db.read_two_view_geometry(id0, id1).inlier_matches, dtype=np.uint32)
    out = {"names": [im0.name, im1.name], "verified_inliers": len(verified), "least_inliers": least_inliers,
           "least_tri_angle_deg": least_angle, "max_forward_motion": max_forward, "least_points": min_points,
           "inliers": 0, "tri_angle_deg": None, "forward_motion": None, "points": 0, "failed": []}
    ransac = {"max_error": float(m.get("init_max_error", defaults.init_max_error)), "min_num_trials": 30,
              "random_seed": int(seed)}
    tvg = pycolmap.estimate_two_view_geometry(cam0, k0, cam1, k1, np.ascontiguousarray(verified),
                                              pycolmap.TwoViewGeometryOptions({"ransac": ransac}))
    if not len(tvg.inlier_matches) or not pycolmap.estimate_two_view_geometry_pose(cam0, k0, cam1, k1, tvg):
        out["failed"].append("no relative pose from its matches")
        return out
    inl = np.asarray(tvg.inlier_matches)
    rays0 = np.asarray(cam0.cam_from_img(k0[inl[:, 0]]))
    rays1 = np.asarray(cam1.cam_from_img(k1[inl[:, 1]]))
    angles = _triangulation_angles(tvg.cam2_from_cam1, np.c_[rays0, np.ones(len(inl))],
                                   np.c_[rays1, np.ones(len(inl))])
    out.update(inliers=len(inl), tri_angle_deg=float(np.degrees(tvg.tri_angle)),
               forward_motion=float(abs(np.asarray(tvg.cam2_from_cam1.translation)[2])),
               points=int(np.sum(angles >= least_angle)))
    if out["inliers"] < least_inliers:
        out["failed"].append(f"{out['inliers']} inliers (at {ransac['max_error']:g} px; COLMAP needs >= "
                             f"{least_inliers})")
    if out["forward_motion"] >= max_forward:
        out["failed"].append(f"forward motion {out['forward_motion']:.2f} (COLMAP needs < {max_forward:g}: "
                             "the camera moved along its optical axis)")
    if out["tri_angle_deg"] <= least_angle:
        out["failed"].append(f"triangulation angle {out['tri_angle_deg']:.1f} deg (COLMAP needs > "
                             f"{least_angle:g} deg: the views are too close together for depth)")
    elif out["points"] < min_points:
        out["failed"].append(f"about {out['points']} points triangulated at >= {least_angle:g} deg (COLMAP "
                             f"needs >= {min_points})")
    return out


def initial_pair_report(database: Path, candidates: Sequence[tuple[int, int, int]], options: Mapping,
                        seed: int = 0, limit: int = 3) -> str:
    """Why the verified pairs with most inliers (up to ``limit``) could not start a model, in one
    line: COLMAP's initial-pair test re-run on each (:func:`initial_pair_test`), with a remedy."""
    tests = [initial_pair_test(database, a, b, options, seed) for a, b, _ in candidates[:limit]]
    first = tests[0]
    pair = f"{first['names'][0]} - {first['names'][1]} ({first['verified_inliers']} verified inliers)"
    if first["failed"]:
        why = f"the pair with most inliers, {pair}, fails COLMAP's initial-pair test: " + ", ".join(first["failed"])
    else:
        why = (f"the pair with most inliers, {pair}, passes COLMAP's initial-pair test ({first['inliers']} "
               f"inliers, triangulation angle {first['tri_angle_deg']:.1f} deg, about {first['points']} points) "
               "but COLMAP discarded the model it started there after bundle adjustment and point filtering")
    others = tests[1:]
    narrow = sum(any("triangulation angle" in f for f in t["failed"]) for t in others)
    few = sum(any("inliers (at" in f for f in t["failed"]) for t in others)
    if narrow or few:
        why += (f"; of the next {len(others)} pairs, {narrow} too narrow (triangulation angle), {few} with too few "
                "inliers")
    narrow_first = any("triangulation angle" in f for f in first["failed"])
    remedy = ("add views taken further apart (a wider baseline)" if narrow_first
              else "add images between the views, or give --camera-params")
    return f"{why}; {remedy}"


def global_options(num_images: int, seed: int = 0, num_threads: int = 1, options: Mapping | None = None) -> dict:
    """The options of global mapping (``pycolmap.GlobalPipelineOptions`` fields set on top of
    pycolmap's defaults): the thread count and the seed (the pipeline hands them on to rotation
    averaging, global positioning, bundle adjustment and retriangulation; one thread and a seed:
    the same model for the same input), CPU solvers (global positioning and bundle adjustment
    default to the GPU where pycolmap has CUDA: other numbers on other machines), and, as in
    incremental mapping, two-view tracks kept in the retriangulation of small sets. ``options``
    (``main``'s ``mapper``) win."""
    base = {"num_threads": int(num_threads), "random_seed": int(seed), "min_model_size": min(3, num_images),
            "mapper": {"num_threads": int(num_threads), "random_seed": int(seed),
                       "global_positioning": {"use_gpu": False},
                       "bundle_adjustment": {"ceres": {"use_gpu": False}},
                       "retriangulation": {"ignore_two_view_tracks": num_images >= SMALL_SET}}}
    return merged_options(base, options)


def global_mapping(database: Path, image_dir: Path, sfm_dir: Path, num_images: int, seed: int = 0,
                   num_threads: int = 1, options: Mapping | None = None
                   ) -> tuple[pycolmap.Reconstruction, list[dict]]:
    """pycolmap's global SfM (GLOMAP: ``pycolmap.global_mapping``) on ``database`` as it stands (the
    pair filter's drops included); returns the largest model and one "attempt" record (the same
    record as :func:`incremental_mapping`'s, for the summary)."""
    models_dir, candidates = _start_mapping(sfm_dir, database)
    out_dir = models_dir / "global"
    out_dir.mkdir(parents=True)
    opts = global_options(num_images, seed, num_threads, options)
    t0 = time.perf_counter()
    with colmap.quiet_colmap():
        models = pycolmap.global_mapping(str(database), str(image_dir), str(out_dir),
                                         options=pycolmap.GlobalPipelineOptions(opts))
    largest = max(models.values(), key=_model_key) if models else None
    info = {"attempt": 1, "mapper": "global", "init_pair": None, "relaxed": {}, "num_models": len(models),
            "seconds": time.perf_counter() - t0,
            "num_reg_images": largest.num_reg_images() if largest else 0,
            "num_points3D": largest.num_points3D() if largest else 0}
    logger.info("Global mapping: %d models, largest %d / %d images, %d points (%.1f s).", len(models),
                info["num_reg_images"], num_images, info["num_points3D"], info["seconds"])
    if largest is None:
        raise ReconstructionError(
            f"Global mapping (pycolmap GLOMAP) gave no model of >= {opts['min_model_size']} images from "
            f"{len(candidates)} verified pairs of {database}: rotation averaging or global positioning "
            "failed (it needs points seen in >= 3 images, and focal lengths near the truth); try "
            "--mapper incremental, or give --camera-params")
    return largest, [info]


def model_check(rec: pycolmap.Reconstruction, num_images: int) -> dict:
    """Whether ``rec`` is a real model (module docstring, step 4c): >= :data:`MIN_REG_IMAGES`
    registered images (all of them for an input of two) and >= :data:`MIN_MULTIVIEW_POINTS` points
    seen in three or more images (not asked of a two-view model). Returns ``{"passed", "failed":
    [test names], "reason": one line with the numbers, "num_reg_images", "min_reg_images",
    "num_points_3plus_views", "min_points_3plus_views"}``."""
    reg = rec.num_reg_images()
    multi = int(sum(1 for p in rec.points3D.values() if p.track.length() >= 3))
    need_reg = min(MIN_REG_IMAGES, num_images)
    need_multi = MIN_MULTIVIEW_POINTS if need_reg >= 3 else 0
    failed, why = [], []
    if reg < need_reg:
        failed.append("registered images")
        why.append(f"{reg} of {num_images} images registered (needs >= {need_reg}: any two images give a "
                   "relative pose and two-view points, unrelated ones too)")
    if multi < need_multi:
        failed.append("points seen in >= 3 images")
        why.append(f"{multi} of {rec.num_points3D()} points seen in >= 3 images (needs >= {need_multi}: random "
                   "matches do not chain through a third view)")
    return {"passed": not failed, "failed": failed, "reason": "; ".join(why), "num_reg_images": reg,
            "min_reg_images": need_reg, "num_points_3plus_views": multi, "min_points_3plus_views": need_multi}


def _first_pair(rec: pycolmap.Reconstruction, candidates: Sequence[tuple[int, int, int]]) -> tuple[int, int]:
    """The candidate pair COLMAP most likely started from (both images registered, most inliers),
    so that a retry does not start there again."""
    reg = set(rec.reg_image_ids())
    return next(((a, b) for a, b, _ in candidates if a in reg and b in reg), (-1, -1))


def _calibration_focal(database: Path, image_dir: Path, work: Path, num_images: int, seed: int,
                       num_threads: int, mapper: Mapping | None) -> float | None:
    """Median focal ratio of one mapping attempt on ``database`` (None under 3 images); ``work``
    is removed afterwards."""
    try:
        model, _ = incremental_mapping(database, image_dir, work, num_images, seed, 1, num_threads, mapper)
        return viewgraph.focal_ratio_from_model(model) if model.num_reg_images() >= 3 else None
    except ReconstructionError:
        return None
    finally:
        shutil.rmtree(work, ignore_errors=True)


#: the pair filter's calibration rounds, kept beside the database (see :func:`filter_pairs`)
CALIBRATION_FILE = "calibration.json"


def calibration_key(verified: viewgraph.Verified, options: Mapping) -> str:
    """A digest of everything a calibration mapping reads: the cameras, keypoints and verified
    inlier matches of the database (before the filter) and the mapping ``options``."""
    h = hashlib.sha256(json.dumps(hio.jsonable(options), sort_keys=True).encode())
    for cid, c in sorted(verified.cameras.items()):
        h.update(f"camera {cid} {c.model.name} {c.width} {c.height} {c.has_prior_focal_length}".encode())
        h.update(np.asarray(c.params, np.float64).tobytes())
    for i, kp in sorted(verified.keypoints.items()):
        h.update(f"image {i} {verified.images[i]} {verified.names[i]}".encode())
        h.update(np.ascontiguousarray(kp, np.float64).tobytes())
    for a, b, g in sorted(verified.geoms, key=lambda t: t[:2]):
        h.update(f"pair {a} {b} {int(g.config)}".encode())
        h.update(np.ascontiguousarray(g.inlier_matches, np.int64).tobytes())
    return h.hexdigest()


def _cached_rounds(path: Path, key: str) -> list[float | None]:
    try:
        saved = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return []
    return list(saved.get("rounds", [])) if saved.get("key") == key else []


def filter_pairs(database: Path, verified: viewgraph.Verified, image_dir: Path, sfm_dir: Path,
                 num_images: int, seed: int = 0, num_threads: int = 1,
                 mapper: Mapping | None = None, reuse: bool = True) -> dict:
    """The rotation-consensus pair filter (:mod:`sgformer_hloc.viewgraph`): drops, in the database,
    the verified pairs whose relative rotation disagrees with the consensus of the view graph.

    Images without EXIF focal length: the focal length of the rotations is the median of a first
    mapping's (one attempt on all pairs), then, refined, of a second mapping on the pairs that a
    first filter kept (a folded first model can be far off: rendered symmetric object, 1.61 against
    the true 1.07 x the longest side). A mapping of fewer than 3 images leaves COLMAP's prior
    (1.2 x the longest side). The mappings run on copies of the database and are thrown away; each
    round's focal ratio is kept in ``sfm_dir/calibration.json`` under :func:`calibration_key`, so
    that a rerun after an interruption, or with the other ``--mapper`` on the same outputs (the
    calibration mappings are incremental whatever the mapper), does not map again (dense matches
    of 75 drone photos: 42 minutes a round at one thread); ``reuse=False`` (``--overwrite``) maps anew.

    Why not pycolmap's ``calibrate_view_graph`` (focal lengths from the pairs' fundamental
    matrices, no mapping): it is far off where the filter is needed. Middlebury temple (SIFT, 29
    pairs): 1.08 x the longest side against the true 2.37 (the mappings: 2.38), and 12 of the 29
    pairs invalidated; caliterra_drone (SIFT, 750 pairs of nadir photos of near-flat ground, most
    of them planar): it calibrates on 144 pairs and leaves the prior 1.2, where the SIFT model's
    focal is 0.754 (2026-12-24). A narrow field of view or a flat scene leaves a fundamental
    matrix little to say about the focal length; bundle adjustment over many views does not."""
    t0 = time.perf_counter()
    focal_ratio, source = None, "database cameras (EXIF or --camera-params)"
    rounds: list[float | None] = []
    reused = 0
    if any(not c.has_prior_focal_length for c in verified.cameras.values()):
        source = "COLMAP's prior (no first model of >= 3 images)"
        work = sfm_dir / "calibration"
        cache = sfm_dir / CALIBRATION_FILE
        key = calibration_key(verified, {"filter": viewgraph.VERSION, "pycolmap": pycolmap.__version__,
                                         "mapping": incremental_options(num_images, seed, num_threads, mapper)})
        rounds = _cached_rounds(cache, key)[:2] if reuse else []
        reused = len(rounds)
        for k in range(2):
            if k == len(rounds):
                work.mkdir(parents=True, exist_ok=True)
                copy = work / "database.db"
                shutil.copyfile(database, copy)
                if k == 1:  # the second mapping sees only the pairs the first focal length keeps
                    edges = viewgraph.relative_rotations(verified, focal_ratio=focal_ratio, seed=seed)
                    viewgraph.drop_pairs(copy, viewgraph.rotation_consensus(edges, seed=seed).dropped)
                rounds.append(_calibration_focal(copy, image_dir, work / "model", num_images, seed,
                                                 num_threads, mapper))
                hio.write_json_atomic(cache, {"key": key, "rounds": rounds})
            if rounds[k] is None:
                break
            focal_ratio, source = rounds[k], ("first mapping (median)" if k == 0
                                              else "second mapping, on the first filter's pairs (median)")
        shutil.rmtree(work, ignore_errors=True)
        if reused:
            logger.info("Pair filter: %d calibration round(s) reused from %s.", reused, cache)
    edges = viewgraph.relative_rotations(verified, focal_ratio=focal_ratio, seed=seed)
    cons = viewgraph.rotation_consensus(edges, seed=seed)
    viewgraph.drop_pairs(database, cons.dropped)
    name = verified.names
    info = {"method": "rotations", "threshold_deg": viewgraph.THRESHOLD_DEG,
            "focal_ratio": focal_ratio, "focal_source": source, "focal_rounds": rounds,
            "focal_rounds_reused": reused,
            "pairs_verified": len(edges), "pairs_kept": len(cons.kept), "pairs_dropped": len(cons.dropped),
            "dropped": sorted([name[a], name[b]] for a, b in cons.dropped),
            "seconds": time.perf_counter() - t0}
    logger.info("Pair filter (rotation consensus, %.0f deg): kept %d of %d verified pairs%s.",
                viewgraph.THRESHOLD_DEG, len(cons.kept), len(edges),
                f", focal {focal_ratio:.2f} x the longest side from the {source}" if focal_ratio else "")
    return info


def write_model(rec: pycolmap.Reconstruction, sfm_dir: Path) -> None:
    for name in MODEL_FILES:
        if (sfm_dir / name).exists():
            (sfm_dir / name).unlink()
    rec.write(str(sfm_dir))


def summarize(rec: pycolmap.Reconstruction, names: Sequence[str]) -> dict:
    reg = retrieval.reconstruction_poses(rec)
    return {"num_images": len(names), "num_reg_images": rec.num_reg_images(),
            "num_points3D": rec.num_points3D(),
            "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
            "mean_reprojection_error": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else None,
            "mean_observations_per_image": float(rec.compute_mean_observations_per_reg_image())
            if rec.num_reg_images() else 0.0,
            "registered": sorted(reg), "unregistered": sorted(set(names) - set(reg))}


PHASES = ("matching", "verification", "pair_filter", "mapping", "checks")


def summary_markdown(s: dict) -> str:
    rows = [("images registered", f"{s['num_reg_images']} / {s['num_images']}"),
            ("3D points", s["num_points3D"]), ("mean track length", f"{s['mean_track_length']:.2f}"),
            ("mean reprojection error (px)", "-" if s["mean_reprojection_error"] is None
             else f"{s['mean_reprojection_error']:.3f}"),
            ("mapper", s.get("mapper", "incremental")),
            ("mapping attempts", f"{len(s['attempts'])} (of at most {s['max_attempts']})"
             if s.get("mapper", "incremental") == "incremental" else "1 (global: one solve)"),
            ("pairs", f"{s['num_pairs']} ({s['pairs']})"), ("matcher", s["matcher"])]
    mc = s.get("model_check")
    if mc is not None:
        rows.append(("model check", f"passed ({mc['num_reg_images']} images registered, "
                                    f"{mc['num_points_3plus_views']} points seen in >= 3 images)" if mc["passed"]
                     else f"**FAILED** ({', '.join(mc['failed'])}): {mc['reason']}"))
    pf, fc = s.get("pair_filter"), s.get("fold_check")
    rows.append(("pair filter", "none" if not pf else
                 f"rotation consensus: kept {pf['pairs_kept']} of {pf['pairs_verified']} verified pairs"))
    if fc is not None:
        rows.append(("fold check (no reference needed)",
                     f"{len(fc['suspected'])} suspected: {', '.join(fc['suspected'][:8])}" if fc["suspected"]
                     else f"no suspected fold ({fc['pairs_checked']} pairs checked)"))
    ph = s.get("phase_seconds") or {}
    if ph:
        rows.append(("time per phase (s)" + (", of the reused run" if s.get("reused") else ""),
                     ", ".join(f"{k.replace('_', ' ')} {ph[k]:.1f}" for k in PHASES if ph.get(k) is not None)))
    rows.append(("time (s)", f"{s['seconds']:.1f}"))
    ce = s.get("camera_errors") or {}
    if "centre_error" in ce:
        rows += [("camera centre error, median / max", f"{ce['centre_error']['median']:.4g} / "
                  f"{ce['centre_error']['max']:.4g} ({100 * ce['centre_error_relative']['median']:.2f}% / "
                  f"{100 * ce['centre_error_relative']['max']:.2f}% of the scene radius)"),
                 ("camera rotation error, median / max (deg)", f"{ce['rotation_error_deg']['median']:.3f} / "
                  f"{ce['rotation_error_deg']['max']:.3f}"),
                 ("cameras compared", f"{ce['num_common']} of {ce['num_reference']} (alignment inliers "
                  f"{ce['alignment_inliers']})")]
    elif ce:
        rows.append(("camera errors", ce.get("note", "-")))
    return "| quantity | value |\n|---|---|\n" + "\n".join(f"| {a} | {b} |" for a, b in rows)


# =============================================================================================
# Main
# =============================================================================================
def main(images: str | Path, outputs: str | Path, matcher: str = "sgformer",
         weights: str | Path | None = "demo", preset: str | None = None, conf_name: str = "sgformer",
         pairs: str = "auto", num_matched: int = 20, overlap: int = 10, loop: bool = False,
         exhaustive_max: int = 40, image_list: Path | Sequence[str] | None = None,
         camera_mode: str = "auto", camera_model: str = "SIMPLE_RADIAL",
         camera_params: str | None = None, reference: str | Path | None = None, rotation_tta: bool = False, seed: int = 0,
         max_attempts: int = 3, num_threads: int = 1, max_kps: int = 8192,
         mapper: Mapping | None = None, overwrite: bool = False, resize_max: int | None = None,
         setup: matching.MatchingSetup | None = None, pair_filter: str = "rotations",
         mapper_type: str = "incremental") -> dict:
    """SfM of a photo folder; returns the summary dict (also ``summary.json``).

    ``mapper_type``: ``incremental`` (``pycolmap.incremental_mapping`` with retries) or ``global``
    (``pycolmap.global_mapping``, GLOMAP); ``mapper``: option overrides of that mapper
    (``IncrementalPipelineOptions`` / ``GlobalPipelineOptions`` fields, nested groups as dicts).
    Raises :class:`ReconstructionError` when no model, or no reliable one (:func:`model_check`),
    comes out; ``summary.json`` / ``summary.md`` are written first and say which test failed."""
    t_start = time.perf_counter()
    if pair_filter not in PAIR_FILTERS:
        raise ReconstructionError(f"--pair-filter must be one of {PAIR_FILTERS}, not {pair_filter!r}")
    if mapper_type not in MAPPERS:
        raise ReconstructionError(f"--mapper must be one of {MAPPERS}, not {mapper_type!r}")
    image_dir, sfm_dir = Path(images), Path(outputs)
    hio.check_output_folder(sfm_dir, {"--images": image_dir})  # else a rerun maps its own pictures
    names = list_images(image_dir, image_list)
    sfm_dir.mkdir(parents=True, exist_ok=True)
    ref_cams = read_reference_cameras(Path(reference)) if reference is not None else None
    if matcher == "sift":
        label, setup = "pycolmap-sift", None
    else:
        setup = setup or matching.matching_setup(matcher, conf_name, weights, preset,
                                                 rotation_tta=rotation_tta, resize_max=resize_max)
        label = setup.label
    # the user's --mapper options win over the dense defaults; the pair filter's calibration
    # mappings are incremental whatever the mapper
    filter_mapper = merged_options(DENSE_MAPPER, None) if setup is not None else None
    if mapper_type == "incremental":
        if setup is not None:
            mapper = merged_options(DENSE_MAPPER, mapper)
        filter_mapper = mapper
        effective = incremental_options(len(names), seed, num_threads, mapper)
    else:
        if setup is not None:
            mapper = merged_options(DENSE_GLOBAL_MAPPER, mapper)
        effective = global_options(len(names), seed, num_threads, mapper)
    pair_list, strategy = make_pairs(names, pairs, image_dir, sfm_dir, num_matched, overlap, loop,
                                     exhaustive_max, seed)
    pairs_path = sfm_dir / f"pairs-{strategy}.txt"
    hio.write_pairs(pairs_path, pair_list)
    if camera_mode == "auto":
        camera_mode, why = colmap.auto_camera_mode(image_dir, names)
        logger.info("Camera mode auto -> %s (%s).", camera_mode, why)
    logger.info("%d images, %d pairs (%s), matcher %s, %s mapping.", len(names), len(pair_list), strategy,
                label, mapper_type)

    database = sfm_dir / "database.db"
    phases: dict[str, float | None] = {}
    if setup is not None:
        t0 = time.perf_counter()
        features, matches = matching.run_dense(setup, pairs_path, image_dir, export_dir=sfm_dir,
                                               max_kps=max_kps, overwrite=overwrite)
        phases["matching"] = time.perf_counter() - t0
        fingerprint = matching.matches_fingerprint(matches)
    else:
        features = matches = None
        fingerprint = "pycolmap-sift-" + pycolmap.__version__
    stamp = {"images": hashlib.sha256("\n".join(names).encode()).hexdigest(),
             "pairs_sha256": hashlib.sha256(pairs_path.read_bytes()).hexdigest(),
             "matcher": label, "matches_fingerprint": fingerprint, "camera_mode": camera_mode,
             "camera_model": camera_model, "camera_params": camera_params, "seed": seed, "max_attempts": max_attempts,
             "num_threads": num_threads, "mapper": dict(mapper or {}),
             "mapping": {"method": mapper_type, "pycolmap": pycolmap.__version__, "options": effective},
             "pair_filter": pair_filter if pair_filter == "none" else f"{pair_filter}-v{viewgraph.VERSION}",
             "version": sgformer_hloc.__version__}
    summary_path = sfm_dir / "summary.json"
    reused = False
    if not overwrite and summary_path.exists() and all((sfm_dir / f).exists() for f in MODEL_FILES[:3]):
        try:
            old = json.loads(summary_path.read_text())
            reused = old.get("inputs") == hio.jsonable(stamp)
        except json.JSONDecodeError:
            reused = False
    if reused:
        rec = pycolmap.Reconstruction(str(sfm_dir))
        attempts, filtered, folds = old["attempts"], old.get("pair_filter"), old.get("fold_check")
        phases = {**(old.get("phase_seconds") or {}), **{k: v for k, v in phases.items() if k == "matching"}}
        logger.info("Reusing the model in %s (same inputs; --overwrite to redo).", sfm_dir)
    else:
        if setup is not None:
            t = database_sgformer(database, image_dir, names, pairs_path, features, matches, camera_mode,
                                  camera_model, seed, camera_params)
            phases["verification"] = t["import"] + t["verification"]
        else:
            t = database_sift(database, image_dir, names, pairs_path, camera_mode, camera_model, seed,
                              num_threads=num_threads, camera_params=camera_params)
            phases["matching"] = t["extraction"] + t["matching"]  # SIFT: extraction included
            phases["verification"] = t["verification"]
        verified = viewgraph.read_verified(database)
        filtered = None
        t0 = time.perf_counter()
        if pair_filter == "rotations":
            filtered = filter_pairs(database, verified, image_dir, sfm_dir, len(names), seed,
                                    num_threads, filter_mapper, reuse=not overwrite)
        phases["pair_filter"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if mapper_type == "incremental":
            rec, attempts = incremental_mapping(database, image_dir, sfm_dir, len(names), seed,
                                                max_attempts, num_threads, mapper)
        else:
            rec, attempts = global_mapping(database, image_dir, sfm_dir, len(names), seed, num_threads, mapper)
        phases["mapping"] = time.perf_counter() - t0
        write_model(rec, sfm_dir)
        t0 = time.perf_counter()
        folds = viewgraph.fold_check(rec, verified, seed=seed)
        phases["checks"] = time.perf_counter() - t0
        if folds["suspected"]:
            logger.warning("Fold check: %d registered image(s) disagree with most of their verified "
                           "pairs' rotations (suspected folds): %s", len(folds["suspected"]),
                           folds["suspected"][:20])
        logger.info("Time per phase (s): %s.", ", ".join(f"{k} {v:.1f}" for k, v in phases.items()))
    check = model_check(rec, len(names))
    summary = {"job": JOB, "version": sgformer_hloc.__version__, "inputs": stamp, "matcher": label,
               "mapper": mapper_type, "pairs": strategy, "num_pairs": len(pair_list), **summarize(rec, names),
               "attempts": attempts, "max_attempts": max_attempts, "reused": reused,
               "model_check": check, "pair_filter": filtered, "fold_check": folds,
               "model": str(sfm_dir), "features": str(features) if features else None,
               "matches": str(matches) if matches else None}
    if setup is not None and isinstance(setup.hook, matching.RotationTTA):
        summary["rotation_tta"] = {"pairs": setup.hook.calls, "rotated": setup.hook.rotated}
    if ref_cams is not None:
        summary["camera_errors"] = camera_errors(rec, ref_cams)
    summary["phase_seconds"] = phases
    summary["seconds"] = time.perf_counter() - t_start
    title = f"{label}: {rec.num_reg_images()}/{len(names)} images, {rec.num_points3D()} points"
    picture = viz.plot_model(rec, sfm_dir / "model_top.png", title=title)
    summary["picture"] = str(picture)
    hio.write_json_atomic(summary_path, hio.jsonable(summary))
    summary["table"] = summary_markdown(summary)
    (sfm_dir / "summary.md").write_text(summary["table"] + "\n")
    logger.info("Model: %d / %d images registered, %d points, mean track %.2f, reprojection error "
                "%s px, %d attempt(s).", summary["num_reg_images"], len(names), summary["num_points3D"],
                summary["mean_track_length"], f"{summary['mean_reprojection_error']:.3f}"
                if summary["mean_reprojection_error"] is not None else "-", len(attempts))
    if summary["unregistered"]:
        logger.info("Not registered: %s", summary["unregistered"][:20])
    if not check["passed"]:
        raise ReconstructionError(f"no reliable model: {check['reason']} (summary in {sfm_dir / 'summary.md'})")
    return summary


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.reconstruct``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(
        JOB, __doc__, "Rotated images: --rotation-tta (sgformer) tries image 1 upright and rotated by 180 deg "
                      "per pair; SIFT is rotation invariant. Outputs in OUTPUTS: model .bin files, "
                      "database.db, summary.json/.md, model_top.png, pairs-*.txt, feats_/matches- HDF5.")
    parser.add_argument("--images", type=Path, required=True, help="folder of photos (searched recursively)")
    parser.add_argument("--outputs", type=Path, required=True, help="output folder (the model goes here)")
    parser.add_argument("--image-list", type=Path, default=None,
                        help="text file of image names to use (default: every image in --images)")
    g = parser.add_argument_group("matcher")
    g.add_argument("--matcher", choices=matching.MATCHER_NAMES, default="sgformer",
                   help="sgformer (dense, default), sift (pycolmap SIFT extraction + matching: the "
                        "classical baseline, same pairs), or a pretrained sparse baseline: disk_lg, "
                        "aliked_lg, xfeat, xfeat_lg (optional wheels, README 'Baselines'; their detections "
                        "go through the same database import as sgformer)")
    g.add_argument("--weights", default=None,
                   help="SGFormer checkpoint: 'demo' (sgformer_hloc/weights/demo.pt, default) or a path")
    g.add_argument("--preset", choices=["tiny", "outdoor"], default=None,
                   help="with no --weights: randomly initialised weights (pipeline tests only)")
    g.add_argument("--conf", default="sgformer", help="dense conf (default: sgformer, 1 px cells)")
    g.add_argument("--max-kps", type=A.positive_int, default=8192,
                   help=A.range_help(A.positive_int, "keypoints kept per image (default: 8192)"))
    g.add_argument("--resize-max", type=parse_resize_max, default=None,
                   help=f"given to the matcher: {RESIZE_MAX_HELP} (default: the conf's, 1024)")
    g.add_argument("--rotation-tta", action="store_true",
                   help="sgformer: also match image 1 rotated by 180 deg, keep the better orientation "
                        "(for upside-down views, e.g. Middlebury temple 12-16; doubles matching time)")
    g = parser.add_argument_group("pairs")
    g.add_argument("--pairs", choices=PAIR_STRATEGIES, default="auto",
                   help="auto (default): exhaustive up to --exhaustive-max images, else retrieval")
    g.add_argument("--exhaustive-max", type=A.nonnegative_int, default=40,
                   help=A.range_help(A.nonnegative_int, "auto: images up to which pairs are exhaustive (default: 40)"))
    g.add_argument("--num-matched", type=A.positive_int, default=20,
                   help=A.range_help(A.positive_int, "retrieval: pairs per image (default: 20)"))
    g.add_argument("--overlap", type=A.positive_int, default=10,
                   help=A.range_help(A.positive_int, "sequential: successors per image (default: 10)"))
    g.add_argument("--loop", action="store_true", help="sequential: close the ring (last with first)")
    g = parser.add_argument_group("mapping")
    g.add_argument("--mapper", choices=MAPPERS, default="incremental",
                   help="incremental (default): COLMAP's incremental mapping, retried from other initial "
                        "pairs while images are missing; global: pycolmap's global SfM (GLOMAP: rotation "
                        "averaging, global positioning, bundle adjustment) on the same verified pairs, pair "
                        "filter and fold check (docs/sfm_mappers.md)")
    g.add_argument("--camera-mode", choices=["auto", "single", "per_image", "per_folder"], default="auto",
                   help="COLMAP camera sharing (default: auto: one camera per folder when its images "
                        "share a size and have no EXIF focal length, else COLMAP's auto, one camera "
                        "per image with its EXIF prior)")
    g.add_argument("--camera-model", default="SIMPLE_RADIAL", help="COLMAP camera model (default: SIMPLE_RADIAL)")
    g.add_argument("--camera-params", default=None,
                   help="prior intrinsics 'p1,p2,...' of --camera-model (e.g. 'f,cx,cy' for "
                        "SIMPLE_PINHOLE; refined by bundle adjustment; default: from EXIF or 1.2 x max side)")
    g.add_argument("--pair-filter", choices=PAIR_FILTERS, default="rotations",
                   help="rotations (default): before mapping, drop the verified pairs whose relative "
                        "rotation disagrees with the consensus of all pairs (wrong pairs of symmetric "
                        "scenes that fold the model); none: map every verified pair")
    g.add_argument("--seed", type=int, default=0, help="seed of RANSAC and mapping (default: 0)")
    g.add_argument("--max-attempts", type=A.positive_int, default=3,
                   help=A.range_help(A.positive_int, "incremental mapping attempts from different initial pairs "
                                                     "while images are missing (default: 3)"))
    g.add_argument("--num-threads", type=NUM_THREADS, default=1,
                   help=A.range_help(NUM_THREADS, "threads of mapping and of SIFT extraction / matching / "
                                                  "verification (default: 1, deterministic; more is faster, not "
                                                  "reproducible; -1 or 0: every core, COLMAP's convention)"))
    parser.add_argument("--reference", type=Path, default=None,
                        help="reference cameras: a COLMAP model folder, a Middlebury *_par.txt, or a posed "
                             "scene's cameras.txt (or its folder); camera errors after similarity alignment")
    parser.add_argument("--overwrite", action="store_true", help="recompute matches, the pair filter's calibration and the model")
    jobs.add_logging_arguments(parser)
    args = jobs.parse_job_args(parser, argv)

    def run() -> dict:
        return main(args.images, args.outputs, args.matcher, args.weights, args.preset, args.conf,
                    args.pairs, args.num_matched, args.overlap, args.loop, args.exhaustive_max,
                    args.image_list, args.camera_mode, args.camera_model, args.camera_params,
                    args.reference,
                    args.rotation_tta, args.seed, args.max_attempts, args.num_threads, args.max_kps,
                    overwrite=args.overwrite, resize_max=args.resize_max, pair_filter=args.pair_filter,
                    mapper_type=args.mapper)

    summary = jobs.run_cli(JOB, run)
    print(summary["table"])
    return summary


if __name__ == "__main__":
    cli()
