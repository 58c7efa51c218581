"""Metrics against hand-computed values; geometry helpers they rely on."""

from __future__ import annotations

import numpy as np
import pytest

from sgformer_hloc import geometry as geo
from sgformer_hloc import metrics as M


def test_mma_exact_values():
    errors = np.array([0.5, 1.5, 2.5, 4.0, 10.0])
    np.testing.assert_allclose(M.matching_accuracy(errors, [1, 3, 5]), [0.2, 0.6, 0.8])
    np.testing.assert_allclose(M.matching_accuracy(np.array([1.0, np.nan]), [1]), [0.5])  # <= t, nan wrong
    np.testing.assert_array_equal(M.matching_accuracy(np.zeros(0), [1, 3, 5]), [0, 0, 0])  # no match: 0
    # per-pair then averaged, not pooled: (0.2 + 1.0 + 0) / 3 at 1 px
    mma = M.mean_matching_accuracy([errors, np.array([0.1]), np.zeros(0)], [1, 3, 5])
    np.testing.assert_allclose(mma, [(0.2 + 1) / 3, (0.6 + 1) / 3, (0.8 + 1) / 3])


def test_homography_errors_and_corner_accuracy():
    H = np.array([[1.0, 0, 2.0], [0, 1.0, -1.0], [0, 0, 1.0]])
    k0 = np.array([[10.0, 10.0], [20.0, 5.0], [0.0, 0.0]])
    k1 = k0 + [2.0, -1.0] + np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 1.5]])
    np.testing.assert_allclose(M.homography_errors(k0, k1, H), [0.0, 5.0, 1.5])
    # a projective H: a point and its exact image
    Hp = np.array([[1.1, 0.05, 3.0], [-0.02, 0.95, 1.0], [1e-4, 2e-4, 1.0]])
    x = np.array([[40.0, 30.0]])
    y = (Hp @ [40.0, 30.0, 1.0])[:2] / (Hp @ [40.0, 30.0, 1.0])[2]
    np.testing.assert_allclose(M.homography_errors(x, y[None], Hp), [0.0], atol=1e-12)
    shifted = geo.pixel_shift_homography(1.0, 0.0)
    assert M.homography_corner_error(shifted, np.eye(3), 100, 80) == pytest.approx(1.0)
    assert M.homography_corner_error(None, np.eye(3), 100, 80) == np.inf
    acc = M.homography_accuracy([0.5, 2.0, 4.0, np.inf])
    assert acc == {1.0: 0.25, 3.0: 0.5, 5.0: 0.75}


def test_estimate_homography_is_exact_and_repeatable():
    rng = np.random.default_rng(0)
    H = np.array([[0.9, 0.1, 5.0], [-0.05, 1.1, -3.0], [2e-4, -1e-4, 1.0]])
    k0 = rng.uniform(0, 300, (60, 2))
    k1 = geo.warp_points_homography(k0, H)
    k1[:15] += rng.uniform(20, 40, (15, 2))  # outliers
    H1, inl = M.estimate_homography(k0, k1, 3.0, seed=0)
    H2, _ = M.estimate_homography(k0, k1, 3.0, seed=0)
    np.testing.assert_array_equal(H1, H2)
    assert M.homography_corner_error(H1, H, 320, 240) < 1e-3
    assert inl[15:].all() and not inl[:15].any()
    assert M.estimate_homography(k0[:3], k1[:3]) is None


def test_relative_pose_error_known_perturbation():
    Rz = lambda a: geo.rotation_about_axis([0, 0, 1], a)  # noqa: E731
    T = geo.pose_matrix(Rz(10.0), [1.0, 0.0, 0.0])
    t_est = np.array([np.cos(np.deg2rad(5)), np.sin(np.deg2rad(5)), 0.0]) * 3.0  # scale is irrelevant
    t_err, R_err = M.relative_pose_error(T, Rz(13.0), t_est)
    assert t_err == pytest.approx(5.0) and R_err == pytest.approx(3.0)
    t_err_flipped, _ = M.relative_pose_error(T, Rz(13.0), -t_est)  # E's sign ambiguity is folded
    assert t_err_flipped == pytest.approx(5.0)
    assert M.pose_error(T, Rz(13.0), t_est) == pytest.approx(5.0)
    assert M.pose_error(T, Rz(17.0), t_est) == pytest.approx(7.0)
    assert M.pose_error(T, None, None) == np.inf
    assert M.relative_pose_error(geo.pose_matrix(np.eye(3), [0, 0, 0.01]), np.eye(3), [1, 0, 0],
                                 ignore_gt_t_thr=0.1)[0] == 0.0


