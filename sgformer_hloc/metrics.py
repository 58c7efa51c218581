"""Evaluation metrics: HPatches MMA and homography accuracy, MegaDepth relative pose (LoFTR
protocol), epipolar precision, and localization recall.

All RANSAC calls seed OpenCV's global RNG (``cv2.setRNGSeed``) first, so repeated runs give the
same numbers. Keypoints are (N, 2) arrays of (x, y) pixels; pose matrices are 4x4 world-to-camera
(or relative ``T_0to1``), see :mod:`sgformer_hloc.geometry`.

Typical use::

    errs = homography_errors(kpts0, kpts1, H_gt)                 # per match, pixels
    mma = mean_matching_accuracy([errs, ...], thresholds)         # per-pair mean, averaged
    ret = estimate_pose(kpts0, kpts1, K0, K1)                     # LoFTR: 0.5 px / mean focal
    err = pose_error(T_0to1, *ret[:2]) if ret else np.inf         # max(R error, t error), degrees
    aucs = pose_auc(errors, (5, 10, 20))
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import cv2
import numpy as np

from . import geometry as geo

logger = logging.getLogger(__name__)

MMA_THRESHOLDS = tuple(range(1, 11))
POSE_AUC_THRESHOLDS = (5.0, 10.0, 20.0)
HOMOGRAPHY_THRESHOLDS = (1.0, 3.0, 5.0)
EPIPOLAR_THRESHOLD = 5e-4
AACHEN_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))

_trapezoid = getattr(np, "trapezoid", None) or getattr(np, "trapz")


# =============================================================================================
# HPatches: mean matching accuracy, homography estimation
# =============================================================================================
def homography_errors(kpts0: np.ndarray, kpts1: np.ndarray, H_0to1: np.ndarray) -> np.ndarray:
    r"""Reprojection error of matches under a ground-truth homography.

    Args:
        kpts0: (N, 2) keypoints in image 0.
        kpts1: (N, 2) matched keypoints in image 1.
        H_0to1: (3, 3) homography mapping image-0 pixels to image-1 pixels.

    Returns:
        (N,) float64 distances :math:`\|p_1 - H(p_0)\|_2` in pixels.
    """
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    return np.linalg.norm(geo.warp_points_homography(kpts0, H_0to1) - kpts1, axis=1)


def matching_accuracy(errors: np.ndarray, thresholds: Sequence[float] = MMA_THRESHOLDS) -> np.ndarray:
    r"""Matching accuracy of one pair: the fraction of matches with error ``<= t`` for each threshold.

    Args:
        errors: (N,) match errors in pixels (``inf``/``nan`` count as wrong).
        thresholds: (T,) pixel thresholds.

    Returns:
        (T,) accuracies; all zeros for a pair without matches (D2-Net / immatch protocol).
    """
    errors = np.asarray(errors, np.float64).ravel()
    thresholds = np.asarray(thresholds, np.float64)
    if errors.size == 0:
        return np.zeros(len(thresholds))
    errors = np.where(np.isnan(errors), np.inf, errors)
    return (errors[None, :] <= thresholds[:, None]).mean(axis=1)


def mean_matching_accuracy(errors_per_pair: Iterable[np.ndarray],
                           thresholds: Sequence[float] = MMA_THRESHOLDS) -> np.ndarray:
    r"""MMA: per-pair :func:`matching_accuracy`, averaged over pairs (not pooled over matches).

    Args:
        errors_per_pair: one (N_i,) error array per pair (empty arrays score 0).
        thresholds: (T,) pixel thresholds.

    Returns:
        (T,) mean matching accuracy; zeros if there is no pair.
    """
    accs = [matching_accuracy(e, thresholds) for e in errors_per_pair]
    return np.mean(accs, axis=0) if accs else np.zeros(len(thresholds))


def estimate_homography(kpts0: np.ndarray, kpts1: np.ndarray, ransac_thresh: float = 3.0,
                        confidence: float = 0.995, max_iters: int = 2000, seed: int = 0
                        ) -> tuple[np.ndarray, np.ndarray] | None:
    r"""Robust homography with ``cv2.findHomography(RANSAC)``, seeded by ``cv2.setRNGSeed(seed)``.

    Args:
        kpts0, kpts1: (N, 2) matched keypoints.
        ransac_thresh: inlier threshold in pixels.

    Returns:
        ``(H_0to1 (3, 3), inlier mask (N,) bool)`` or ``None`` with fewer than 4 matches or on failure.
    """
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(kpts0) < 4:
        return None
    cv2.setRNGSeed(seed)
    H, mask = cv2.findHomography(kpts0, kpts1, cv2.RANSAC, ransac_thresh, maxIters=max_iters,
                                 confidence=confidence)
    if H is None:
        return None
    return H, mask.ravel() > 0


def homography_corner_error(H_est: np.ndarray | None, H_gt: np.ndarray, width: int, height: int) -> float:
    r"""Mean distance between the image-0 corners warped by the estimated and the true homography.

    Corners are ``(0, 0), (w - 1, 0), (w - 1, h - 1), (0, h - 1)`` (SuperPoint / LoFTR protocol).

    Args:
        H_est: estimated (3, 3) homography, or ``None`` (failure -> ``inf``).
        H_gt: ground-truth (3, 3) homography.
        width, height: size of image 0.

    Returns:
        mean corner error in pixels.
    """
    if H_est is None:
        return float("inf")
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)
    d = np.linalg.norm(geo.warp_points_homography(corners, H_est) - geo.warp_points_homography(corners, H_gt), axis=1)
    return float(np.mean(d)) if np.all(np.isfinite(d)) else float("inf")


def homography_accuracy(corner_errors: Iterable[float], thresholds: Sequence[float] = HOMOGRAPHY_THRESHOLDS
                        ) -> dict[float, float]:
    r"""Fraction of pairs whose mean corner error is ``<= t`` for each threshold ``t`` (pixels)."""
    errors = np.asarray(list(corner_errors), np.float64)
    return {float(t): float(np.mean(errors <= t)) if errors.size else 0.0 for t in thresholds}


# =============================================================================================
# Relative pose (LoFTR protocol)
# =============================================================================================
def estimate_pose(kpts0: np.ndarray, kpts1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
                  thresh: float = 0.5, conf: float = 0.99999, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    r"""Relative pose from matches, as LoFTR's ``estimate_pose``.

    Keypoints are normalised with the intrinsics, ``cv2.findEssentialMat`` runs RANSAC with
    threshold ``thresh / mean(K0[0,0], K1[1,1], K0[0,0], K1[1,1])`` (LoFTR's expression) and
    probability ``conf``; every 3x3 candidate of the returned stack goes through
    ``cv2.recoverPose`` and the one with most cheirality inliers wins. (Each candidate gets a fresh
    copy of the RANSAC mask; LoFTR lets OpenCV overwrite one mask in place between candidates.)

    Args:
        kpts0, kpts1: (N, 2) matched keypoints in pixels.
        K0, K1: (3, 3) intrinsics.
        thresh: RANSAC threshold in pixels.
        conf: RANSAC confidence.
        seed: seed of ``cv2.setRNGSeed``.

    Returns:
        ``(R (3, 3), t (3,) unit, inliers (N,) bool)`` or ``None`` with fewer than 5 matches or on
        failure (OpenCV's solver raising on degenerate matches included).
    """
    kpts0 = np.asarray(kpts0, np.float64).reshape(-1, 2)
    kpts1 = np.asarray(kpts1, np.float64).reshape(-1, 2)
    if len(kpts0) < 5:
        return None
    f_mean = np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    norm_thresh = thresh / f_mean
    n0, n1 = geo.normalize_keypoints(kpts0, K0), geo.normalize_keypoints(kpts1, K1)
    cv2.setRNGSeed(seed)
    try:
        E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), threshold=norm_thresh, prob=conf, method=cv2.RANSAC)
    except cv2.error as err:  # degenerate samples (e.g. repeated points) fail the five-point solver
        logger.debug("findEssentialMat failed on %d matches: %s", len(kpts0), err)
        return None
    if E is None or mask is None:
        return None
    best, best_count = None, 0
    for candidate in np.split(E, len(E) // 3):
        m = mask.copy()
        count, R, t, m = cv2.recoverPose(candidate, n0, n1, np.eye(3), 1e9, mask=m)
        if count > best_count:
            best_count, best = count, (R, t[:, 0], m.ravel() > 0)
    return best


def relative_pose_error(T_0to1: np.ndarray, R: np.ndarray, t: np.ndarray,
                        ignore_gt_t_thr: float = 0.0) -> tuple[float, float]:
    r"""Angular errors of an estimated relative pose (LoFTR's ``relative_pose_error``).

    The translation error is the angle between ``t`` and the true translation, folded to
    ``min(e, 180 - e)`` because an essential matrix fixes t only up to sign; it is 0 when the true
    translation is shorter than ``ignore_gt_t_thr``. The rotation error is
    :math:`\arccos((\mathrm{tr}(R^T R_{gt}) - 1) / 2)`.

    Args:
        T_0to1: (4, 4) true relative pose.
        R: (3, 3) estimated rotation. t: (3,) estimated translation (any scale).

    Returns:
        ``(t_err, R_err)`` in degrees.
    """
    t_gt = T_0to1[:3, 3]
    t_err = geo.angle_between(t, t_gt)
    t_err = min(t_err, 180.0 - t_err) if np.isfinite(t_err) else 180.0
    if np.linalg.norm(t_gt) < ignore_gt_t_thr:
        t_err = 0.0
    return float(t_err), geo.rotation_error(R, T_0to1[:3, :3])


def pose_error(T_0to1: np.ndarray, R: np.ndarray | None, t: np.ndarray | None) -> float:
    r"""Pose error of a pair, ``max(t_err, R_err)`` in degrees (``inf`` if the estimate failed)."""
    if R is None or t is None:
        return float("inf")
    return max(relative_pose_error(T_0to1, R, t))


def pose_auc(errors: Iterable[float], thresholds: Sequence[float] = POSE_AUC_THRESHOLDS) -> dict[float, float]:
    r"""Area under the cumulative error curve up to each threshold, normalised (LoFTR's ``error_auc``).

    The sorted errors get a leading 0, recall is ``linspace(0, 1, n + 1)``, the curve is closed at
    the threshold with the last recall below it and integrated with the trapezoidal rule.

    Args:
        errors: per-pair errors in degrees (``inf`` for failures).
        thresholds: thresholds in degrees.

    Returns:
        ``{threshold: auc}`` with values in [0, 1].
    """
    errors = [0.0] + sorted(float(e) for e in errors)
    recall = list(np.linspace(0, 1, len(errors)))
    aucs = {}
    for thr in thresholds:
        last = int(np.searchsorted(errors, thr))
        y = recall[:last] + [recall[last - 1]]
        x = errors[:last] + [thr]
        aucs[float(thr)] = float(_trapezoid(y, x) / thr)
    return aucs


def _bootstrap_indices(n: int, strata: Sequence | None, replicates: int, seed: int) -> np.ndarray:
    """(replicates, n) indices of pairs drawn with replacement, within each stratum when given."""
    rng = np.random.default_rng(seed)
    if strata is None:
        return rng.integers(0, n, size=(replicates, n))
    strata = np.asarray(strata)
    if len(strata) != n:
        raise ValueError(f"{len(strata)} strata labels for {n} pairs")
    groups = [np.flatnonzero(strata == s) for s in dict.fromkeys(strata.tolist())]
    return np.concatenate([g[rng.integers(0, len(g), size=(replicates, len(g)))] for g in groups], axis=1)


def bootstrap_pose_auc(errors: Sequence[float], thresholds: Sequence[float] = POSE_AUC_THRESHOLDS,
                       replicates: int = 2000, level: float = 0.95, seed: int = 0,
                       strata: Sequence | None = None) -> dict[float, tuple[float, float]]:
    r"""Percentile bootstrap interval of :func:`pose_auc`: pairs resampled with replacement.

    Args:
        errors: (N,) per-pair pose errors in degrees (``inf`` for failures).
        thresholds: AUC thresholds in degrees.
        replicates: bootstrap replicates.
        level: coverage of the interval (0.95: the 2.5 and 97.5 percentiles).
        seed: seed of the resampling (the same seed gives the same interval).
        strata: (N,) labels (e.g. scene names); pairs are resampled within each label, so a pooled
            set keeps its scene composition.

    Returns:
        ``{threshold: (low, high)}`` in [0, 1].
    """
    errors = np.asarray(errors, np.float64)
    if errors.size == 0:
        return {float(t): (float("nan"), float("nan")) for t in thresholds}
    idx = _bootstrap_indices(len(errors), strata, replicates, seed)
    samples = np.array([[pose_auc(errors[i], thresholds)[float(t)] for t in thresholds] for i in idx])
    q = [(1 - level) / 2 * 100, (1 + level) / 2 * 100]
    return {float(t): tuple(float(v) for v in np.percentile(samples[:, k], q)) for k, t in enumerate(thresholds)}


def paired_auc_difference(errors_a: Sequence[float], errors_b: Sequence[float], threshold: float = 10.0,
                          replicates: int = 2000, level: float = 0.95, seed: int = 0,
                          strata: Sequence | None = None) -> tuple[float, float, float]:
    r"""AUC@threshold of method A minus that of method B on the same pairs, with a paired
    percentile bootstrap interval (both methods see the same resampled pairs in each replicate).

    Args:
        errors_a, errors_b: (N,) pose errors of the two methods, pair by pair in the same order.
        threshold, replicates, level, seed, strata: as :func:`bootstrap_pose_auc`.

    Returns:
        ``(difference, low, high)`` in AUC units ([-1, 1]); an interval above 0 says A is better
        beyond resampling noise of the pairs.
    """
    a, b = np.asarray(errors_a, np.float64), np.asarray(errors_b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired errors need the same pairs: {a.shape} vs {b.shape}")
    if a.size == 0:
        return float("nan"), float("nan"), float("nan")
    t = float(threshold)
    diff = pose_auc(a, (t,))[t] - pose_auc(b, (t,))[t]
    idx = _bootstrap_indices(len(a), strata, replicates, seed)
    samples = np.array([pose_auc(a[i], (t,))[t] - pose_auc(b[i], (t,))[t] for i in idx])
    lo, hi = np.percentile(samples, [(1 - level) / 2 * 100, (1 + level) / 2 * 100])
    return float(diff), float(lo), float(hi)


# =============================================================================================
# Epipolar geometry
# =============================================================================================
def symmetric_epipolar_distance(kpts0: np.ndarray, kpts1: np.ndarray, E: np.ndarray,
                                K0: np.ndarray, K1: np.ndarray) -> np.ndarray:
    r"""Squared symmetric epipolar distance in normalised coordinates (LoFTR's definition).

    With :math:`x_0, x_1` the K-normalised homogeneous points,
    :math:`d = (x_1^T E x_0)^2 \left(\frac{1}{(Ex_0)_1^2 + (Ex_0)_2^2} + \frac{1}{(E^Tx_1)_1^2 + (E^Tx_1)_2^2}\right)`.

    Args:
        kpts0, kpts1: (N, 2) matched keypoints in pixels.
        E: (3, 3) essential matrix with :math:`x_1^T E x_0 = 0`.
        K0, K1: (3, 3) intrinsics.

    Returns:
        (N,) squared distances (dimensionless).
    """
    x0 = geo.to_homogeneous(geo.normalize_keypoints(kpts0, K0))
    x1 = geo.to_homogeneous(geo.normalize_keypoints(kpts1, K1))
    Ex0 = x0 @ E.T
    Etx1 = x1 @ E
    num = np.sum(x1 * Ex0, axis=1) ** 2
    return num * (1.0 / (Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2) + 1.0 / (Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2))


def epipolar_errors(kpts0: np.ndarray, kpts1: np.ndarray, T_0to1: np.ndarray, K0: np.ndarray,
                    K1: np.ndarray) -> np.ndarray:
    r""":func:`symmetric_epipolar_distance` under the true essential matrix ``[t]_x R`` of ``T_0to1``."""
    return symmetric_epipolar_distance(kpts0, kpts1, geo.essential_from_pose(T_0to1), K0, K1)


def epipolar_precision(errors_per_pair: Iterable[np.ndarray], threshold: float = EPIPOLAR_THRESHOLD) -> float:
    r"""LoFTR precision: per pair the fraction of matches with epipolar error ``< threshold``
    (0 for a pair without matches), averaged over pairs."""
    precs = [float(np.mean(np.asarray(e) < threshold)) if len(e) else 0.0 for e in errors_per_pair]
    return float(np.mean(precs)) if precs else 0.0


# =============================================================================================
# Localization
# =============================================================================================
def write_pose_file(path: str | Path, poses: Mapping[str, np.ndarray]) -> Path:
    r"""Write poses as ``name qw qx qy qz tx ty tz`` lines (world-to-camera; the Aachen / LTVL
    submission format). ``poses`` maps names to 4x4 (or 3x4) matrices."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for name, T in poses.items():
        q = geo.rotmat_to_qvec(np.asarray(T)[:3, :3])
        t = np.asarray(T)[:3, 3]
        lines.append(" ".join([name] + [repr(float(v)) for v in (*q, *t)]))
    path.write_text("\n".join(lines) + "\n")
    return path


def read_pose_file(path: str | Path) -> dict[str, np.ndarray]:
    r"""Read a ``name qw qx qy qz tx ty tz`` file into ``{name: 4x4 world-to-camera}``."""
    poses = {}
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        parts = line.rsplit(maxsplit=7)  # a name may hold spaces, the numbers may not
        if not parts or line.lstrip().startswith("#"):
            continue
        if len(parts) != 8:
            raise ValueError(f"{path}: expected 'name qw qx qy qz tx ty tz', got {line!r}")
        values = np.array([float(v) for v in parts[1:]])
        poses[parts[0]] = geo.pose_matrix(geo.qvec_to_rotmat(values[:4]), values[4:])
    return poses


def localization_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    r"""Position and orientation error of an absolute (world-to-camera) pose.

    Returns:
        ``(dt, dR)``: camera-centre distance (world units, metres for our worlds) and the angle of
        ``R_est R_gt^T`` in degrees (the visuallocalization.net definition).
    """
    dt = float(np.linalg.norm(geo.camera_center(T_est) - geo.camera_center(T_gt)))
    return dt, geo.rotation_error(T_est[:3, :3], T_gt[:3, :3])


def localization_recall(estimates: Mapping[str, np.ndarray], ground_truth: Mapping[str, np.ndarray],
                        thresholds: Sequence[tuple[float, float]] = AACHEN_THRESHOLDS) -> dict:
    r"""Localization recall at (metres, degrees) thresholds, and median errors.

    Queries are matched by name, falling back to the file name (submissions list file names only).
    A query missing from ``estimates`` counts as a failure (infinite error).

    Args:
        estimates: ``{name: 4x4 world-to-camera}`` estimated poses (e.g. :func:`read_pose_file`).
        ground_truth: ``{name: 4x4}`` true poses.
        thresholds: ``(metres, degrees)`` pairs; Aachen v1.1 uses (0.25, 2), (0.5, 5), (5, 10).

    Returns:
        dict with ``recall`` (list of fractions, one per threshold), ``thresholds``,
        ``median_t`` (m), ``median_R`` (deg), ``num_queries``, ``num_missing`` and ``errors``
        (``{name: (dt, dR)}``).
    """
    by_base = {Path(n).name: T for n, T in estimates.items()}
    errors = {}
    missing = 0
    for name, T_gt in ground_truth.items():
        T_est = estimates.get(name, by_base.get(Path(name).name))
        if T_est is None:
            missing += 1
            errors[name] = (float("inf"), float("inf"))
        else:
            errors[name] = localization_error(np.asarray(T_est), np.asarray(T_gt))
    e = np.array(list(errors.values()), np.float64).reshape(-1, 2)
    recall = [float(np.mean((e[:, 0] <= t) & (e[:, 1] <= r))) if len(e) else 0.0 for t, r in thresholds]
    return {"recall": recall, "thresholds": [tuple(map(float, t)) for t in thresholds],
            "median_t": float(np.median(e[:, 0])) if len(e) else float("nan"),
            "median_R": float(np.median(e[:, 1])) if len(e) else float("nan"),
            "num_queries": len(e), "num_missing": missing, "errors": errors}
