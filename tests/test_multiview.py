"""Many-view supervision: labels from a bundle-adjusted model are exact correspondences in the hloc
frame, pass the point filters, resume, refuse validation scenes, and train through the sparse
coarse supervision under the dataset name ``multiview``."""

from __future__ import annotations

import json

import numpy as np
import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pytest
import torch

from sgformer_hloc import geometry as geo
from sgformer_hloc import synthetic as S
from sgformer_hloc.train.data import build_subsets, collate_pairs
from sgformer_hloc.train.data import multiview as MV
from sgformer_hloc.train.supervision import compute_supervision_coarse


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("mv")
    out = S.write_posed_scene(root / "photos", num_images=10, seed=4, max_pairs=1)
    depths = [S.render(out["world"], c, None, 1).depth for c in out["cameras"]]
    rec = S.build_reconstruction(out["cameras"], out["names"], depths, None, "PINHOLE", point_stride=10,
                                 min_track_length=2)
    (root / "sfm").mkdir()
    rec.write(str(root / "sfm"))
    return {**out, "depths": depths, "sfm": root / "sfm", "images": root / "photos" / "images", "rec": rec}


def test_labels_are_exact_correspondences(scene, tmp_path):
    manifest = MV.label([(scene["sfm"], scene["images"])], tmp_path / "labels", min_common=50, validation=[])
    assert manifest["settings"]["teacher"] == "multiview" and len(manifest["pairs"]) >= 3
    cams = dict(zip(scene["names"], scene["cameras"]))
    points = {pid for pid, p in scene["rec"].points3D.items() if p.track.length() >= MV.MIN_TRACK}
    assert len(points) < scene["rec"].num_points3D()  # the track filter removes two-view points

    def line_distance(c0, c1, k0, k1):  # px from k1 to the epipolar line of k0 (Camera.K: COLMAP frame)
        F = geo.fundamental_from_pose(geo.relative_pose(c0.T_w2c, c1.T_w2c), c0.K, c1.K)
        lines = geo.to_homogeneous(k0) @ F.T
        return np.abs(np.sum(lines * geo.to_homogeneous(k1), 1)) / np.linalg.norm(lines[:, :2], axis=1)

    for pid, entry in manifest["pairs"].items():
        n0, n1 = (entry[k].rsplit("/", 1)[-1] for k in ("image0", "image1"))
        with np.load(tmp_path / "labels" / f"{pid}.npz") as z:
            k0, k1 = z["keypoints0"].astype(np.float64), z["keypoints1"].astype(np.float64)
        assert len(k0) == entry["matches"] >= 50 and 0.1 <= entry["overlap"] <= 0.7
        c0, c1 = cams[n0], cams[n1]
        # exact in the hloc frame (COLMAP's - 0.5): on the epipolar line once shifted back
        assert line_distance(c0, c1, k0 + geo.HLOC_TO_COLMAP, k1 + geo.HLOC_TO_COLMAP).max() < 1e-3
        assert np.median(line_distance(c0, c1, k0, k1 + 2 * geo.HLOC_TO_COLMAP)) > 0.05
    # a rerun keeps what is there; other settings are refused
    again = MV.label([(scene["sfm"], scene["images"])], tmp_path / "labels", min_common=50, validation=[])
    assert again["pairs"] == manifest["pairs"]
    with pytest.raises(ValueError, match="other settings"):
        MV.label([(scene["sfm"], scene["images"])], tmp_path / "labels", min_common=10, validation=[])


def test_validation_scenes_are_refused(scene, tmp_path):
    val = tmp_path / "validation" / "s"
    (val / "images").mkdir(parents=True)
    (val / "build.json").write_text(json.dumps({"images": str(scene["images"])}))
    with pytest.raises(ValueError, match="validation or training, never both"):
        MV.label([(scene["sfm"], scene["images"])], tmp_path / "labels", validation=[tmp_path / "validation"])
    reserved = tmp_path / "hpatches-sequences-release"
    reserved.mkdir()
    with pytest.raises(ValueError, match="reserved evaluation set"):
        MV.label([(scene["sfm"], reserved)], tmp_path / "labels", validation=[])


def test_multiview_entry_trains_through_sparse_supervision(scene, tmp_path):
    MV.label([(scene["sfm"], scene["images"])], tmp_path / "labels", min_common=50, validation=[])
    (subset,) = build_subsets({"type": "multiview", "labels": str(tmp_path / "labels"), "img_resize": 160})
    assert subset.dataset_name == "multiview" and len(subset) >= 3
    # pair ids hash the photos' absolute paths, so the order differs between checkouts: take the pair
    # with the most labels, not index 0
    best = max(range(len(subset)), key=lambda i: subset.pairs[i][1]["matches"])
    batch = collate_pairs([subset.get(best, seed=0)])
    assert batch["image0"].shape[-2:] == (160, 160)
    compute_supervision_coarse(batch, {"coarse_scale": 8, "fine_scale": 2, "fine_window": 5})
    assert len(batch["spv_b_ids"]) > 20 and torch.isfinite(batch["conf_matrix_gt"]).all()
