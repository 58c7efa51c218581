"""Attention-divergence indicators (the paper's Tables 3, 5, 7 and Figs. 1, 7, 8, 10).

::

    python -m pipelines.divergence --dataset hpatches-sequences-release --outputs out/div --methods sgformer,sift
    python -m pipelines.divergence --dataset data/megadepth/test --scene-info assets/megadepth_test_1500_scene_info \\
        --outputs out/div --methods sgformer,loftr:loftr_outdoor.ckpt
    python -m pipelines.divergence --pairs a.jpg b.jpg c.jpg d.jpg --outputs out/div

Per image of a pair, the confidence map is the per-pixel maximum over the other image of the
coarse dual-softmax confidence (before MNN and threshold), upsampled to image pixels; kornia
LoFTR's comes from its ``conf_matrix``; SIFT's is a stand-in built the same way from the
ratio-test margin of every keypoint (definitions and the reading of each equation in
:mod:`sgformer_hloc.divergence`). Indicators, in original-image pixels:

- HCR: fraction of pixels with confidence > T (``--hcr-threshold``, default 0.2);
- ea = pi * std_major * std_minor (px^2) of the PCA ellipse of the points with confidence > eps
  (``--eps``, default 0.01), confidence-weighted (``--unweighted`` counts points), centred on the
  weighted centroid of the pixels above 0.8 (``--centre-threshold``);
- 1Sig: weighted fraction of the points inside that 1-sigma ellipse; md2c: their weighted mean
  distance to the centre (px);
- "in overlap" (when the ground truth gives it: HPatches homographies, MegaDepth depth maps): the
  weighted fraction of the points that lie where the other image sees the same scene.

Inputs: ``--dataset`` an HPatches-format folder (pairs 1-k of each sequence) or a MegaDepth-format
data root (pairs of the scene_info files whose images exist; ``--scene-info`` as in the megadepth
job), or ``--pairs`` image paths (IMG0 IMG1 [IMG0 IMG1 ...]) or one pairs file (``name0 name1``
per line, names relative to ``--image-dir``, default the file's folder). At most ``--max-pairs``
(default 10) pairs. Images are resized to a longest side of ``--resize-max`` (832; never
upscaled) for the networks.

Writes ``results.json``, ``results.md`` (per pair and image, the methods side by side, then the
means) and ``heatmaps/pair_NN.png`` (per method: the map over each image with its 1-sigma ellipse
and centre, and the matches).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
from matplotlib.patches import Ellipse
from tqdm import tqdm

from sgformer_hloc import argtypes as A
from sgformer_hloc import datasets, jobs, viz
from sgformer_hloc import divergence as D
from sgformer_hloc import evaluation as E
from sgformer_hloc import geometry as geo
from sgformer_hloc import io as hio
from sgformer_hloc.errors import DatasetError
from sgformer_hloc.images import RESIZE_MAX_HELP, parse_resize_max, read_image, resize_to, resized_size
from sgformer_hloc.progress import progress

logger = logging.getLogger("sgformer_hloc.pipelines.divergence")

JOB = "divergence"
RESIZE_MAX = 832
MAX_PAIRS = 10
#: ``--eps``: a confidence above zero
CONFIDENCE = A.finite_float_in(0.0, 1.0, lo_open=True)
FIGURE_SIDE = 480
INDICATORS = (("hcr", "HCR", 3), ("ea", "ea (px²)", 0), ("one_sigma", "1Sig", 3), ("md2c", "md2c (px)", 1))


@dataclass
class DivPair:
    key: tuple[str, str]
    path0: Path
    path1: Path
    kind: str  # "hpatches" | "megadepth" | "images"
    H: np.ndarray | None = None  # image-0 -> image-1 homography (original pixels)
    megadepth: datasets.PairInfo | None = None


# =============================================================================================
# Inputs
# =============================================================================================
def collect_pairs(dataset: Path | None = None, pairs: Sequence[str] | None = None, scene_info: Path | None = None,
                  image_dir: Path | None = None, max_pairs: int | None = MAX_PAIRS) -> tuple[list[DivPair], str]:
    """The pairs to analyse and a description of the input."""
    if (dataset is None) == (not pairs):
        raise DatasetError("give either --dataset (HPatches- or MegaDepth-format folder) or --pairs")
    out: list[DivPair] = []
    if pairs:
        items = [str(p) for p in pairs]
        if len(items) == 1 and Path(items[0]).suffix.lower() == ".txt":
            pairs_file = Path(items[0])
            if not pairs_file.is_file():
                raise DatasetError(f"pairs file not found: {pairs_file}")
            base = Path(image_dir) if image_dir else pairs_file.parent
            names = hio.parse_pairs(pairs_file)
            for n0, n1 in names:
                out.append(DivPair((n0, n1), base / n0, base / n1, "images"))
            what = f"pairs file {pairs_file} ({len(names)} pairs)"
        else:
            if len(items) % 2:
                raise DatasetError(f"--pairs needs an even number of image paths (IMG0 IMG1 ...), got {len(items)}")
            for a, b in zip(items[::2], items[1::2]):
                out.append(DivPair((a, b), Path(a), Path(b), "images"))
            what = f"{len(out)} image pairs"
        missing = [str(p) for d in out for p in (d.path0, d.path1) if not p.is_file()]
        if missing:
            raise DatasetError(f"images not found: {', '.join(missing[:10])}"
                               + (f" (and {len(missing) - 10} more)" if len(missing) > 10 else ""))
    else:
        dataset = Path(dataset).resolve()
        if not dataset.is_dir():
            raise DatasetError(f"dataset folder not found: {dataset}")
        if datasets.is_hpatches(dataset) and scene_info is None:
            for seq in datasets.find_sequences(dataset):
                for k in range(2, datasets.HPATCHES_NUM_IMAGES + 1):
                    key = (f"{seq.name}/1.ppm", f"{seq.name}/{k}.ppm")
                    out.append(DivPair(key, dataset / key[0], dataset / key[1], "hpatches",
                                       H=datasets.read_homography(seq / f"H_1_{k}")))
            what = f"HPatches-format folder {dataset}"
        else:
            try:
                md_pairs, stats = datasets.read_megadepth_pairs(dataset, scene_info)
            except DatasetError as err:
                raise DatasetError(f"{dataset} is neither an HPatches-format folder (i_*/, v_*/ sequences) nor a "
                                   f"MegaDepth-format one: {err}") from None
            with_images = [p for p in md_pairs if p.has_images]
            if not with_images:
                raise DatasetError(f"none of the {stats['unique_pairs']} pairs listed under {dataset} has its "
                                   "images there (--dataset must be the data root of the scene_info image_paths)")
            for p in with_images:
                out.append(DivPair(p.key, p.path0, p.path1, "megadepth", megadepth=p))
            what = (f"MegaDepth-format data {dataset}: {stats['pairs_with_images']} of {stats['unique_pairs']} "
                    f"listed pairs have their images")
    if max_pairs:
        out = out[:max_pairs]
    return out, what


def overlap_masks(pair: DivPair, sizes: Sequence[tuple[int, int]], stride: int = 2) -> list[np.ndarray | None]:
    """Per image the pixels that the other image also sees (None when the ground truth lacks it):
    HPatches through H (inside the other image's frame), MegaDepth through depth, pose and the
    other depth (``geometry.warp_points_depth``, depth-consistent, on a ``stride`` grid)."""
    (w0, h0), (w1, h1) = sizes
    if pair.kind == "hpatches":
        masks = []
        for (w, h), (wo, ho), H in (((w0, h0), (w1, h1), pair.H), ((w1, h1), (w0, h0), np.linalg.inv(pair.H))):
            ys, xs = np.mgrid[0:h, 0:w]
            q = geo.warp_points_homography(np.stack([xs.ravel(), ys.ravel()], 1), H)
            inside = (q[:, 0] > -0.5) & (q[:, 0] < wo - 0.5) & (q[:, 1] > -0.5) & (q[:, 1] < ho - 0.5)
            masks.append(inside.reshape(h, w))
        return masks
    if pair.kind == "megadepth" and pair.megadepth.depth0 is not None and pair.megadepth.depth1 is not None:
        p = pair.megadepth
        depths = []
        for path in (p.depth0, p.depth1):
            with h5py.File(path, "r") as f:
                depths.append(np.asarray(f["depth"], np.float32))
        if depths[0].shape != (h0, w0) or depths[1].shape != (h1, w1):
            logger.debug("%s: depth and image sizes differ, no overlap mask", pair.key)
            return [None, None]
        masks = []
        for i, (T, K, Ko) in enumerate(((p.T_0to1, p.K0, p.K1), (geo.invert_pose(p.T_0to1), p.K1, p.K0))):
            h, w = depths[i].shape
            ys, xs = np.mgrid[0:h:stride, 0:w:stride]
            _, valid = geo.warp_points_depth(np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64), depths[i],
                                             K, Ko, T, depths[1 - i])
            grid = valid.reshape(xs.shape)
            masks.append(np.repeat(np.repeat(grid, stride, 0), stride, 1)[:h, :w])
        return masks
    return [None, None]


# =============================================================================================
# Analysis
# =============================================================================================
def analyse(arrays: dict, extra: dict, masks: Sequence[np.ndarray | None], settings: dict) -> dict:
    """Indicators of both images of one (method, pair) record."""
    out = {}
    for i in (0, 1):
        hm = D.heatmap_to_image(np.asarray(arrays[f"heatmap{i}"], np.float32), tuple(extra[f"size{i}"]))
        ind = D.divergence_indicators(hm, settings["hcr_threshold"], settings["centre_threshold"], settings["eps"],
                                      settings["weighted"]).as_dict()
        ind.pop("settings")
        ind["in_overlap"] = (D.mass_inside(hm, masks[i], settings["eps"], settings["weighted"])
                             if masks[i] is not None else None)
        out[f"image{i}"] = ind
    out["num_matches"] = int(len(arrays["scores"]))
    return out


def tables(per_pair: dict, labels: list[str], names: list[str]) -> str:
    has_overlap = any(v[f"image{i}"]["in_overlap"] is not None for lbl in labels for v in per_pair[lbl].values()
                      for i in (0, 1))
    cols = list(INDICATORS) + ([("in_overlap", "in overlap", 3)] if has_overlap else [])
    headers = ["Pair", "Image"] + [f"{lbl}: {title}" for lbl in labels for _, title, _ in cols]
    rows = []
    for n, name in enumerate(names):
        for i in (0, 1):
            cells = [f"{n}: {name}" if i == 0 else "", "A" if i == 0 else "B"]
            for lbl in labels:
                ind = per_pair[lbl][name][f"image{i}"]
                cells += [E.fmt(ind[key], digits) for key, _, digits in cols]
            rows.append(cells)
    means = []
    for lbl in labels:
        vals = {key: [per_pair[lbl][nm][f"image{i}"][key] for nm in names for i in (0, 1)] for key, *_ in cols}
        means.append({key: (float(np.nanmean([np.nan if x is None else x for x in v]))
                            if any(x is not None and np.isfinite(x) for x in v) else None) for key, v in vals.items()})
    rows.append(["mean", "A+B"] + [E.fmt(m[key], digits) for m in means for key, _, digits in cols])
    intro = ("Attention-divergence indicators (layout of the paper's Tables 3, 5, 7: the methods side by side; "
             "A = image 0, B = image 1). HCR: fraction of pixels above T; ea: area of the 1-sigma ellipse "
             "(px² of the original image); 1Sig: weighted fraction of the points inside it; md2c: weighted mean "
             "distance to the centre (px)" + ("; in overlap: weighted fraction of the points inside the region the "
                                                 "other image sees (ground truth)" if has_overlap else "") + ".")
    summary_headers = ["Method"] + [title for _, title, _ in cols] + ["pairs"]
    summary = [[lbl] + [E.fmt(m[key], digits) for key, _, digits in cols] + [str(len(names))]
               for lbl, m in zip(labels, means)]
    return (intro + "\n\n" + E.markdown_table(headers, rows) + "\n\nMeans over all images:\n\n"
            + E.markdown_table(summary_headers, summary))


def _heatmap_panel(image: np.ndarray, heatmap: np.ndarray, ind: dict, title: str):
    h, w = image.shape[:2]
    size = resized_size(w, h, FIGURE_SIDE)
    small = resize_to(image, size)
    s = np.array([w / size[0], h / size[1]])
    fig = viz.plot_heatmap(small, heatmap, title=title, vmin=0.0, vmax=1.0)
    ax = fig.axes[0]
    if ind["num_points"] > 0:
        cx, cy = (np.array(ind["centre"]) + 0.5) / s - 0.5
        sm = float(np.mean(s))
        ax.add_patch(Ellipse((cx, cy), 2 * ind["std_major"] / sm, 2 * ind["std_minor"] / sm, angle=ind["angle_deg"],
                             fill=False, edgecolor="white", linewidth=1.5))
        ax.plot([cx], [cy], marker="+", color="white", markersize=9, markeredgewidth=1.5)
        ax.set_xlim(-0.5, size[0] - 0.5)
        ax.set_ylim(size[1] - 0.5, -0.5)
    return fig


def _mean_ea(per_pair: dict) -> float:
    vals = [v[f"image{i}"]["ea"] for v in per_pair.values() for i in (0, 1)]
    return float(np.nanmean(vals)) if vals else float("nan")


def pair_figure(pair: DivPair, runs: list, analysis: dict, path: Path) -> Path:
    """Rows = methods; columns = map over image A, map over image B (ellipse, centre), matches."""
    images = [read_image(p, grayscale=False) for p in (pair.path0, pair.path1)]
    grid = []
    for run in runs:
        arrays, extra = run.records[pair.key]
        res = analysis[run.method.label]
        row = []
        for i in (0, 1):
            ind = res[f"image{i}"]
            hm = D.heatmap_to_image(np.asarray(arrays[f"heatmap{i}"], np.float32), tuple(extra[f"size{i}"]))
            title = (f"{run.method.short_label} {'AB'[i]}: HCR {ind['hcr']:.3f}, ea {ind['ea']:.0f}, "
                     f"1Sig {E.fmt(ind['one_sigma'], 2)}")
            row.append(_heatmap_panel(images[i], hm, ind, title))
        h, w = images[0].shape[:2]
        size0 = resized_size(w, h, FIGURE_SIDE)
        s0 = np.array([w / size0[0], h / size0[1]])
        h1, w1 = images[1].shape[:2]
        size1 = resized_size(w1, h1, FIGURE_SIDE)
        s1 = np.array([w1 / size1[0], h1 / size1[1]])
        k0 = (np.asarray(arrays["keypoints0"], np.float64) + 0.5) / s0 - 0.5
        k1 = (np.asarray(arrays["keypoints1"], np.float64) + 0.5) / s1 - 0.5
        row.append(viz.plot_matches(resize_to(images[0], size0), resize_to(images[1], size1), k0, k1,
                                    np.asarray(arrays["scores"]), title=f"{run.method.short_label}: {len(k0)} matches",
                                    max_matches=500))
        grid.append(row)
    return viz.compose_figures(grid, path)


# =============================================================================================
# Job
# =============================================================================================
def main(outputs: str | Path, methods: str | Sequence[str] = "sgformer,sift", dataset: str | Path | None = None,
         pairs: Sequence[str] | None = None, scene_info: str | Path | None = None, image_dir: str | Path | None = None,
         max_pairs: int | None = MAX_PAIRS, resize_max: int | None = RESIZE_MAX, match_threshold: float | None = None,
         hcr_threshold: float = D.HCR_THRESHOLD, centre_threshold: float = D.CENTRE_THRESHOLD, eps: float = D.EPS,
         weighted: bool = True, cache_dir: str | Path | None = None, device: str | None = None,
         figure_pairs: int = 3) -> dict:
    """Compute maps (cached per method and pair), indicators, tables and figures; returns the
    results dict plus ``table`` and ``runs``."""
    outputs = Path(outputs)
    method_list = E.parse_methods(methods)
    for m in method_list:
        if m.name not in ("sgformer", "loftr", "sift"):
            raise DatasetError(f"no confidence map defined for {m.spec}")
    div_pairs, what = collect_pairs(Path(dataset) if dataset else None, pairs,
                                    Path(scene_info) if scene_info else None,
                                    Path(image_dir) if image_dir else None, max_pairs)
    if not div_pairs:
        raise DatasetError(f"no pair to analyse in {what}")
    logger.info("Divergence: %s; analysing %d pairs with %d methods", what, len(div_pairs), len(method_list))
    by_key = {p.key: p for p in div_pairs}
    cache_dir = Path(cache_dir) if cache_dir else outputs / "cache"
    settings_ind = {"hcr_threshold": hcr_threshold, "centre_threshold": centre_threshold, "eps": eps,
                    "weighted": weighted}

    # cache keys: the resolved image paths, so one cache never mixes two inputs with equal names
    keys = [p.key for p in div_pairs]
    cache_key = {p.key: (str(p.path0.resolve()), str(p.path1.resolve())) for p in div_pairs}
    from_cache_key = {v: k for k, v in cache_key.items()}

    def compute(matcher, ck):
        p = by_key[from_cache_key[ck]]
        im0, im1 = read_image(p.path0), read_image(p.path1)
        out = D.confidence_maps(matcher, im0, im1)
        arrays = {k: np.asarray(out[k], np.float32) for k in ("keypoints0", "keypoints1", "scores")}
        arrays.update({f"heatmap{i}": np.asarray(out[f"heatmap{i}"], np.float16) for i in (0, 1)})
        return arrays, {"size0": [im0.shape[1], im0.shape[0]], "size1": [im1.shape[1], im1.shape[0]]}

    runs, infos = [], []
    for method in method_list:
        settings = {"resize_max": resize_max, "match_threshold": E.method_threshold(method, match_threshold)}
        run = E.run_method(method, [cache_key[k] for k in keys], JOB, settings, cache_dir, compute,
                           {"resize_max": resize_max, "match_threshold": match_threshold, "device": device})
        run.records = {k: run.records[cache_key[k]] for k in keys}
        runs.append(run)
        infos.append(E.method_summary(run, resize_max=resize_max))

    names = [f"{k[0]} {k[1]}" for k in keys]
    per_pair = {r.method.label: {} for r in runs}
    for pair, name in progress(list(zip(div_pairs, names)), desc="indicators", unit="pair"):
        _, extra = runs[0].records[pair.key]
        masks = overlap_masks(pair, [tuple(extra["size0"]), tuple(extra["size1"])])
        for run in runs:
            arrays, extra = run.records[pair.key]
            per_pair[run.method.label][name] = analyse(arrays, extra, masks, settings_ind)

    outputs.mkdir(parents=True, exist_ok=True)
    labels = [r.method.label for r in runs]
    md = tables(per_pair, labels, names)
    hio.write_text_atomic(outputs / "results.md", md + "\n")
    figures = []
    for n, pair in enumerate(tqdm(div_pairs[:figure_pairs], desc="figures", unit="pair")):
        path = pair_figure(pair, runs, {lbl: per_pair[lbl][names[n]] for lbl in labels},
                           outputs / "heatmaps" / f"pair_{n:02d}.png")
        figures.append(str(path.relative_to(outputs)))
    conf = {"input": what, "dataset": str(dataset) if dataset else None, "pairs": list(pairs) if pairs else None,
            "scene_info": str(scene_info) if scene_info else None, "max_pairs": max_pairs, "resize_max": resize_max,
            "match_threshold": match_threshold, **settings_ind,
            "map": "per pixel max over the other image of the coarse dual-softmax confidence (before MNN and "
                   "threshold), coarse grid upsampled bilinearly x8 then to original pixels; sift: ratio-test "
                   "margin 1 - d1/d2 of every keypoint, per-8px-cell max, same upsampling",
            "reading": "points = pixels with c > eps weighted by c; centre = c-weighted centroid of pixels with "
                       "c > centre_threshold (fallback: of all points); PCA = weighted covariance about the points' "
                       "mean + I/12; ea = pi*std_major*std_minor; 1Sig = weighted fraction with Mahalanobis "
                       "distance <= 1 from the centre; md2c = weighted mean distance to the centre",
            "units": {"ea": "px^2 (original image)", "md2c": "px (original image)"}}
    results = {lbl: {"per_pair": per_pair[lbl]} for lbl in labels}
    path = E.write_results(outputs, JOB, conf, infos, results, pair_names=names, figures=figures)
    logger.info("Divergence: %d methods x %d pairs (%d computed, %d cached); mean ea %s; wrote %s", len(runs),
                len(keys), sum(r.computed for r in runs), sum(r.cached for r in runs),
                ", ".join(f"{lbl} {_mean_ea(per_pair[lbl]):.0f} px²" for lbl in labels), path)
    return {"results": results, "table": md, "results_path": path, "figures": figures,
            "runs": E.cache_counts(runs)}


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.divergence``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(
        JOB, __doc__, "Definitions: see sgformer_hloc/divergence.py. Defaults: T = 0.2, centre threshold 0.8, "
                      "eps = 0.01, confidence-weighted points, longest side 832, at most 10 pairs.")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", type=Path, help="HPatches-format folder or MegaDepth-format data root")
    src.add_argument("--pairs", nargs="+", help="IMG0 IMG1 [IMG0 IMG1 ...], or one pairs file (name0 name1 per line)")
    parser.add_argument("--scene-info", type=Path, default=None, help="MegaDepth index (as in the megadepth job)")
    parser.add_argument("--image-dir", type=Path, default=None,
                        help="folder the names of a pairs file are relative to (default: the file's folder)")
    jobs.add_evaluation_arguments(parser)
    parser.add_argument("--max-pairs", type=A.nonnegative_int, default=MAX_PAIRS,
                        help=A.range_help(A.nonnegative_int, "analyse at most N pairs (default: 10; 0 = all)"))
    parser.add_argument("--resize-max", type=parse_resize_max, default=RESIZE_MAX,
                        help=f"given to the networks: {RESIZE_MAX_HELP} (default: {RESIZE_MAX})")
    parser.add_argument("--hcr-threshold", type=A.unit_interval, default=D.HCR_THRESHOLD,
                        help=A.range_help(A.unit_interval, "T of HCR (default: 0.2)"))
    parser.add_argument("--centre-threshold", type=A.unit_interval, default=D.CENTRE_THRESHOLD,
                        help=A.range_help(A.unit_interval, "pixels above it define the ellipse centre (default: 0.8)"))
    parser.add_argument("--eps", type=CONFIDENCE, default=D.EPS,
                        help=A.range_help(CONFIDENCE, "'non-zero' confidence for the PCA points (0.01)"))
    parser.add_argument("--unweighted", action="store_true", help="count points instead of weighting by confidence")
    parser.add_argument("--figure-pairs", type=A.nonnegative_int, default=3,
                        help=A.range_help(A.nonnegative_int, "pairs drawn under heatmaps/ (default: 3)"))
    args = jobs.parse_job_args(parser, argv)
    out = jobs.run_cli(JOB, lambda: main(args.outputs, args.methods, args.dataset, args.pairs, args.scene_info,
                                         args.image_dir, args.max_pairs or None, args.resize_max, args.match_threshold,
                                         args.hcr_threshold, args.centre_threshold, args.eps, not args.unweighted,
                                         args.cache, args.device, args.figure_pairs),
                       jobs.EVALUATION_ERRORS)
    print(out["table"])
    return out


if __name__ == "__main__":
    cli()
