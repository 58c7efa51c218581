"""MegaDepth-1500 relative pose (the paper's Table 6), LoFTR protocol.

::

    python -m pipelines.megadepth --dataset data/megadepth/test --outputs out/megadepth \\
        --scene-info assets/megadepth_test_1500_scene_info --methods sgformer,sift

Data: LoFTR's scene_info files (pickled dicts or npz archives with ``image_paths``,
``intrinsics``, ``poses`` world-to-camera, ``pair_infos``) and the list ``megadepth_test_1500.txt``
(one npz stem per line). ``--scene-info`` is a list file, a folder (its
``megadepth_test_1500.txt`` if present, else every ``*.npz`` in it) or one npz file; by default
the list is looked for in ``--dataset`` and its sub-folders, then npz files there. ``image_paths``
are relative to ``--dataset`` (the data root; also tried relative to the npz's folder). Pairs whose
images are missing are skipped and counted (an error only if none exists); pairs listed twice are
evaluated once.

Protocol (``notes/loftr-protocols.md`` section 6):

- images resized so that the **longest side is 832** (never upscaled; rounded). LoFTR zero-pads
  to an 832x832 square with masks; SGFormer pads internally, bottom-right, to the next multiple of
  16 with masks, so padded cells never match and take no part in attention -- the same computation
  without the extra padded rows. kornia LoFTR floors the sides to 8 (``sgformer_hloc.matchers``);
  SIFT detects at the same 832 size. Matches are mapped back to original pixels (the frame of ``K``).
- keypoints (hloc frame) get +0.5 to reach the COLMAP frame of the MegaDepth intrinsics.
- pose: ``cv2.findEssentialMat`` RANSAC at 0.5 px / mean focal, confidence 0.99999, best
  ``recoverPose`` candidate (``sgformer_hloc.metrics.estimate_pose``); pair error
  ``max(R error, t error)`` in degrees (inf on failure or < 5 matches); AUC@5/10/20 (LoFTR's
  ``error_auc``), in percent.
- Acc: per pair the fraction of matches with squared symmetric epipolar distance (normalised
  coordinates, ground-truth E) below 5e-4, averaged over pairs (0 for a pair without matches).
- MRE: per pair the mean of that squared symmetric epipolar distance over its matches (unit:
  normalised image coordinates squared, i.e. dimensionless, as LoFTR's ``epi_errs``), averaged over
  the pairs that have matches; Var: its variance over those pairs (population variance).

Writes ``results.json``, ``results.md`` (Table 6 layout, the paper's rows marked "(paper)"),
``pose_error_curve.png`` (fraction of pairs with pose error <= x) and ``matches.png`` (like the
paper's Fig. 11: chosen pairs, the first two methods side by side, matches green where the
epipolar error is below 5e-4, annotated with the rotation and translation errors).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from sgformer_hloc import argtypes as A
from sgformer_hloc import datasets, jobs, viz
from sgformer_hloc import evaluation as E
from sgformer_hloc import io as hio
from sgformer_hloc import metrics as M
from sgformer_hloc.errors import DatasetError
from sgformer_hloc.images import read_image, resize_to, resized_size
# the protocol lives in the library (shared with the posed job); its names stay reachable from here
from sgformer_hloc.relpose import (AUC_THRESHOLDS, RANSAC_CONF, RANSAC_THRESH, aggregate,  # noqa: F401
                                   evaluate_methods, evaluate_pair)

logger = logging.getLogger("sgformer_hloc.pipelines.megadepth")

JOB = "megadepth"
RESIZE_MAX = 832
FIGURE_SIDE = 640
# SGFormer paper, Table 6 (notes section 1.1): AUC in percent
PAPER_ROWS = {
    "SGFormer (paper)": {"auc": (52.2, 68.9, 81.0), "acc": 0.982, "mre": 1.433e-4, "var": 2.278e-5},
    "LoFTR retrained (paper)": {"auc": (50.9, 67.5, 80.3), "acc": 0.962, "mre": 2.012e-4, "var": 3.518e-5},
}


# =============================================================================================
# Evaluation
# =============================================================================================
def table(results: dict, stats: dict, resize_max: int) -> str:
    headers = ["Method", "AUC@5°", "AUC@10°", "AUC@20°", "Acc", "MRE", "Var", "matches/pair", "pairs"]
    rows = []
    for label, r in results.items():
        rows.append([label] + [E.fmt(r["auc"][f"{t:g}"], 1) for t in AUC_THRESHOLDS]
                    + [E.fmt(r["acc"], 3), E.fmt(r["mre"], 3, True), E.fmt(r["var"], 3, True),
                       f"{r['mean_matches']:.0f}", str(r["num_pairs"])])
    for label, p in PAPER_ROWS.items():
        rows.append([label] + [E.fmt(v, 1) for v in p["auc"]]
                    + [E.fmt(p["acc"], 3), E.fmt(p["mre"], 3, True), E.fmt(p["var"], 3, True), "-", "1500"])
    title = (f"MegaDepth relative pose (Table 6 layout; longest side {resize_max}; AUC of max(R, t) error in %, "
             "Acc = epipolar precision at 5e-4, MRE = mean squared symmetric epipolar distance in normalised "
             "coordinates (dimensionless), Var = its variance over pairs). "
             f"Evaluated {stats['pairs_with_images']} of {stats['unique_pairs']} listed pairs "
             f"({stats['pairs_missing_images']} skipped: images missing). Rows marked (paper) are the SGFormer "
             "paper's published numbers, not measured here.")
    return title + "\n\n" + E.markdown_table(headers, rows)


def _figure_image(path: Path, side: int) -> tuple[np.ndarray, np.ndarray]:
    image = read_image(path, grayscale=False)
    h, w = image.shape[:2]
    size = resized_size(w, h, side)
    return resize_to(image, size), np.array([w / size[0], h / size[1]])


def match_figure(runs: list, evaluations: dict, pairs: list[datasets.PairInfo], path: Path,
                 num_pairs: int = 3) -> Path | None:
    """Fig. 11-like: rows = chosen pairs (evenly spread over the evaluated list), columns = the
    first two methods."""
    if not pairs or num_pairs <= 0:
        return None
    chosen = [pairs[i] for i in sorted(set(np.linspace(0, len(pairs) - 1, min(num_pairs, len(pairs))).round()
                                           .astype(int)))]
    grid = []
    for pair in chosen:
        (im0, s0), (im1, s1) = _figure_image(pair.path0, FIGURE_SIDE), _figure_image(pair.path1, FIGURE_SIDE)
        row = []
        for run in runs[:2]:
            arrays, _ = run.records[pair.key]
            ev = evaluations[run.method.label][pair.key]
            k0 = (np.asarray(arrays["keypoints0"], np.float64) + 0.5) / s0 - 0.5
            k1 = (np.asarray(arrays["keypoints1"], np.float64) + 0.5) / s1 - 0.5
            colors = viz.correctness_colors(ev["epi_errs"] < M.EPIPOLAR_THRESHOLD)
            title = (f"{run.method.short_label} | {Path(pair.key[0]).stem[:14]}-{Path(pair.key[1]).stem[:14]} | "
                     f"{ev['num_matches']} matches | ΔR {ev['R_err']:.1f}°  Δt {ev['t_err']:.1f}°")
            row.append(viz.plot_matches(im0, im1, k0, k1, colors=colors, title=title, max_matches=1000))
        grid.append(row)
    return viz.compose_figures(grid, path)


# =============================================================================================
# Job
# =============================================================================================
def main(dataset: str | Path, outputs: str | Path, methods: str | Sequence[str] = "sgformer,sift",
         scene_info: str | Path | None = None, resize_max: int = RESIZE_MAX, match_threshold: float | None = None,
         ransac_thresh: float = RANSAC_THRESH, cache_dir: str | Path | None = None, device: str | None = None,
         max_pairs: int | None = None, figure_pairs: int = 3) -> dict:
    """Evaluate the methods on MegaDepth-format data; returns the results dict (also written to
    ``outputs/results.json``) plus ``table``, ``stats`` (listed / evaluated / skipped pairs) and
    ``runs`` (per-method cache counts)."""
    dataset, outputs = Path(dataset).resolve(), Path(outputs)
    method_list = E.parse_methods(methods)
    all_pairs, stats = datasets.read_megadepth_pairs(dataset, scene_info)
    pairs = [p for p in all_pairs if p.has_images]
    if not pairs:
        example = next((p for p in all_pairs), None)
        hint = (f" (e.g. {dataset / example.key[0]} does not exist)" if example else "")
        raise DatasetError(
            f"none of the {stats['unique_pairs']} listed pairs ({stats['listed_pairs']} entries in "
            f"{len(stats['scene_info_files'])} scene_info files) has its images under {dataset}{hint}: --dataset "
            "must be the data root that the scene_info image_paths are relative to")
    if max_pairs:
        pairs = pairs[:max_pairs]
    logger.info("MegaDepth: %d listed pairs, %d with images (%d skipped: images missing, %d without K/pose); "
                "evaluating %d with %d methods", stats["unique_pairs"], stats["pairs_with_images"],
                stats["pairs_missing_images"], stats["pairs_without_calibration"], len(pairs), len(method_list))
    stats["evaluated_pairs"] = len(pairs)
    cache_dir = Path(cache_dir) if cache_dir else outputs / "cache"
    runs, evaluations, results, infos = evaluate_methods(method_list, pairs, JOB, str(dataset), cache_dir, resize_max,
                                                         match_threshold, ransac_thresh, device)
    outputs.mkdir(parents=True, exist_ok=True)
    md = table(results, stats, resize_max)
    hio.write_text_atomic(outputs / "results.md", md + "\n")
    legend = E.legend_labels(method_list)
    viz.plot_cumulative_errors({legend[lbl]: [r["pose_error"] for r in ev.values()] for lbl, ev in evaluations.items()},
                               outputs / "pose_error_curve.png", max_error=max(AUC_THRESHOLDS),
                               title=f"MegaDepth pose error ({len(pairs)} pairs)")
    figures = ["pose_error_curve.png"]
    if match_figure(runs, evaluations, pairs, outputs / "matches.png", figure_pairs):
        figures.append("matches.png")
    conf = {"dataset": str(dataset), "scene_info": str(scene_info) if scene_info else None, "outputs": str(outputs),
            "resize_max": resize_max, "match_threshold": match_threshold, "ransac_thresh_px": ransac_thresh,
            "ransac_conf": RANSAC_CONF, "epipolar_threshold": M.EPIPOLAR_THRESHOLD, "max_pairs": max_pairs,
            "padding": "SGFormer pads bottom-right to a multiple of 16 with masks (LoFTR: 832x832 square with masks)",
            "keypoint_frame": "hloc + 0.5 = COLMAP frame of K", "mre_unit": "normalised image coordinates squared"}
    path = E.write_results(outputs, JOB, conf, infos, results, dataset_stats=stats, paper=PAPER_ROWS, figures=figures)
    summary = ", ".join(f"{lbl} AUC@5/10/20 " + "/".join(f"{r['auc'][f'{t:g}']:.1f}" for t in AUC_THRESHOLDS)
                        for lbl, r in results.items())
    logger.info("MegaDepth: %d methods x %d pairs (%d computed, %d cached; %d listed pairs skipped for missing "
                "images): %s; wrote %s", len(runs), len(pairs), sum(r.computed for r in runs),
                sum(r.cached for r in runs), stats["pairs_missing_images"], summary, path)
    return {"results": results, "table": md, "stats": stats, "results_path": path,
            "runs": E.cache_counts(runs)}


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.megadepth``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(
        JOB, __doc__, "Longest side 832 (never upscaled); SGFormer pads internally to a multiple of 16 with "
                      "masks. Pose by LoFTR's protocol (RANSAC 0.5 px / mean focal, conf 0.99999); AUC@5/10/20 "
                      "of max(R, t) error; Acc = epipolar precision at 5e-4; MRE = mean squared symmetric "
                      "epipolar distance in normalised coordinates per pair, averaged over pairs; Var = its "
                      "variance over pairs.")
    parser.add_argument("--dataset", type=Path, required=True,
                        help="MegaDepth data root (image_paths of the scene_info files are relative to it)")
    parser.add_argument("--scene-info", type=Path, default=None,
                        help=f"{datasets.MEGADEPTH_LIST_NAME}, a folder of scene_info npz files, or one npz "
                             f"(default: look for {datasets.MEGADEPTH_LIST_NAME} in DATASET and its "
                             "sub-folders, then *.npz there)")
    jobs.add_evaluation_arguments(parser)
    jobs.add_pose_arguments(parser, RESIZE_MAX)
    parser.add_argument("--max-pairs", type=A.positive_int, default=None,
                        help=A.range_help(A.positive_int, "only the first N pairs with images (default: all)"))
    parser.add_argument("--figure-pairs", type=A.nonnegative_int, default=3,
                        help=A.range_help(A.nonnegative_int, "pairs drawn in matches.png, evenly spread over the "
                                                             "evaluated ones (default: 3)"))
    args = jobs.parse_job_args(parser, argv)
    out = jobs.run_cli(JOB, lambda: main(args.dataset, args.outputs, args.methods, args.scene_info, args.resize_max,
                                         args.match_threshold, args.ransac_thresh, args.cache, args.device,
                                         args.max_pairs, args.figure_pairs),
                       jobs.EVALUATION_ERRORS)
    print(out["table"])
    return out


if __name__ == "__main__":
    cli()
