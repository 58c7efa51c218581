"""The rotation-consensus pair filter and its calibration rounds: the focal length of the relative
rotations from one or two throw-away mappings, each round kept in ``calibration.json`` under a
digest of everything it read, so that a rerun (or the other mapper on the same outputs) does not
map again."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pycolmap

from .. import io as hio
from .. import viewgraph
from ..errors import ReconstructionError
from .mapping import incremental_mapping
from .options import incremental_options

logger = logging.getLogger(__name__)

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
