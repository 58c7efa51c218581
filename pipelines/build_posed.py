"""A posed scene (the real relative-pose validation format) from a many-view model of a photo folder.

::

    python -m pipelines.reconstruct --images PHOTOS --outputs SFM --matcher aliked_lg   # or sift
    python -m pipelines.build_posed --sfm SFM --images PHOTOS --out runs/validation/SCENE \\
        --source "github.com/OWNER/REPO@COMMIT path/, licence ..."

MegaDepth's approach on a small scale: the poses are those of a bundle-adjusted many-view model,
and the pairs are chosen by the 3D points both images see.

1. **Acceptance** (else the job refuses and writes nothing): at least ``--min-registered`` (80 %)
   of the photos registered, mean reprojection error below ``--max-reprojection`` (1 px), and a
   clean fold check (``summary.json`` of ``pipelines.reconstruct``: no camera whose verified pairs
   agree better on another orientation).
2. **Undistortion**: COLMAP's undistorter (``pycolmap.undistort_images``) turns the model's cameras
   into pinhole ones and writes the undistorted photos; the posed scene stores those, with
   intrinsics in the OpenCV pixel frame (COLMAP's principal point - 0.5).
3. **Pairs**: the overlap of a pair is ``min(|P_a & P_b| / |P_a|, |P_a & P_b| / |P_b|)`` for the
   sets P of 3D points each image observes (D2-Net / MegaDepth's covisibility score, the smaller of
   its two directions). Candidates: overlap in ``--overlap`` (MegaDepth's 0.1-0.7), at least
   ``--min-common`` common points, and a median triangulation angle of the common points of at
   least ``--min-angle`` degrees (so that the true translation direction is well defined). Of the
   candidates ``--num-pairs`` are drawn (seeded), as evenly as the candidates allow over the
   overlap bins 0.1-0.3, 0.3-0.5, 0.5-0.7; fewer than ``--min-pairs`` candidates is a refusal.

Writes ``OUT/images/``, ``cameras.txt``, ``pairs.txt``, ``SOURCE.txt`` (the given source and the
build facts) and ``build.json``.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np
import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pycolmap

from sgformer_hloc import argtypes as A
from sgformer_hloc import colmap, datasets, jobs
from sgformer_hloc import geometry as geo
from sgformer_hloc import io as hio
from sgformer_hloc.errors import DatasetError

logger = logging.getLogger("sgformer_hloc.pipelines.build_posed")

JOB = "build_posed"
MIN_REGISTERED = 0.8
MAX_REPROJECTION = 1.0
OVERLAP = (0.1, 0.7)
OVERLAP_BINS = (0.1, 0.3, 0.5, 0.7)
MIN_COMMON = 100
MIN_ANGLE = 2.0
NUM_PAIRS = 50
MIN_PAIRS = 40


def acceptance(summary: dict, min_registered: float = MIN_REGISTERED,
               max_reprojection: float = MAX_REPROJECTION) -> list[str]:
    """Why a reconstruct ``summary.json`` is not good enough to give poses (empty when it is)."""
    why = []
    n, reg = summary["num_images"], summary["num_reg_images"]
    if reg < min_registered * n:
        why.append(f"{reg} of {n} images registered ({100 * reg / max(n, 1):.0f} %, needs {100 * min_registered:.0f} %)")
    err = summary.get("mean_reprojection_error")
    if err is None or not err < max_reprojection:
        why.append(f"mean reprojection error {err if err is None else f'{err:.3f}'} px (needs < {max_reprojection:g})")
    folds = summary.get("fold_check")
    if folds is None:
        why.append("no fold check in summary.json (run pipelines.reconstruct with its default pair filter)")
    elif folds["suspected"]:
        why.append(f"fold check: {len(folds['suspected'])} suspected camera(s): {', '.join(folds['suspected'][:8])}")
    return why


def select_pairs(overlap: np.ndarray, common: np.ndarray, angle: np.ndarray, num_pairs: int = NUM_PAIRS,
                 overlap_range: Sequence[float] = OVERLAP, min_common: int = MIN_COMMON, min_angle: float = MIN_ANGLE,
                 seed: int = 0) -> tuple[list[tuple[int, int]], int]:
    """Draw up to ``num_pairs`` index pairs (a < b) among the candidates, spread over the overlap
    bins (a bin short of candidates gives its share to the others). Returns (pairs, candidates)."""
    lo, hi = overlap_range
    cand = np.argwhere(np.triu((overlap >= lo) & (overlap <= hi) & (common >= min_common) & (angle >= min_angle), 1))
    rng = np.random.default_rng(seed)
    edges = [e for e in OVERLAP_BINS if lo <= e <= hi]
    edges = sorted(set([lo] + edges + [hi]))
    bins = [[tuple(map(int, c)) for c in cand if b0 <= overlap[tuple(c)] < b1 or (b1 == hi and overlap[tuple(c)] == hi)]
            for b0, b1 in zip(edges[:-1], edges[1:])]
    for b in bins:
        rng.shuffle(b)
    chosen: list[tuple[int, int]] = []
    while len(chosen) < num_pairs and any(bins):
        for b in bins:  # round robin: equal shares while every bin lasts
            if b and len(chosen) < num_pairs:
                chosen.append(b.pop())
    return sorted(chosen), len(cand)


def undistort(sfm: Path, images: Path, work: Path) -> pycolmap.Reconstruction:
    """COLMAP's undistorter into ``work`` (``images/``, ``sparse/``); returns the pinhole model."""
    with colmap.quiet_colmap():
        pycolmap.undistort_images(str(work), str(sfm), str(images), output_type="COLMAP")
    return pycolmap.Reconstruction(str(work / "sparse"))


