"""Teacher-labelled real pairs: labelling (verification, resume, reserved sets), the dataset, and
the sparse coarse / fine supervision, checked against the exact homography supervision."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from sgformer_hloc import synthetic as S
from sgformer_hloc.train.data import build_subsets, collate_pairs
from sgformer_hloc.train.data import teacher as T
from sgformer_hloc.train.supervision import compute_supervision_coarse, compute_supervision_fine

CONF = {"coarse_scale": 8, "fine_scale": 2, "fine_window": 5}


def _apply(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


def _sparse_batch(H: np.ndarray, n: int = 3000, side: int = 160, seed: int = 0) -> tuple[dict, dict]:
    rng = np.random.default_rng(seed)
    k0 = rng.uniform(0, side - 1, (n, 2))
    k1 = _apply(H, k0)
    keep = (k1 >= 0).all(1) & (k1 <= side - 1).all(1)
    corr0 = torch.full((1, T.MAX_CORR, 2), -1e5)
    corr1 = corr0.clone()
    m = min(int(keep.sum()), T.MAX_CORR)
    corr0[0, :m] = torch.from_numpy(k0[keep][:m]).float()
    corr1[0, :m] = torch.from_numpy(k1[keep][:m]).float()
    mask = torch.ones(1, side, side, dtype=torch.bool)
    base = {"image0": torch.zeros(1, 1, side, side), "image1": torch.zeros(1, 1, side, side),
            "mask0": mask, "mask1": mask.clone()}
    return ({**base, "corr0": corr0, "corr1": corr1},
            {**base, "H_0to1": torch.tensor(H, dtype=torch.float32)[None]})


@pytest.mark.parametrize("H", [np.array([[1.0, 0, 5.3], [0, 1.0, -3.7], [0, 0, 1]]),
                               np.array([[0.97, -0.12, 9.0], [0.1, 1.02, -4.0], [1e-4, -2e-4, 1]])])
def test_sparse_supervision_agrees_with_the_homography(H):
    sparse, dense = _sparse_batch(H)
    compute_supervision_coarse(sparse, CONF)
    compute_supervision_coarse(dense, CONF)
    gt_sparse = set(zip(sparse["spv_i_ids"].tolist(), sparse["spv_j_ids"].tolist()))
    gt_dense = set(zip(dense["spv_i_ids"].tolist(), dense["spv_j_ids"].tolist()))
    assert len(gt_sparse) > 0.5 * len(gt_dense)  # most cells are labelled at this density
    agree = len(gt_sparse & gt_dense) / len(gt_sparse)
    assert agree > 0.95, agree
    # fine GT: the grid point's warp is within a fraction of a pixel of the exact one
    i = sparse["spv_i_ids"]
    exact = torch.from_numpy(_apply(H, sparse["spv_pt1_i"][0][i].numpy().astype(np.float64))).float()
    err = (sparse["spv_w_pt0_i"][0, i] - exact).norm(dim=1)
    print(f"sparse GT: {len(gt_sparse)} cells ({len(gt_dense)} dense), agreement {agree:.3f}, "
          f"grid-warp error median {err.median():.3f} px, max {err.max():.3f} px")
    assert err.median() < 0.3 and err.max() < 1.0
    sparse.update(b_ids=sparse["spv_b_ids"], i_ids=sparse["spv_i_ids"], j_ids=sparse["spv_j_ids"])
    compute_supervision_fine(sparse, CONF)
    assert sparse["expec_f_gt"].abs().max() <= 1.0


def test_no_valid_correspondence_means_no_ground_truth():
    sparse, _ = _sparse_batch(np.eye(3), n=0)
    sparse["corr0"][:] = -1e5
    compute_supervision_coarse(sparse, CONF)  # falls through to "no supervision" with the dummy GT
    assert sparse["conf_matrix_gt"].sum() == 0


@pytest.fixture(scope="module")
def image_folder(tmp_path_factory):
    """Three views of a textured plane (known homographies), one corrupt file, one reserved folder."""
    root = tmp_path_factory.mktemp("teacher")
    seq = S.write_hpatches_sequence(root / "v_seq", "v", 3, image_size=(320, 240), num_images=3)
    folder = root / "views"
    folder.mkdir()
    for k in (1, 2, 3):
        img = cv2.imread(str(seq / f"{k}.ppm"))
        cv2.imwrite(str(folder / f"view {k}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return {"folder": folder, "H": [np.eye(3)] + [np.loadtxt(seq / f"H_1_{k}") for k in (2, 3)], "root": root}


def test_label_resume_and_dataset(image_folder, tmp_path, one_torch_thread):
    out = tmp_path / "labels"
    m = T.label([image_folder["folder"]], out, teacher="sift", min_inliers=30)
    assert len(m["pairs"]) + len(m["rejected"]) == 3 and len(m["pairs"]) >= 2
    assert m["settings"]["teacher"] == "sift"
    for pid, e in m["pairs"].items():
        with np.load(out / f"{pid}.npz") as z:
            assert z["keypoints0"].shape == z["keypoints1"].shape and len(z["keypoints0"]) == e["inliers"]
    again = T.label([image_folder["folder"]], out, teacher="sift", min_inliers=30)  # nothing left to do
    assert again["pairs"] == m["pairs"]
    with pytest.raises(ValueError, match="other settings"):
        T.label([image_folder["folder"]], out, teacher="sift", min_inliers=10)
    # the dataset: resized frame, padding rows, collation beside a homography pair, supervision
    ds = build_subsets({"type": "teacher", "labels": str(out), "img_resize": 160, "swap": 0.0})[0]
    assert len(ds) == len(m["pairs"])
    s = ds.get(0, 0)
    assert s["image0"].shape[-2:] == s["image1"].shape[-2:] == (160, 160)  # padded to one square
    assert s["mask0"][:120].all() and not s["mask0"][120:].any()  # 320x240 -> 160x120 + padding
    assert s["corr0"].shape == (T.MAX_CORR, 2)
    valid = s["corr0"][:, 0] > -1e4
    assert valid.sum() >= 30 and (s["corr0"][valid] <= 160).all()
    name0, name1 = s["pair_names"]
    k0, k1 = (int(n.split("view ")[1][0]) for n in (name0, name1))
    H = image_folder["H"][k1 - 1] @ np.linalg.inv(image_folder["H"][k0 - 1])  # view k0 -> view k1, 320 px
    to_orig = lambda r: (r + 0.5) * 2.0 - 0.5  # noqa: E731  (320 -> 160 px, hloc frame)
    to_resized = lambda x: (x + 0.5) / 2.0 - 0.5  # noqa: E731
    pred = to_resized(_apply(H, to_orig(s["corr0"][valid].numpy().astype(np.float64))))
    err = np.linalg.norm(pred - s["corr1"][valid].numpy(), axis=1)
    print(f"teacher (sift) correspondences in the resized frame: median error {np.median(err):.3f} px")
    assert np.median(err) < 0.5  # correspondences are correct in the resized (hloc) frame
    batch = collate_pairs([s])
    compute_supervision_coarse(batch, CONF)
    assert len(batch["spv_i_ids"]) > 10


def test_label_max_keypoints(image_folder, tmp_path, one_torch_thread):
    """--max-keypoints bounds the teacher's keypoints, is a setting of the folder, and is absent
    from folders labelled without it (so that those still match their settings)."""
    out = tmp_path / "labels"
    m = T.label([image_folder["folder"]], out, teacher="sift", min_inliers=10, max_keypoints=150)
    assert m["settings"]["max_keypoints"] == 150
    assert m["pairs"] and all(e["matches"] <= 150 for e in m["pairs"].values())
    with pytest.raises(ValueError, match="other settings"):
        T.label([image_folder["folder"]], out, teacher="sift", min_inliers=10)
    # the window only chooses the pairs: a wider one extends a folder instead of being refused
    near = T.label([image_folder["folder"]], tmp_path / "plain", teacher="sift", min_inliers=10, window=1)
    assert len(near["pairs"]) + len(near["rejected"]) == 2 and "max_keypoints" not in near["settings"]
    plain = T.label([image_folder["folder"]], tmp_path / "plain", teacher="sift", min_inliers=10)
    assert len(plain["pairs"]) + len(plain["rejected"]) == 3
    assert [r["window"] for r in plain["runs"]] == [1, None]
    assert all(plain["pairs"][k] == e for k, e in near["pairs"].items())  # the first run's labels kept
    assert max(e["matches"] for e in plain["pairs"].values()) > 150


def test_a_failing_ransac_rejects_the_pair(monkeypatch):
    """OpenCV's USAC can raise instead of returning no model: the pair is rejected, the run goes on."""
    def fail(*args, **kwargs):
        raise cv2.error("(-215:Assertion failed) !model.empty() in function 'setModelParameters'")

    monkeypatch.setattr(T.cv2, "findFundamentalMat", fail)
    k = np.random.default_rng(0).uniform(0, 100, (50, 2))
    assert not T.verify(k, k + 1.0, 1.0).any()


def test_reserved_folders_are_refused(tmp_path):
    folder = tmp_path / "hpatches-sequences-release" / "v_x"
    folder.mkdir(parents=True)
    with pytest.raises(ValueError, match="reserved"):
        T.label([folder], tmp_path / "o", teacher="sift")
