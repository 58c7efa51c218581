"""Mapping: pycolmap's incremental mapping with retries from other initial pairs (the largest
model kept), or its global SfM (GLOMAP), on the database as it stands; one attempt record each
for the summary, and the model written in place of the last one."""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pycolmap

from .. import colmap
from ..errors import ReconstructionError
from .database import verified_pairs
from .initial_pair import initial_pair_report
from .options import global_options, incremental_options, merged_options

logger = logging.getLogger(__name__)

MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "frames.bin", "rigs.bin")


def _model_key(rec: pycolmap.Reconstruction) -> tuple[int, int]:
    return rec.num_reg_images(), rec.num_points3D()


def _run_mapper(mapper: Callable[..., Mapping[int, pycolmap.Reconstruction]], database: Path, image_dir: Path,
                out_dir: Path, options: object) -> tuple[pycolmap.Reconstruction | None, dict]:
    """One run of a pycolmap mapper (``pycolmap.incremental_mapping`` or ``global_mapping``, COLMAP's
    log quiet): the largest of its models (registered images, then points) and the counts of its
    attempt record, the same for both mappers."""
    t0 = time.perf_counter()
    with colmap.quiet_colmap():
        models = mapper(str(database), str(image_dir), str(out_dir), options=options)
    largest = max(models.values(), key=_model_key) if models else None
    return largest, {"num_models": len(models), "seconds": time.perf_counter() - t0,
                     "num_reg_images": largest.num_reg_images() if largest else 0,
                     "num_points3D": largest.num_points3D() if largest else 0}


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
        largest, counts = _run_mapper(pycolmap.incremental_mapping, database, image_dir, out_dir,
                                      pycolmap.IncrementalPipelineOptions(opts))
        info = {"attempt": k + 1, "init_pair": list(init) if init else "colmap's choice",
                "relaxed": relaxed, **counts}
        attempts.append(info)
        logger.info("Mapping attempt %d (initial pair %s%s): %d models, largest %d / %d images, %d "
                    "points.", k + 1, info["init_pair"], f", relaxed {relaxed}" if relaxed else "",
                    info["num_models"], info["num_reg_images"], num_images, info["num_points3D"])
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
    largest, counts = _run_mapper(pycolmap.global_mapping, database, image_dir, out_dir,
                                  pycolmap.GlobalPipelineOptions(opts))
    info = {"attempt": 1, "mapper": "global", "init_pair": None, "relaxed": {}, **counts}
    logger.info("Global mapping: %d models, largest %d / %d images, %d points (%.1f s).", info["num_models"],
                info["num_reg_images"], num_images, info["num_points3D"], info["seconds"])
    if largest is None:
        raise ReconstructionError(
            f"Global mapping (pycolmap GLOMAP) gave no model of >= {opts['min_model_size']} images from "
            f"{len(candidates)} verified pairs of {database}: rotation averaging or global positioning "
            "failed (it needs points seen in >= 3 images, and focal lengths near the truth); try "
            "--mapper incremental, or give --camera-params")
    return largest, [info]


def _first_pair(rec: pycolmap.Reconstruction, candidates: Sequence[tuple[int, int, int]]) -> tuple[int, int]:
    """The candidate pair COLMAP most likely started from (both images registered, most inliers),
    so that a retry does not start there again."""
    reg = set(rec.reg_image_ids())
    return next(((a, b) for a, b, _ in candidates if a in reg and b in reg), (-1, -1))


def write_model(rec: pycolmap.Reconstruction, sfm_dir: Path) -> None:
    """``rec`` in ``sfm_dir``, in place of the model files of an earlier run (a model of fewer
    parts must not leave old ones beside it)."""
    for name in MODEL_FILES:
        if (sfm_dir / name).exists():
            (sfm_dir / name).unlink()
    rec.write(str(sfm_dir))
