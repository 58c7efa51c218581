"""Relative pose of matched pairs, LoFTR's protocol (``notes/loftr-protocols.md`` section 6),
shared by the MegaDepth and posed-scene jobs: :func:`evaluate_pair` (pose, epipolar precision and
MRE of one pair), :func:`aggregate` (AUC@5/10/20 and the rest over pairs) and
:func:`evaluate_methods` (match every pair with every method through the per-method cache of
:mod:`sgformer_hloc.evaluation`, then evaluate).

Keypoints arrive in the hloc frame and get :attr:`sgformer_hloc.datasets.PairInfo.keypoint_offset`
(+0.5 for MegaDepth's COLMAP intrinsics, 0 for the posed scenes' OpenCV intrinsics).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from . import datasets
from . import evaluation as E
from . import metrics as M
from .images import read_image
from .progress import progress

RANSAC_THRESH = 0.5
RANSAC_CONF = 0.99999
AUC_THRESHOLDS = (5.0, 10.0, 20.0)


def evaluate_pair(arrays: dict, pair: datasets.PairInfo, ransac_thresh: float = RANSAC_THRESH,
                  ransac_conf: float = RANSAC_CONF) -> dict:
    k0 = np.asarray(arrays["keypoints0"], np.float64) + pair.keypoint_offset
    k1 = np.asarray(arrays["keypoints1"], np.float64) + pair.keypoint_offset
    epi = M.epipolar_errors(k0, k1, pair.T_0to1, pair.K0, pair.K1) if len(k0) else np.zeros(0)
    ret = M.estimate_pose(k0, k1, pair.K0, pair.K1, ransac_thresh, ransac_conf)
    if ret is None:
        t_err = R_err = float("inf")
        inliers = 0
    else:
        t_err, R_err = M.relative_pose_error(pair.T_0to1, ret[0], ret[1])
        inliers = int(ret[2].sum())
    return {"R_err": R_err, "t_err": t_err, "pose_error": max(R_err, t_err), "num_matches": int(len(k0)),
            "num_inliers": inliers, "precision": float(np.mean(epi < M.EPIPOLAR_THRESHOLD)) if len(epi) else 0.0,
            "mre": float(np.mean(epi)) if len(epi) else float("nan"), "epi_errs": epi}


def aggregate(per_pair: dict) -> dict:
    errors = [r["pose_error"] for r in per_pair.values()]
    auc = M.pose_auc(errors, AUC_THRESHOLDS)
    mres = np.array([r["mre"] for r in per_pair.values() if r["num_matches"] > 0])
    return {"auc": {f"{t:g}": 100.0 * auc[t] for t in AUC_THRESHOLDS},
            "acc": M.epipolar_precision([r["epi_errs"] for r in per_pair.values()]),
            "mre": float(mres.mean()) if len(mres) else float("nan"),
            "var": float(mres.var()) if len(mres) else float("nan"),
            "num_pairs": len(per_pair),
            "pairs_without_matches": int(sum(r["num_matches"] == 0 for r in per_pair.values())),
            "pose_failures": int(sum(not np.isfinite(e) for e in errors)),
            "mean_matches": float(np.mean([r["num_matches"] for r in per_pair.values()])) if per_pair else 0.0}


def evaluate_methods(method_list: Sequence[E.Method], pairs: Sequence[datasets.PairInfo], job: str, dataset_id: str,
                     cache_dir: Path, resize_max: int, match_threshold: float | None = None,
                     ransac_thresh: float = RANSAC_THRESH, device: str | None = None
                     ) -> tuple[list[E.MethodRun], dict, dict, list[dict]]:
    """Match every pair with every method (through the per-method cache) and evaluate the poses.

    Returns ``(runs, evaluations, results, infos)``: the cache runs, ``{label: {key: per-pair
    evaluation}}``, ``{label: aggregate + per_pair}`` and the methods' results.json blocks.
    """
    by_key = {p.key: p for p in pairs}

    def compute(matcher, key):
        p = by_key[key]
        out = matcher.match(read_image(p.path0), read_image(p.path1))
        return {k: np.asarray(out[k], np.float32) for k in ("keypoints0", "keypoints1", "scores")}, {}

    runs, results, infos, evaluations = [], {}, [], {}
    for method in method_list:
        settings = {"resize_max": resize_max, "match_threshold": E.method_threshold(method, match_threshold),
                    "dataset": dataset_id}
        run = E.run_method(method, list(by_key), job, settings, cache_dir, compute,
                           {"resize_max": resize_max, "match_threshold": match_threshold, "device": device})
        runs.append(run)
        ev = {key: evaluate_pair(arrays, by_key[key], ransac_thresh)
              for key, (arrays, _) in progress(run.records.items(), desc=f"pose {method.label}", unit="pair",
                                               total=len(run.records))}
        evaluations[method.label] = ev
        res = aggregate(ev)
        res["per_pair"] = {f"{k[0]} {k[1]}": {kk: v for kk, v in r.items() if kk != "epi_errs"} for k, r in ev.items()}
        results[method.label] = res
        infos.append(E.method_summary(run, resize_max=resize_max))
    return runs, evaluations, results, infos