def _two_view_points(rng, n=200):
    X = np.concatenate([rng.uniform(-4, 4, (n, 2)), rng.uniform(6, 12, (n, 1))], 1)
    K0 = geo.intrinsics_matrix(300, 300, 160, 120)
    K1 = geo.intrinsics_matrix(280, 280, 160, 120)
    T = geo.pose_matrix(geo.rotation_about_axis([0.2, 1, 0.1], 12.0), [-1.0, 0.1, 0.2])
    uv0, _ = geo.project(X, K0)
    uv1, _ = geo.project(geo.transform_points(T, X), K1)
    return uv0, uv1, K0, K1, T


def test_estimate_pose_recovers_exact_pose():
    uv0, uv1, K0, K1, T = _two_view_points(np.random.default_rng(1))
    R, t, inliers = M.estimate_pose(uv0, uv1, K0, K1)
    assert M.pose_error(T, R, t) < 0.1 and inliers.mean() > 0.95
    again = M.estimate_pose(uv0, uv1, K0, K1)
    np.testing.assert_array_equal(R, again[0])
    assert M.estimate_pose(uv0[:4], uv1[:4], K0, K1) is None


def test_pose_auc_hand_computed():
    # errors [0, 1, 4, 6, 30], recall [0, .25, .5, .75, 1]
    # @5:  trapz([0,.25,.5,.5], [0,1,4,5]) = .125 + 1.125 + .5 = 1.75 -> 0.35
    # @10: trapz([0,.25,.5,.75,.75], [0,1,4,6,10]) = .125 + 1.125 + 1.25 + 3 = 5.5 -> 0.55
    # @20: ... + .75 * 14 instead of .75 * 4 -> 13 / 20 = 0.65
    auc = M.pose_auc([6.0, 1.0, 30.0, 4.0], (5, 10, 20))
    assert auc[5.0] == pytest.approx(0.35) and auc[10.0] == pytest.approx(0.55) and auc[20.0] == pytest.approx(0.65)
    assert M.pose_auc([np.inf, np.inf])[5.0] == 0.0
    assert M.pose_auc([0.0, 0.0])[10.0] == pytest.approx(1.0)


def test_epipolar_error_hand_made_pair():
    # K f=100, c=(50, 50); pure x translation: E = [t]x, epipolar lines are image rows;
    # d = (b0 - b1)^2 * (1/1 + 1/1) for normalised rows b = (y - 50) / 100
    K = geo.intrinsics_matrix(100, 100, 50, 50)
    T = geo.pose_matrix(np.eye(3), [1.0, 0.0, 0.0])
    k0 = np.array([[30.0, 60.0], [70.0, 40.0]])
    k1 = np.array([[10.0, 62.0], [20.0, 40.0]])
    d = M.epipolar_errors(k0, k1, T, K, K)
    np.testing.assert_allclose(d, [2 * 0.02**2, 0.0], atol=1e-15)
    np.testing.assert_allclose(M.symmetric_epipolar_distance(k0, k1, geo.essential_from_pose(T), K, K), d)
    assert M.epipolar_precision([d, np.zeros(0)], 5e-4) == pytest.approx(0.25)  # (0.5 + 0) / 2
    assert M.epipolar_precision([d], 1e-3) == pytest.approx(1.0)


def test_epipolar_error_zero_for_true_matches():
    uv0, uv1, K0, K1, T = _two_view_points(np.random.default_rng(2))
    assert M.epipolar_errors(uv0, uv1, T, K0, K1).max() < 1e-18


def test_localization_recall_hand_made():
    rng = np.random.default_rng(0)
    gt, est = {}, {}
    offsets = {"a.jpg": (0.0, 0.0), "b.jpg": (0.3, 1.0), "c.jpg": (1.0, 3.0), "d.jpg": None, "e.jpg": (6.0, 1.0)}
    for name, off in offsets.items():
        T = geo.pose_matrix(geo.rotation_about_axis(rng.normal(size=3), rng.uniform(0, 90)), rng.normal(size=3))
        gt[f"query/day/cam/{name}"] = T
        if off is None:
            continue
        dR = geo.rotation_about_axis(rng.normal(size=3), off[1])
        C = geo.camera_center(T) + off[0] * np.array([0.6, 0.0, 0.8])
        R = dR @ T[:3, :3]
        est[name] = geo.pose_matrix(R, -R @ C)  # submission names are file names only
    res = M.localization_recall(est, gt)
    for name, off in offsets.items():
        if off is not None:
            np.testing.assert_allclose(res["errors"][f"query/day/cam/{name}"], off, atol=1e-9)
    assert res["recall"] == pytest.approx([1 / 5, 2 / 5, 3 / 5])
    assert res["num_missing"] == 1 and res["num_queries"] == 5
    assert res["median_t"] == pytest.approx(1.0) and res["median_R"] == pytest.approx(1.0)


