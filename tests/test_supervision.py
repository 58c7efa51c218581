"""Coarse / fine ground truth: homographies, depth warps (generated and real MegaDepth data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from sgformer_hloc.train.data import MegaDepthPairs, collate_pairs
from sgformer_hloc.train.supervision import (INVALID_COORD, compute_supervision_coarse,
                                             compute_supervision_fine, warp_points_depth)

CONF = {"coarse_scale": 8, "fine_scale": 2, "fine_window": 5}
SAMPLE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "megadepth_sample"


def _homography_batch(H: np.ndarray, side: int = 128, valid: int | None = None) -> dict:
    mask = torch.zeros(1, side, side, dtype=torch.bool)
    mask[:, :valid or side, :valid or side] = True
    return {"image0": torch.zeros(1, 1, side, side), "image1": torch.zeros(1, 1, side, side),
            "mask0": mask, "mask1": mask.clone(), "H_0to1": torch.tensor(H, dtype=torch.float32)[None]}


def _apply(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


def test_identity_homography_matches_every_cell_but_the_sink():
    data = _homography_batch(np.eye(3))
    compute_supervision_coarse(data, CONF)
    L = 16 * 16
    assert data["conf_matrix_gt"].shape == (1, L, L)
    i, j = data["spv_i_ids"], data["spv_j_ids"]
    assert torch.equal(i, j) and len(i) == L - 1 and 0 not in i.tolist()  # index 0 is the sink
    assert data["conf_matrix_gt"].sum() == L - 1
    assert data["spv_pt1_i"].shape == (1, L, 2) and data["spv_w_pt0_i"].shape == (1, L, 2)


def test_homography_gt_is_exact_and_mutual():
    H = np.array([[1.05, 0.04, 3.3], [-0.03, 0.97, -2.1], [1e-4, -2e-4, 1.0]])
    data = _homography_batch(H)
    compute_supervision_coarse(data, CONF)
    i, j = data["spv_i_ids"].numpy(), data["spv_j_ids"].numpy()
    assert len(i) > 150
    pt0 = np.stack([i % 16, i // 16], 1) * 8.0
    w = data["spv_w_pt0_i"][0, i].numpy()
    np.testing.assert_allclose(w, _apply(H, pt0), atol=1e-3)
    pt1 = data["spv_pt1_i"][0, j].numpy()
    assert np.abs(w - pt1).max() <= 4.0 + 1e-4  # nearest cell
    back = np.round(_apply(np.linalg.inv(H), pt1) / 8)  # mutual: j maps back to cell i
    np.testing.assert_array_equal(back[:, 0] + back[:, 1] * 16, i)


def test_padded_cells_get_no_ground_truth():
    data = _homography_batch(np.eye(3), side=128, valid=96)  # 12 x 12 valid cells of 16 x 16
    compute_supervision_coarse(data, CONF)
    i = data["spv_i_ids"]
    assert len(i) == 12 * 12 - 1
    assert ((i % 16) < 12).all() and ((i // 16) < 12).all()


def test_shift_outside_the_image_has_no_match_and_fine_gt_formula():
    H = np.array([[1, 0, 200.0], [0, 1, 0], [0, 0, 1]])  # everything leaves image 1
    data = _homography_batch(H)
    compute_supervision_coarse(data, CONF)
    assert data["conf_matrix_gt"].sum() == 0 and len(data["spv_b_ids"]) == 1  # LoFTR's dummy GT
    H = np.array([[1, 0, 2.5], [0, 1, -1.0], [0, 0, 1]])
    data = _homography_batch(H)
    compute_supervision_coarse(data, CONF)
    data.update(b_ids=data["spv_b_ids"], i_ids=data["spv_i_ids"], j_ids=data["spv_j_ids"])
    compute_supervision_fine(data, CONF)
    # offset (2.5, -1) px in the resized frame = (1.25, -0.5) fine px = (0.625, -0.25) window units
    np.testing.assert_allclose(data["expec_f_gt"].numpy(), np.tile([[0.625, -0.25]], (len(data["i_ids"]), 1)),
                               atol=1e-5)


def _plane_pair(tilt: float = 0.0):
    """Two cameras looking at a plane z = 5 + tilt * x; exact depth maps (COLMAP-frame K)."""
    w, h, f = 96, 80, 80.0
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)

    def depth_for(T: np.ndarray) -> np.ndarray:
        rays = np.stack([(xs + 0.5 - K[0, 2]) / f, (ys + 0.5 - K[1, 2]) / f, np.ones_like(xs)], -1)
        R, t = T[:3, :3], T[:3, 3]
        C = -R.T @ t
        d = rays @ R  # world directions (R^T r)
        s = (5 + tilt * C[0] - C[2]) / (d[..., 2] - tilt * d[..., 0])
        return s.astype(np.float32)  # z-depth, since rays have z = 1

    T0 = np.eye(4)
    a = np.deg2rad(6)
    T1 = np.eye(4)
    T1[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T1[:3, 3] = [-0.4, 0.1, 0.2]
    return K, T0, T1, depth_for(T0), depth_for(T1)


def test_depth_warp_is_exact_on_a_plane():
    K, T0, T1, d0, d1 = _plane_pair(tilt=0.1)
    T_0to1 = T1 @ np.linalg.inv(T0)
    pts = torch.tensor([[10.0, 12.0], [50.0, 40.0], [80.0, 70.0]])
    w, valid = warp_points_depth(pts, torch.from_numpy(d0), torch.from_numpy(d1), torch.tensor(T_0to1),
                                 torch.tensor(K), torch.tensor(K), depth_check=True)
    assert valid.all()
    # back-warp with image 1's depth returns to the start (within nearest-pixel depth sampling)
    back, v2 = warp_points_depth(w, torch.from_numpy(d1), torch.from_numpy(d0), torch.tensor(np.linalg.inv(T_0to1)),
                                 torch.tensor(K), torch.tensor(K))
    assert v2.all() and (back - pts).abs().max() < 0.6


def test_depth_supervision_mask_and_depth_check():
    K, T0, T1, d0, d1 = _plane_pair()
    d0[:, :30] = 0  # no depth on the left of image 0
    img = torch.zeros(1, 1, 96, 96)
    mask = torch.zeros(1, 96, 96, dtype=torch.bool)
    mask[:, :80, :96] = True
    T_0to1 = torch.tensor(T1 @ np.linalg.inv(T0), dtype=torch.float32)
    pad = lambda d: torch.from_numpy(np.pad(d, ((0, 16), (0, 0))))[None]  # noqa: E731
    data = {"image0": img, "image1": img.clone(), "mask0": mask, "mask1": mask.clone(),
            "scale0": torch.ones(1, 2), "scale1": torch.ones(1, 2), "depth0": pad(d0), "depth1": pad(d1),
            "K0": torch.tensor(K, dtype=torch.float32)[None], "K1": torch.tensor(K, dtype=torch.float32)[None],
            "T_0to1": T_0to1[None], "T_1to0": torch.linalg.inv(T_0to1)[None]}
    compute_supervision_coarse(data, CONF)
    i = data["spv_i_ids"]
    assert len(i) > 20
    assert ((i % 12) * 8 >= 30).all()  # zero depth is never supervised
    assert (i // 12 < 10).all()  # padded rows are out
    assert (data["spv_w_pt0_i"][0, (torch.arange(144) % 12) * 8 < 30] == INVALID_COORD).all()
    d_strict = dict(data)
    compute_supervision_coarse(d_strict, CONF, depth_check=True)
    assert 0 < len(d_strict["spv_i_ids"]) <= len(i)  # exact depths: the check keeps (almost) all


@pytest.fixture(scope="module")
def generated_megadepth(tmp_path_factory) -> dict:
    from sgformer_hloc import synthetic as syn

    root = tmp_path_factory.mktemp("megadepth")
    return syn.write_megadepth_dataset(root, num_scenes=1, num_images=6, image_size=(256, 192),
                                       pairs_per_bin=20, texel_size=0.1, supersample=1)


def test_generated_megadepth_gt_matches_the_renderer_geometry(generated_megadepth):
    from sgformer_hloc import geometry as geo

    info = generated_megadepth
    npz = max(info["npz_paths"], key=lambda p: float(p.stem.split("_")[1]))  # the highest-overlap bin
    ds = MegaDepthPairs(info["root"], npz, img_resize=224)
    data = collate_pairs([ds[0]])
    compute_supervision_coarse(data, CONF)
    i, j = data["spv_i_ids"], data["spv_j_ids"]
    assert len(i) > 30
    # independent check with the project's geometry module (hloc frame, original pixels)
    s0, s1 = data["scale0"][0].numpy(), data["scale1"][0].numpy()
    w_c = data["hw0_c"][1] if "hw0_c" in data else data["image0"].shape[-1] // 8
    pt0 = np.stack([(i % w_c).numpy(), (i // w_c).numpy()], 1) * 8.0
    k0 = (pt0 + 0.5) * s0 - 0.5
    k1, valid = geo.warp_points_depth(k0, data["depth0"][0].numpy(), data["K0"][0].numpy().astype(np.float64),
                                      data["K1"][0].numpy().astype(np.float64),
                                      data["T_0to1"][0].numpy().astype(np.float64))
    assert valid.all()
    ours = data["spv_w_pt0_i"][0, i].numpy()
    np.testing.assert_allclose(ours, (k1 + 0.5) / s1 - 0.5, atol=0.05)
    assert np.abs(ours - data["spv_pt1_i"][0, j].numpy()).max() <= 4.0 + 1e-3


@pytest.mark.skipif(not (SAMPLE / "sample.npz").is_file(), reason="shared MegaDepth sample not present")
def test_real_megadepth_pair_gt_is_consistent_with_depth():
    ds = MegaDepthPairs(SAMPLE, SAMPLE / "sample.npz", img_resize=480)
    data = collate_pairs([ds[0]])  # pair_infos[0] is the one pair whose images are present
    assert data["image0"].shape == (1, 1, 480, 480) and data["depth0"].shape[1:] == (1600, 1194)
    compute_supervision_coarse(data, CONF)
    i = data["spv_i_ids"]
    assert len(i) > 100
    # reprojection consistent with image 1's depth: the warped depth agrees with depth1 there
    s0 = data["scale0"][0]
    pt0 = (torch.stack([i % 60, i // 60], 1).float() * 8 + 0.5) * s0 - 0.5
    _, consistent = warp_points_depth(pt0, data["depth0"][0], data["depth1"][0], data["T_0to1"][0],
                                      data["K0"][0], data["K1"][0], depth_check=True, depth_thr=0.1)
    assert consistent.float().mean() > 0.9
    strict = collate_pairs([ds[0]])
    compute_supervision_coarse(strict, CONF, depth_check=True)
    assert 0.9 * len(i) <= len(strict["spv_i_ids"]) <= len(i)