def posed_cameras(rec: pycolmap.Reconstruction, ids: Sequence[int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (K in the OpenCV pixel frame, T_w2c)} of undistorted images."""
    out = {}
    for i in ids:
        image = rec.images[i]
        cam = rec.cameras[image.camera_id]
        distortion = np.asarray(cam.params)[list(cam.extra_params_idxs())]
        if np.any(distortion != 0):  # COLMAP copies a camera without distortion as it is
            raise DatasetError(f"{image.name}: camera {cam.model.name} still distorted after undistortion")
        K = np.array(cam.calibration_matrix(), np.float64)
        K[:2, 2] -= geo.HLOC_TO_COLMAP  # COLMAP's pixel centre 0.5 -> OpenCV's 0
        T = np.eye(4)
        T[:3] = image.cam_from_world().matrix()
        out[image.name] = (K, T)
    return out


def main(sfm: str | Path, images: str | Path, out: str | Path, source: str = "",
         num_pairs: int = NUM_PAIRS, min_pairs: int = MIN_PAIRS, overlap: Sequence[float] = OVERLAP,
         min_common: int = MIN_COMMON, min_angle: float = MIN_ANGLE, min_registered: float = MIN_REGISTERED,
         max_reprojection: float = MAX_REPROJECTION, seed: int = 0, overwrite: bool = False) -> dict:
    """Build the posed scene ``out`` from the reconstruct outputs ``sfm`` of the photos ``images``;
    returns the build facts (also ``build.json``). Raises :class:`DatasetError` on a refusal."""
    sfm, images, out = Path(sfm), Path(images), Path(out)
    summary_path = sfm / "summary.json"
    if not summary_path.is_file():
        raise DatasetError(f"{summary_path} not found: --sfm must be the --outputs folder of pipelines.reconstruct")
    hio.check_output_folder(out, {"--images": images, "--sfm": sfm})
    hio.prepare_output_folder(out, JOB, overwrite, remove=False)
    if not 0 <= overlap[0] < overlap[1] <= 1:
        raise DatasetError(f"--overlap {overlap[0]:g} {overlap[1]:g}: needs 0 <= LO < HI <= 1")
    summary = json.loads(summary_path.read_text())
    refused = acceptance(summary, min_registered, max_reprojection)
    if refused:
        raise DatasetError(f"{sfm}: the model is not accepted as pose ground truth: " + "; ".join(refused))
    with tempfile.TemporaryDirectory(prefix="undistort-", dir=out.parent if out.parent.exists() else None) as tmp:
        rec = undistort(sfm, images, Path(tmp))
        ids, ov, common, angle = colmap.covisibility(rec)
        chosen, num_candidates = select_pairs(ov, common, angle, num_pairs, overlap, min_common, min_angle, seed)
        if len(chosen) < min_pairs:
            raise DatasetError(f"{sfm}: only {num_candidates} pair(s) have overlap {overlap[0]:g}-{overlap[1]:g}, "
                               f">= {min_common} common points and a median triangulation angle >= {min_angle:g} "
                               f"deg (needs {min_pairs})")
        used = sorted({i for p in chosen for i in p})
        cams = posed_cameras(rec, [ids[i] for i in used])
        if out.exists():
            shutil.rmtree(out)
        hio.write_stamp(out, JOB)
        (out / datasets.POSED_IMAGES).mkdir(parents=True)
        for name in cams:
            target = out / datasets.POSED_IMAGES / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(Path(tmp) / "images" / name, target)
    names = {i: rec.images[ids[i]].name for i in used}
    pairs = [(names[a], names[b]) for a, b in chosen]
    facts = {"sfm": str(sfm), "images": str(images), "matcher": summary.get("matcher"),
             "num_images": summary["num_images"], "num_reg_images": summary["num_reg_images"],
             "mean_reprojection_error": summary["mean_reprojection_error"],
             "fold_check_pairs": summary["fold_check"]["pairs_checked"], "num_points3D": rec.num_points3D(),
             "candidates": num_candidates, "num_pairs": len(pairs), "images_used": len(cams),
             "overlap": [float(ov[a, b]) for a, b in chosen], "common_points": [int(common[a, b]) for a, b in chosen],
             "triangulation_angle_deg": [float(angle[a, b]) for a, b in chosen],
             "criteria": {"overlap": list(overlap), "min_common": min_common, "min_angle_deg": min_angle,
                          "min_registered": min_registered, "max_reprojection_px": max_reprojection, "seed": seed}}
    text = "\n".join([source.strip() or "source: not given",
                      f"poses    many-view model of {facts['num_reg_images']} / {facts['num_images']} photos "
                      f"({facts['matcher']}, pipelines.reconstruct), mean reprojection error "
                      f"{facts['mean_reprojection_error']:.3f} px, fold check clean; undistorted to pinhole by COLMAP",
                      f"pairs    {len(pairs)} of {num_candidates} candidates (overlap {overlap[0]:g}-{overlap[1]:g}, "
                      f">= {min_common} common points, median triangulation angle >= {min_angle:g} deg), "
                      f"seed {seed}; built by python -m pipelines.build_posed"])
    datasets.write_posed_scene(out, cams, pairs, source=text)
    hio.write_json_atomic(out / "build.json", facts)
    logger.info("Posed scene %s: %d pairs of %d candidates over %d images (overlap median %.2f, angle median %.1f deg)",
                out, len(pairs), num_candidates, len(cams), np.median(facts["overlap"]),
                np.median(facts["triangulation_angle_deg"]))
    return facts


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.build_posed``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(JOB, __doc__, "Accepted models: >= 80 % registered, mean reprojection error < 1 px, "
                                           "clean fold check. Pairs: overlap 0.1-0.7, >= 100 common points, "
                                           "median triangulation angle >= 2 deg; 50 drawn over the overlap bins.")
    parser.add_argument("--sfm", type=Path, required=True, help="the --outputs folder of pipelines.reconstruct")
    parser.add_argument("--images", type=Path, required=True, help="the photo folder that was reconstructed")
    parser.add_argument("--out", type=Path, required=True, help="the posed scene folder to write")
    parser.add_argument("--source", default="", help="where the photos come from (repository, commit, licence): "
                                                     "first lines of SOURCE.txt")
    parser.add_argument("--num-pairs", type=A.positive_int, default=NUM_PAIRS,
                        help=A.range_help(A.positive_int, "pairs to draw (default: 50)"))
    parser.add_argument("--min-pairs", type=A.positive_int, default=MIN_PAIRS,
                        help=A.range_help(A.positive_int, "refuse below this many (default: 40)"))
    parser.add_argument("--overlap", type=A.unit_interval, nargs=2, default=OVERLAP, metavar=("LO", "HI"),
                        help="covisibility range (default: 0.1 0.7); 0 <= LO < HI <= 1")
    parser.add_argument("--min-common", type=A.nonnegative_int, default=MIN_COMMON,
                        help=A.range_help(A.nonnegative_int, "common 3D points (default: 100)"))
    parser.add_argument("--min-angle", type=A.angle_degrees, default=MIN_ANGLE,
                        help=A.range_help(A.angle_degrees, "median triangulation angle in degrees (default: 2)"))
    parser.add_argument("--min-registered", type=A.unit_interval, default=MIN_REGISTERED,
                        help=A.range_help(A.unit_interval, "share of photos registered (default: 0.8)"))
    parser.add_argument("--max-reprojection", type=A.positive_float, default=MAX_REPROJECTION,
                        help=A.range_help(A.positive_float, "mean reprojection error in px (default: 1)"))
    parser.add_argument("--seed", type=int, default=0, help="pair drawing seed (default: 0)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    jobs.add_logging_arguments(parser)
    args = jobs.parse_job_args(parser, argv)
    facts = jobs.run_cli(JOB, lambda: main(args.sfm, args.images, args.out, args.source, args.num_pairs, args.min_pairs,
                                           args.overlap, args.min_common, args.min_angle, args.min_registered,
                                           args.max_reprojection, args.seed, args.overwrite))
    print(f"{args.out}: {facts['num_pairs']} pairs of {facts['candidates']} candidates, "
          f"{facts['images_used']} images")
    return facts


if __name__ == "__main__":
    cli()
