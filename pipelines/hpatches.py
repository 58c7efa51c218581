"""HPatches mean matching accuracy (the paper's Table 2), D2-Net / immatch protocol.

::

    python -m pipelines.hpatches --dataset hpatches-sequences-release --outputs out/hpatches \\
        --methods sgformer,sift

Protocol (``notes/loftr-protocols.md`` section 9):

- sequence folders ``i_*`` (illumination) and ``v_*`` (viewpoint) with ``1.ppm .. 6.ppm`` and
  ``H_1_2 .. H_1_6``; pairs ``(1, k)``, k = 2..6. The eight sequences D2-Net drops for their size
  (> 1600x1200) are skipped when present (``--keep-oversized`` keeps them).
- each image is resized so that its **shorter side is 480** (never upscaled; rounded), then each side
  is **floored to the network multiple**: 16 for SGFormer (its padding multiple, so no padded cells),
  8 for LoFTR (immatch) and for SIFT (immatch's default). The matcher gets the resized images as
  they are; matches stay in the resized frame and the ground truth becomes ``H' = S2^-1 H S1``,
  ``S = diag(w_orig / w_resized, h_orig / h_resized, 1)``, so the thresholds are pixels at 480.
- per pair the fraction of matches with ``|H'(p1) - p2| <= t`` for t = 1..10 px (a pair without
  matches scores 0), averaged over pairs: overall, illumination (``i_``), viewpoint (``v_``).

Writes ``results.json``, ``results.md`` (Table 2 layout, the paper's published rows marked
"(paper)"), ``mma.png`` (MMA vs threshold, overall) and ``mma_splits.png`` (overall /
illumination / viewpoint), and ``matches.png`` (the hardest pair of the first viewpoint sequence
per method, green = within 3 px).
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Sequence

import numpy as np
from tqdm import tqdm

from sgformer_hloc import argtypes as A
from sgformer_hloc import datasets, jobs, viz
from sgformer_hloc import evaluation as E
from sgformer_hloc import geometry as geo
from sgformer_hloc import io as hio
from sgformer_hloc import metrics as M
from sgformer_hloc.images import read_image, resize_to, resized_size

logger = logging.getLogger("sgformer_hloc.pipelines.hpatches")

JOB = "hpatches"
SHORT_SIDE = 480
THRESHOLDS = tuple(range(1, 11))
TABLE_THRESHOLDS = (1, 3, 5)
HOMOGRAPHY_RANSAC_PX = 3.0  # inlier threshold of the homography estimation (resized px)
# SGFormer paper, Table 2 (notes section 1.1): MMA @1/3/5 px; None = not published
PAPER_ROWS = {
    "SGFormer (paper)": {"overall": (0.65, 0.92, 0.95), "illumination": (0.76, 0.98, 0.98),
                         "viewpoint": (0.55, 0.86, 0.91)},
    "LoFTR (paper)": {"overall": (0.62, 0.91, 0.93), "illumination": None, "viewpoint": None},
}
SPLITS = ("overall", "illumination", "viewpoint")


# =============================================================================================
# Images
# =============================================================================================
def load_resized(path: Path, short_side: int, dfactor: int) -> tuple[np.ndarray, np.ndarray]:
    """Gray image resized by the protocol and its scale (w_orig / w_new, h_orig / h_new)."""
    image = read_image(path, grayscale=True)
    h, w = image.shape
    size = resized_size(w, h, short_side=short_side, dfactor=dfactor)
    return resize_to(image, size), np.array([w / size[0], h / size[1]])


# =============================================================================================
# Evaluation
# =============================================================================================
def evaluate_pairs(records: dict, homographies: dict, thresholds: Sequence[float]) -> dict:
    """Per pair accuracies and the split averages of one method."""
    per_pair, errors, corners = {}, {s: [] for s in SPLITS}, {s: [] for s in SPLITS}
    for pair, (arrays, extra) in tqdm(records.items(), desc="MMA", unit="pair", leave=False):
        H = geo.rescale_homography(homographies[pair], extra["scale0"], extra["scale1"])
        k0, k1 = arrays["keypoints0"], arrays["keypoints1"]
        err = M.homography_errors(k0, k1, H)
        # homography estimation (SuperPoint / LoFTR protocol): seeded RANSAC, mean corner error
        est = M.estimate_homography(k0, k1, ransac_thresh=HOMOGRAPHY_RANSAC_PX)
        corner = M.homography_corner_error(None if est is None else est[0], H, *extra["size0"])
        split = "illumination" if Path(pair[0]).parent.name.startswith("i_") else "viewpoint"
        for key in ("overall", split):
            errors[key].append(err)
            corners[key].append(corner)
        per_pair[f"{pair[0]} {pair[1]}"] = {"num_matches": int(len(err)), "corner_error": corner,
                                            "accuracy": M.matching_accuracy(err, thresholds).tolist()}
    mma = {s: (M.mean_matching_accuracy(errors[s], thresholds).tolist() if errors[s] else None) for s in SPLITS}
    h_acc = {s: ({f"{t:g}": a for t, a in M.homography_accuracy(corners[s], TABLE_THRESHOLDS).items()}
                 if corners[s] else None) for s in SPLITS}
    counts = {s: len(errors[s]) for s in SPLITS}
    n_matches = [len(e) for e in errors["overall"]]
    return {"mma": mma, "homography_accuracy": h_acc, "num_pairs": counts,
            "mean_matches": float(np.mean(n_matches)) if n_matches else 0.0, "per_pair": per_pair}


def table(results: dict, thresholds: Sequence[float], short_side: int) -> str:
    idx = [list(thresholds).index(t) for t in TABLE_THRESHOLDS]
    headers = ["Method"] + [f"{name} @{t}px" for name in ("Overall", "Illum.", "Viewp.") for t in TABLE_THRESHOLDS] \
        + ["matches/pair", "pairs (i/v)"]
    rows = []
    for label, res in results.items():
        cells = [label]
        for s in SPLITS:
            vals = res["mma"][s]
            cells += [E.fmt(vals[i] if vals else None, 2) for i in idx]
        cells += [f"{res['mean_matches']:.0f}", f"{res['num_pairs']['illumination']}/{res['num_pairs']['viewpoint']}"]
        rows.append(cells)
    for label, paper in PAPER_ROWS.items():
        cells = [label]
        for s in SPLITS:
            cells += [E.fmt(v, 2) for v in paper[s]] if paper[s] else ["-"] * len(TABLE_THRESHOLDS)
        rows.append(cells + ["-", "260/280"])
    title = (f"HPatches MMA (Table 2 layout; shorter side {short_side}, sides floored to the network multiple, "
             "thresholds in px of the resized images). Rows marked (paper) are the SGFormer paper's published "
             "numbers, not measured here.")
    h_headers = ["Method"] + [f"{name} @{t}px" for name in ("Overall", "Illum.", "Viewp.") for t in TABLE_THRESHOLDS]
    h_rows = [[label] + [E.fmt(res["homography_accuracy"][s][f"{t:g}"] if res["homography_accuracy"][s] else None, 2)
                         for s in SPLITS for t in TABLE_THRESHOLDS] for label, res in results.items()]
    h_title = (f"Homography estimation accuracy (fraction of pairs with mean corner error <= t px; "
               f"cv2 RANSAC {HOMOGRAPHY_RANSAC_PX:g} px, seeded).")
    return (title + "\n\n" + E.markdown_table(headers, rows) + "\n\n" + h_title + "\n\n"
            + E.markdown_table(h_headers, h_rows))


def _match_figure(runs: list, seqs: list[Path], short_side: int, path: Path) -> Path | None:
    views = [s for s in seqs if s.name.startswith("v_")] or seqs
    seq, last = views[0], datasets.HPATCHES_NUM_IMAGES
    pair = (f"{seq.name}/1.ppm", f"{seq.name}/{last}.ppm")
    H = datasets.read_homography(seq / f"H_1_{last}")
    panels = []
    for run in runs:
        arrays, extra = run.records[pair]
        im0, _ = load_resized(seq / "1.ppm", short_side, run.method.dfactor)
        im1, _ = load_resized(seq / f"{last}.ppm", short_side, run.method.dfactor)
        err = M.homography_errors(arrays["keypoints0"], arrays["keypoints1"],
                                  geo.rescale_homography(H, extra["scale0"], extra["scale1"]))
        ok = err <= 3
        share = ok.mean() if len(err) else 0.0
        title = f"{run.method.short_label} | {seq.name} 1-{last} | {len(err)} matches, {share:.0%} <= 3 px"
        panels.append([viz.plot_matches(im0, im1, arrays["keypoints0"], arrays["keypoints1"],
                                        colors=viz.correctness_colors(ok), title=title)])
    return viz.compose_figures(panels, path)


# =============================================================================================
# Job
# =============================================================================================
def main(dataset: str | Path, outputs: str | Path, methods: str | Sequence[str] = "sgformer,sift",
         short_side: int = SHORT_SIDE, thresholds: Sequence[float] = THRESHOLDS, keep_oversized: bool = False,
         match_threshold: float | None = None, cache_dir: str | Path | None = None, device: str | None = None,
         max_sequences: int | None = None) -> dict:
    """Evaluate the methods on an HPatches-format folder; returns the results dict (also written
    to ``outputs/results.json``) plus ``table`` (markdown) and ``runs`` (per-method cache counts)."""
    dataset, outputs = Path(dataset).resolve(), Path(outputs)
    thresholds = tuple(thresholds)
    for t in TABLE_THRESHOLDS:
        if t not in thresholds:
            raise ValueError(f"thresholds must include {TABLE_THRESHOLDS}")
    method_list = E.parse_methods(methods)
    seqs = datasets.find_sequences(dataset, keep_oversized)
    if max_sequences:
        seqs = seqs[:max_sequences]
    pairs, homographies = [], {}
    for seq in seqs:
        for k in range(2, datasets.HPATCHES_NUM_IMAGES + 1):
            pair = (f"{seq.name}/1.ppm", f"{seq.name}/{k}.ppm")
            pairs.append(pair)
            homographies[pair] = datasets.read_homography(seq / f"H_1_{k}")
    logger.info("HPatches: %d sequences (%d i_, %d v_), %d pairs, %d methods", len(seqs),
                sum(s.name.startswith("i_") for s in seqs), sum(s.name.startswith("v_") for s in seqs),
                len(pairs), len(method_list))
    cache_dir = Path(cache_dir) if cache_dir else outputs / "cache"

    runs, results, infos = [], {}, []
    for method in method_list:
        settings = {"short_side": short_side, "dfactor": method.dfactor,
                    "match_threshold": E.method_threshold(method, match_threshold), "dataset": str(dataset)}

        @functools.lru_cache(maxsize=2)  # image 1 of a sequence serves its 5 pairs
        def load(name, dfactor=method.dfactor):
            return load_resized(dataset / name, short_side, dfactor)

        def compute(matcher, pair, load=load):
            (im0, s0), (im1, s1) = load(pair[0]), load(pair[1])
            out = matcher.match(im0, im1)
            return ({k: np.asarray(out[k], np.float32) for k in ("keypoints0", "keypoints1", "scores")},
                    {"scale0": s0.tolist(), "scale1": s1.tolist(), "size0": [im0.shape[1], im0.shape[0]],
                     "size1": [im1.shape[1], im1.shape[0]]})

        run = E.run_method(method, pairs, JOB, settings, cache_dir, compute,
                           {"resize_max": None, "match_threshold": match_threshold, "device": device})
        runs.append(run)
        results[method.label] = evaluate_pairs(run.records, homographies, thresholds)
        infos.append(E.method_summary(run, short_side=short_side, dfactor=method.dfactor))

    outputs.mkdir(parents=True, exist_ok=True)
    md = table(results, thresholds, short_side)
    hio.write_text_atomic(outputs / "results.md", md + "\n")
    legend = E.legend_labels(method_list)
    viz.plot_mma(thresholds, {legend[lbl]: r["mma"]["overall"] for lbl, r in results.items()}, outputs / "mma.png",
                 title=f"HPatches MMA (overall, {len(pairs)} pairs)")
    split_figs = [viz.plot_mma(thresholds, {legend[lbl]: r["mma"][s] for lbl, r in results.items() if r["mma"][s]},
                               title=f"HPatches MMA ({s})") for s in SPLITS
                  if any(r["mma"][s] for r in results.values())]
    viz.compose_figures([split_figs], outputs / "mma_splits.png")
    figures = ["mma.png", "mma_splits.png"]
    if _match_figure(runs, seqs, short_side, outputs / "matches.png"):
        figures.append("matches.png")
    conf = {"dataset": str(dataset), "outputs": str(outputs), "short_side": short_side,
            "thresholds": list(thresholds), "keep_oversized": keep_oversized, "match_threshold": match_threshold,
            "max_sequences": max_sequences, "sequences": [s.name for s in seqs], "num_pairs": len(pairs),
            "resize": "shorter side -> short_side (never upscaled, rounded), sides floored to dfactor; "
                      "GT H' = S2^-1 H S1", "no_match_score": 0.0}
    path = E.write_results(outputs, JOB, conf, infos, results, paper=PAPER_ROWS, figures=figures)
    summary = ", ".join(f"{lbl} MMA@1/3/5 " + "/".join(f"{r['mma']['overall'][thresholds.index(t)]:.2f}"
                                                       for t in TABLE_THRESHOLDS) for lbl, r in results.items())
    logger.info("HPatches: %d methods x %d pairs (%d computed, %d cached): %s; wrote %s", len(runs), len(pairs),
                sum(r.computed for r in runs), sum(r.cached for r in runs), summary, path)
    return {"results": results, "table": md, "runs": E.cache_counts(runs), "results_path": path}


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.hpatches``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(
        JOB, __doc__, "Resizing: shorter side 480 (never upscaled), sides floored to 16 for sgformer, 8 for loftr "
                      "and sift; ground truth H' = S2^-1 H S1. Pairs without matches score 0.")
    parser.add_argument("--dataset", type=Path, required=True,
                        help="HPatches-sequences-release folder (i_*/ and v_*/ with 1..6.ppm and H_1_k)")
    jobs.add_evaluation_arguments(parser)
    parser.add_argument("--short-side", type=A.positive_int, default=SHORT_SIDE,
                        help=A.range_help(A.positive_int, "shorter image side (default: 480)"))
    parser.add_argument("--keep-oversized", action="store_true",
                        help="keep the 8 sequences D2-Net drops (> 1600x1200); default: skip them")
    parser.add_argument("--max-sequences", type=A.positive_int, default=None,
                        help=A.range_help(A.positive_int, "only the first N sequences (default: all)"))
    args = jobs.parse_job_args(parser, argv)
    out = jobs.run_cli(JOB, lambda: main(args.dataset, args.outputs, args.methods, args.short_side,
                                         keep_oversized=args.keep_oversized, match_threshold=args.match_threshold,
                                         cache_dir=args.cache, device=args.device, max_sequences=args.max_sequences),
                       jobs.EVALUATION_ERRORS)
    print(out["table"])
    return out


if __name__ == "__main__":
    cli()
