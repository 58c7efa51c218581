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
   initial-pair tests the best pairs fail (:func:`sgformer_hloc.sfm.initial_pair.initial_pair_test`). Two-view tracks
   (COLMAP ignores them by default) are kept for dense matches, whose keypoints are per pair (a
   point of image B matched in A-B and in B-C rarely lands in one 1 px cell, so most true points
   are two-view tracks: temple, 11 -> 14 of 16 views registered), and for any set under 10 images,
   without which a small set's initial pair has too few points and COLMAP discards it.
   ``--mapper global``: pycolmap's global SfM (GLOMAP, ``pycolmap.global_mapping``: rotation
   averaging, track establishment, global positioning, bundle adjustment, retriangulation) on the
   same database: same matches, verified geometries and pair filter, then the same fold check;
   CPU solvers, ``num_threads`` and the seed everywhere, so the same input gives the same model
   (:func:`sgformer_hloc.sfm.mapping.global_mapping`; docs/sfm_mappers.md compares the two).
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

This module is the job: its options and the order of the steps. The steps themselves are the
library's SfM package, :mod:`sgformer_hloc.sfm` (database, options, mapping, initial_pair,
calibration, checks, reference, summary); the names that tests and docs use from here
(:func:`list_images`, :func:`make_pairs`, :func:`read_reference_cameras`, :func:`camera_errors`,
:func:`model_check`, :class:`ReconstructionError`, ...) are re-exported.
"""


from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import sgformer_hloc  # before pycolmap: the package binds the zlib users first (its __init__)
import pycolmap
from sgformer_hloc import argtypes as A
from sgformer_hloc import colmap, jobs, matching, viewgraph
from sgformer_hloc import io as hio
from sgformer_hloc.errors import ReconstructionError  # noqa: F401  (documented here)
from sgformer_hloc.images import RESIZE_MAX_HELP, parse_resize_max
from sgformer_hloc.sfm.calibration import CALIBRATION_FILE, filter_pairs  # noqa: F401
from sgformer_hloc.sfm.checks import MIN_MULTIVIEW_POINTS, MIN_REG_IMAGES, fold_check, model_check  # noqa: F401
from sgformer_hloc.sfm.database import (IMAGE_EXTENSIONS, PAIR_STRATEGIES, database_sgformer,  # noqa: F401
                                        database_sift, list_images, make_pairs)
from sgformer_hloc.sfm.initial_pair import initial_pair_report, initial_pair_test  # noqa: F401
from sgformer_hloc.sfm.mapping import MODEL_FILES, global_mapping, incremental_mapping, write_model  # noqa: F401
from sgformer_hloc.sfm.options import (DENSE_GLOBAL_MAPPER, DENSE_MAPPER, MAPPERS, global_options,  # noqa: F401
                                       incremental_options, merged_options)
from sgformer_hloc.sfm.reference import camera_errors, read_reference_cameras  # noqa: F401
from sgformer_hloc.sfm.summary import previous_run, summarize, summary_markdown, write_summary  # noqa: F401

logger = logging.getLogger("sgformer_hloc.pipelines.reconstruct")

JOB = "reconstruct"
PAIR_FILTERS = ("rotations", "none")
#: ``--num-threads``: COLMAP reads -1 and 0 as every core
NUM_THREADS = A.int_in(-1)
EPILOG = ("Rotated images: --rotation-tta (sgformer) tries image 1 upright and rotated by 180 deg per pair; "
          "SIFT is rotation invariant. Outputs in OUTPUTS: model .bin files, database.db, summary.json/.md, "
          "model_top.png, pairs-*.txt, feats_/matches- HDF5.")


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
    old = None if overwrite else previous_run(sfm_dir, stamp)
    reused = old is not None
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
        folds = fold_check(rec, verified, seed=seed)
        phases["checks"] = time.perf_counter() - t0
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
    write_summary(summary, rec, sfm_dir)
    if not check["passed"]:
        raise ReconstructionError(f"no reliable model: {check['reason']} (summary in {sfm_dir / 'summary.md'})")
    return summary


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.reconstruct``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(JOB, __doc__, EPILOG, paths={"--images": "folder of photos (searched recursively)",
                                                         "--outputs": "output folder (the model goes here)"})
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