def test_pose_file_round_trip(tmp_path):
    R = geo.rotation_about_axis([0, 0, 1], 90.0)
    np.testing.assert_allclose(geo.rotmat_to_qvec(R), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(geo.qvec_to_rotmat([np.sqrt(0.5), 0, 0, np.sqrt(0.5)]),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    poses = {"x.jpg": geo.pose_matrix(R, [1.0, 2.0, 3.0]),
             "y.jpg": geo.pose_matrix(geo.rotation_about_axis([1, 1, 0], 179.0), [0, 0, -1.0])}
    path = M.write_pose_file(tmp_path / "poses.txt", poses)
    line = path.read_text().splitlines()[0].split()
    assert line[0] == "x.jpg" and len(line) == 8 and float(line[1]) >= 0
    back = M.read_pose_file(path)
    for k, T in poses.items():
        np.testing.assert_allclose(back[k], T, atol=1e-12)


def test_geometry_helpers():
    T0 = geo.look_at([0, 0, 1.5], [0, 10, 1.5])
    np.testing.assert_allclose(geo.camera_center(T0), [0, 0, 1.5], atol=1e-12)
    X = np.array([[0.0, 10.0, 1.5], [1.0, 10.0, 0.5]])
    uv, z = geo.project(geo.transform_points(T0, X), geo.intrinsics_matrix(100, 100, 50, 40))
    np.testing.assert_allclose(uv[0], [50, 40]) and np.testing.assert_allclose(z, [10, 10])
    assert uv[1, 0] > 50 and uv[1, 1] > 40  # right of and below the centre: x right, y down
    T1 = geo.look_at([2, 1, 1.5], [0, 10, 2])
    T01 = geo.relative_pose(T0, T1)
    np.testing.assert_allclose(geo.compose_poses(T01, T0), T1, atol=1e-12)
    np.testing.assert_allclose(geo.invert_pose(T01) @ T01, np.eye(4), atol=1e-12)


def test_bootstrap_interval_of_a_known_answer():
    """Errors of 0 (a perfect pose) or inf (a failure) make AUC the success rate p; resampling n pairs
    makes it Binomial(n, p) / n, whose 95 % interval is p +- 1.96 sqrt(p (1 - p) / n)."""
    n, p = 400, 0.5
    errors = np.r_[np.zeros(int(n * p)), np.full(n - int(n * p), np.inf)]
    ci = M.bootstrap_pose_auc(errors, (10.0,), replicates=2000, seed=0)[10.0]
    half = 1.96 * np.sqrt(p * (1 - p) / n)
    assert ci[0] == pytest.approx(p - half, abs=0.01) and ci[1] == pytest.approx(p + half, abs=0.01)
    assert M.bootstrap_pose_auc(errors, (10.0,), replicates=2000, seed=0)[10.0] == ci  # seeded
    # every pair equal: no spread; within-scene resampling keeps each scene's own rate
    flat = M.pose_auc(np.full(50, 2.0), (10.0,))[10.0]
    assert M.bootstrap_pose_auc(np.full(50, 2.0), (10.0,), replicates=200)[10.0] == pytest.approx((flat, flat))
    strata = ["a"] * 200 + ["b"] * 200
    assert M.bootstrap_pose_auc(errors, (10.0,), replicates=500, strata=strata)[10.0] == (0.5, 0.5)


def test_paired_difference_known_answers():
    good, bad = np.zeros(100), np.full(100, np.inf)
    assert M.paired_auc_difference(good, bad, 10.0, replicates=300) == (1.0, 1.0, 1.0)
    same = np.random.default_rng(0).uniform(0, 30, 100)
    assert M.paired_auc_difference(same, same, 10.0, replicates=300) == (0.0, 0.0, 0.0)
    # the paired interval is narrower than the gap between two unpaired intervals would suggest:
    # B = A + 1 degree on every pair is worse on every resample
    d, lo, hi = M.paired_auc_difference(same, same + 1.0, 10.0, replicates=300)
    assert d > 0 and lo > 0 and hi >= d
    with pytest.raises(ValueError, match="same pairs"):
        M.paired_auc_difference(good, bad[:10])


def test_estimate_pose_failure_of_the_solver_is_a_failed_pose(monkeypatch):
    """OpenCV's five-point solver raises on some degenerate match sets (seen on real XFeat matches:
    'solvePoly' assertion): that pair's pose fails, the evaluation goes on."""
    import cv2

    def raising(*args, **kwargs):
        raise cv2.error("solvePoly: Assertion failed")

    monkeypatch.setattr(cv2, "findEssentialMat", raising)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    pts = np.random.default_rng(0).uniform(0, 600, (50, 2))
    assert M.estimate_pose(pts, pts + 3.0, K, K) is None
