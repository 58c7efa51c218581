"""Relative pose on real posed scenes: per-scene and pooled pose AUC with bootstrap intervals, and
the paired difference of every method against a reference method.

::

    python -m pipelines.posed --dataset ../shared/data/posed runs/validation --outputs out/posed \\
        --methods sgformer,sift,aliked_lg

Data: posed scenes (``sgformer_hloc.datasets``: ``images/``, ``cameras.txt`` with pinhole
intrinsics and world-to-camera poses in the OpenCV pixel frame, ``pairs.txt``); each ``--dataset``
is one scene or a folder of scenes, several are pooled (scene folder names must differ).
``python -m pipelines.build_posed`` makes a scene from a folder of photos of one place.

Protocol: as ``pipelines.megadepth`` (LoFTR's, :mod:`sgformer_hloc.relpose`): every method sees images whose longest side is
``--resize-max`` (640 by default, never upscaled; matches mapped back to the stored image),
essential matrix by RANSAC at 0.5 px / mean focal, pair error ``max(R error, t error)`` in
degrees (inf on failure), AUC@5/10/20 in percent. Intervals: 95 % percentile bootstrap over the
pairs (``--replicates``, seeded by ``--seed``; a pooled set is resampled within each scene, so it
keeps its composition). Paired difference: ``AUC@10(method) - AUC@10(reference)`` with the
paired bootstrap interval (both methods see the same resampled pairs).

Writes ``results.json`` (per method: pooled and per-scene AUC with intervals, per pair errors),
``results.md`` (the three tables) and ``pose_error_curve.png`` (pooled).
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
from sgformer_hloc.relpose import AUC_THRESHOLDS, RANSAC_THRESH, evaluate_methods

logger = logging.getLogger("sgformer_hloc.pipelines.posed")

JOB = "posed"
RESIZE_MAX = 640
REPLICATES = 2000
LEVEL = 0.95


def read_pairs(roots: Sequence[str | Path]) -> tuple[list[datasets.PairInfo], dict]:
    """The pairs of every posed scene under ``roots``, pooled; missing images raise."""
    pairs, scenes, folders = [], {}, []
    for root in roots:
        found, stats = datasets.read_posed_pairs(root)
        clash = sorted(set(stats["scenes"]) & set(scenes))
        if clash:
            raise DatasetError(f"posed scenes with the same folder name under two roots: {', '.join(clash)}")
        missing = [p for p in found if not p.has_images]
        if missing:
            name = missing[0].key[0] if missing[0].path0 is None else missing[0].key[1]
            raise DatasetError(f"{root}: {len(missing)} pair(s) name images that do not exist (e.g. {name})")
        pairs += found
        scenes.update(stats["scenes"])
        folders += stats["roots"]
    if not pairs:
        raise DatasetError(f"no pairs in the posed scenes {', '.join(map(str, roots))}")
    return pairs, {"scenes": scenes, "scene_folders": folders, "pairs": len(pairs)}


def summarize(errors: np.ndarray, strata: np.ndarray | None, replicates: int, seed: int) -> dict:
    """AUC@5/10/20 in percent with their bootstrap intervals."""
    auc = M.pose_auc(errors, AUC_THRESHOLDS)
    ci = M.bootstrap_pose_auc(errors, AUC_THRESHOLDS, replicates, LEVEL, seed, strata)
    return {"auc": {f"{t:g}": 100 * auc[t] for t in AUC_THRESHOLDS},
            "ci": {f"{t:g}": [100 * v for v in ci[t]] for t in AUC_THRESHOLDS}, "num_pairs": int(len(errors))}


def _cell(s: dict, t: str) -> str:
    lo, hi = s["ci"][t]
    return f"{s['auc'][t]:.1f} [{lo:.1f}, {hi:.1f}]"


def tables(results: dict, differences: dict, reference: str, scenes: dict, resize_max: int) -> str:
    scene_names = list(scenes)
    head = (f"Relative pose on {sum(scenes.values())} real pairs of {len(scenes)} posed scenes (longest side "
            f"{resize_max}; LoFTR protocol; AUC of max(R, t) error in %, [95 % bootstrap interval over pairs]).")
    per_scene = E.markdown_table(
        ["Method"] + [f"{s} ({scenes[s]}) AUC@5/10/20" for s in scene_names],
        [[lbl] + ["/".join(f"{r['scenes'][s]['auc'][f'{t:g}']:.1f}" for t in AUC_THRESHOLDS) for s in scene_names]
         for lbl, r in results.items()])
    pooled = E.markdown_table(
        ["Method", "AUC@5", "AUC@10", "AUC@20", "matches/pair", "pose failures"],
        [[lbl] + [_cell(r["pooled"], f"{t:g}") for t in AUC_THRESHOLDS]
         + [f"{r['mean_matches']:.0f}", str(r["pose_failures"])] for lbl, r in results.items()])
    diff = E.markdown_table(
        ["Method", f"AUC@10 - {reference}", "95 % interval", "decided"] + [f"{s}" for s in scene_names],
        [[lbl, f"{d['pooled'][0]:+.1f}", f"[{d['pooled'][1]:+.1f}, {d['pooled'][2]:+.1f}]",
          "better" if d["pooled"][1] > 0 else "worse" if d["pooled"][2] < 0 else "no"]
         + [f"{d['scenes'][s]:+.1f}" for s in scene_names] for lbl, d in differences.items()])
    return (f"{head}\n\nPer scene:\n\n{per_scene}\n\nPooled (bootstrap within scenes):\n\n{pooled}\n\n"
            f"Paired difference of AUC@10 against {reference} (pooled interval; per-scene differences "
            f"without intervals):\n\n{diff}")


def main(dataset: str | Path | Sequence[str | Path], outputs: str | Path,
         methods: str | Sequence[str] = "sgformer,sift", reference: str | None = None,
         resize_max: int = RESIZE_MAX, match_threshold: float | None = None, ransac_thresh: float = RANSAC_THRESH,
         replicates: int = REPLICATES, seed: int = 0, cache_dir: str | Path | None = None,
         device: str | None = None) -> dict:
    """Evaluate the methods on posed scenes; returns the results dict (also ``results.json``) plus
    ``table`` and ``runs`` (per-method cache counts). ``reference`` (default: the first method) is
    the method the paired differences are taken against."""
    roots = [Path(d).resolve() for d in ([dataset] if isinstance(dataset, (str, Path)) else dataset)]
    outputs = Path(outputs)
    method_list = E.parse_methods(methods)
    labels = [m.label for m in method_list]
    reference = reference or labels[0]
    if reference not in labels:
        raise DatasetError(f"--reference {reference!r} is not one of the methods ({', '.join(labels)})")
    pairs, stats = read_pairs(roots)
    logger.info("Posed scenes: %d pairs over %d scenes (%s); %d methods", len(pairs), len(stats["scenes"]),
                ", ".join(f"{s} {n}" for s, n in stats["scenes"].items()), len(method_list))
    cache_dir = Path(cache_dir) if cache_dir else outputs / "cache"
    runs, evaluations, results, infos = evaluate_methods(method_list, pairs, JOB, ";".join(map(str, roots)), cache_dir,
                                                         resize_max, match_threshold, ransac_thresh, device)
    strata = np.array([p.scene for p in pairs])
    errors = {lbl: np.array([ev[p.key]["pose_error"] for p in pairs]) for lbl, ev in evaluations.items()}
    for lbl, res in results.items():
        res["pooled"] = summarize(errors[lbl], strata, replicates, seed)
        res["scenes"] = {s: summarize(errors[lbl][strata == s], None, replicates, seed) for s in stats["scenes"]}
    differences = {}
    for lbl in labels:
        if lbl == reference:
            continue
        d = M.paired_auc_difference(errors[lbl], errors[reference], 10.0, replicates, LEVEL, seed, strata)
        differences[lbl] = {"pooled": [100 * v for v in d],
                            "scenes": {s: results[lbl]["scenes"][s]["auc"]["10"] - results[reference]["scenes"][s]["auc"]["10"]
                                       for s in stats["scenes"]}}
    outputs.mkdir(parents=True, exist_ok=True)
    md = tables(results, differences, reference, stats["scenes"], resize_max)
    hio.write_text_atomic(outputs / "results.md", md + "\n")
    legend = E.legend_labels(method_list)
    viz.plot_cumulative_errors({legend[lbl]: list(e) for lbl, e in errors.items()}, outputs / "pose_error_curve.png",
                               max_error=max(AUC_THRESHOLDS),
                               title=f"Posed scenes: pose error ({len(pairs)} pairs, {len(stats['scenes'])} scenes)")
    conf = {"datasets": [str(r) for r in roots], "outputs": str(outputs), "resize_max": resize_max,
            "match_threshold": match_threshold, "ransac_thresh_px": ransac_thresh, "replicates": replicates,
            "level": LEVEL, "seed": seed, "reference": reference, "keypoint_frame": "hloc = OpenCV frame of K"}
    path = E.write_results(outputs, JOB, conf, infos, results, dataset_stats=stats, differences=differences,
                           figures=["pose_error_curve.png"])
    logger.info("Posed: %s; wrote %s", ", ".join(
        f"{lbl} pooled AUC@10 {r['pooled']['auc']['10']:.1f}" for lbl, r in results.items()), path)
    return {"results": results, "differences": differences, "table": md, "stats": stats, "results_path": path,
            "runs": E.cache_counts(runs)}


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.posed``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(
        JOB, __doc__, "Longest side 640 (never upscaled). Pose by LoFTR's protocol (RANSAC 0.5 px / mean focal, "
                      "conf 0.99999); AUC@5/10/20 of max(R, t) error with 95 % bootstrap intervals over pairs "
                      "(2000 replicates, seed 0); paired AUC@10 differences against the reference method.")
    parser.add_argument("--dataset", type=Path, nargs="+", required=True,
                        help="posed scene folders, or folders of them (pooled)")
    jobs.add_evaluation_arguments(parser)
    parser.add_argument("--reference", default=None,
                        help="the method that the paired differences are against (default: the first of --methods)")
    jobs.add_pose_arguments(parser, RESIZE_MAX)
    parser.add_argument("--replicates", type=A.positive_int, default=REPLICATES,
                        help=A.range_help(A.positive_int, "bootstrap replicates (default: 2000)"))
    parser.add_argument("--seed", type=int, default=0, help="bootstrap seed (default: 0)")
    args = jobs.parse_job_args(parser, argv)
    out = jobs.run_cli(JOB, lambda: main(args.dataset, args.outputs, args.methods, args.reference, args.resize_max,
                                         args.match_threshold, args.ransac_thresh, args.replicates, args.seed,
                                         args.cache, args.device),
                       jobs.EVALUATION_ERRORS)
    print(out["table"])
    return out


if __name__ == "__main__":
    cli()
