"""Posed scenes: the reader and writer of the format, the OpenCV pixel frame on exact matches, the
posed job (per-scene and pooled AUC with bootstrap intervals, paired differences, the cache), and
the set builder on an exact many-view model (acceptance, undistortion, pairs by covisibility).
The real scenes of ../shared/data/posed are read when present."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pytest

from sgformer_hloc import datasets, relpose
from sgformer_hloc import geometry as geo
from sgformer_hloc import synthetic as S
from sgformer_hloc.errors import DatasetError

from conftest import load_job

posed = load_job("posed")
build_posed = load_job("build_posed")

SHARED_POSED = Path(__file__).resolve().parents[2] / "shared" / "data" / "posed"


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("posed")
    a = S.write_posed_scene(root / "street", num_images=8, seed=0, max_pairs=6)
    b = S.write_posed_scene(root / "square", num_images=8, seed=1, max_pairs=6)
    return {"root": root, "street": a, "square": b}


def _depth(world, cam):
    return S.render(world, cam, None, 1).depth


def test_reader_gives_the_exact_relative_poses(scenes):
    pairs, stats = datasets.read_posed_pairs(scenes["root"])
    assert stats["scenes"] == {"square": len(scenes["square"]["pairs"]), "street": len(scenes["street"]["pairs"])}
    assert stats["pairs_missing_images"] == 0 and len(pairs) == stats["unique_pairs"] >= 8
    cams = {s: dict(zip(scenes[s]["names"], scenes[s]["cameras"])) for s in ("street", "square")}
    for p in pairs:
        scene, _, a = p.key[0].split("/")
        b = p.key[1].split("/")[-1]
        cams_ = cams[scene]
        assert p.scene == scene and p.path0 == scenes["root"] / scene / "images" / a and p.keypoint_offset == 0.0
        np.testing.assert_allclose(p.T_0to1, geo.relative_pose(cams_[a].T_w2c, cams_[b].T_w2c), atol=1e-8)
        # the format's K is OpenCV's: COLMAP's principal point minus 0.5
        np.testing.assert_allclose(p.K0[:2, 2], cams_[a].K[:2, 2] - 0.5, atol=1e-8)
    # one scene folder alone is a posed root too
    one, _ = datasets.read_posed_pairs(scenes["root"] / "street")
    assert {p.scene for p in one} == {"street"}


def test_exact_matches_have_zero_error_in_the_opencv_frame(scenes):
    """Depth-warped points (hloc frame) against the format's K: zero epipolar error and pose error;
    the same points read with MegaDepth's +0.5 shift are measurably off."""
    s = scenes["street"]
    cams = dict(zip(s["names"], s["cameras"]))
    pairs, _ = datasets.read_posed_pairs(s["folder"])
    pair = pairs[0]
    c0, c1 = (cams[k.split("/")[-1]] for k in pair.key)
    ys, xs = np.mgrid[4:240:6, 4:320:6]
    k0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    k1, valid = geo.warp_points_depth(k0, _depth(s["world"], c0), c0.K, c1.K, pair.T_0to1, _depth(s["world"], c1))
    assert valid.sum() > 100
    arrays = {"keypoints0": k0[valid], "keypoints1": k1[valid]}
    ev = relpose.evaluate_pair(arrays, pair)
    assert ev["pose_error"] < 0.01 and ev["precision"] == 1.0 and ev["mre"] < 1e-12
    shifted = relpose.evaluate_pair(arrays, dataclasses.replace(pair, keypoint_offset=geo.HLOC_TO_COLMAP))
    assert shifted["mre"] > 1e6 * max(ev["mre"], 1e-20)


def test_reader_refuses_bad_scenes(tmp_path, scenes):
    with pytest.raises(DatasetError, match="neither a posed scene nor a folder of them"):
        datasets.find_posed_scenes(tmp_path)
    bad = tmp_path / "bad"
    shutil.copytree(scenes["street"]["folder"], bad)
    lines = (bad / "cameras.txt").read_text().splitlines()
    (bad / "cameras.txt").write_text("\n".join(lines[:2] + ["view_x.jpg 1 2 3"] + lines[2:]) + "\n")
    with pytest.raises(DatasetError, match=r"cameras.txt:3: 4 fields"):
        datasets.read_posed_pairs(bad)
    (bad / "cameras.txt").write_text("\n".join(lines) + "\n")
    (bad / "pairs.txt").write_text("view_00000.jpg nothere.jpg\n")
    with pytest.raises(DatasetError, match="without a line in cameras.txt: nothere.jpg"):
        datasets.read_posed_pairs(bad)


def test_writer_round_trips_odd_names(tmp_path):
    K, T = geo.intrinsics_matrix(500, 510, 319.5, 239.5), geo.pose_matrix(geo.rotation_about_axis([0, 1, 0], 20),
                                                                          [0.1, -2, 3])
    names = ["my photo.jpg", "Straße/ü 2.jpg"]
    datasets.write_posed_scene(tmp_path / "s", {n: (K, T) for n in names}, [tuple(names)])
    cams = datasets.read_posed_cameras(tmp_path / "s" / "cameras.txt")
    assert list(cams) == names
    np.testing.assert_allclose(cams[names[1]][0], K)
    np.testing.assert_allclose(cams[names[1]][1], T, atol=1e-9)


def test_posed_job_pooled_intervals_and_paired_differences(scenes, tmp_path):
    out = posed.main([scenes["root"] / "street", scenes["root"] / "square"], tmp_path / "out", "sift,sgformer@tiny",
                     replicates=200)
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    n = sum(len(scenes[s]["pairs"]) for s in ("street", "square"))
    assert res["dataset_stats"]["pairs"] == n and res["conf"]["reference"] == "sift"
    sift = res["results"]["sift"]
    assert sift["pooled"]["num_pairs"] == n and set(sift["scenes"]) == {"street", "square"}
    for t in ("5", "10", "20"):
        lo, hi = sift["pooled"]["ci"][t]
        assert lo <= sift["pooled"]["auc"][t] + 1e-9 and sift["pooled"]["auc"][t] <= hi + 1e-9
    assert sift["pooled"]["auc"]["10"] > 30  # SIFT on exact renders of textured facades
    d = res["differences"]["sgformer@tiny"]
    expected = res["results"]["sgformer@tiny"]["pooled"]["auc"]["10"] - sift["pooled"]["auc"]["10"]
    assert d["pooled"][0] == pytest.approx(expected) and d["pooled"][1] <= d["pooled"][0] <= d["pooled"][2]
    assert "Paired difference of AUC@10 against sift" in out["table"] and "| sgformer@tiny |" in out["table"]
    assert (tmp_path / "out" / "pose_error_curve.png").stat().st_size > 1000
    again = posed.main([scenes["root"] / "street", scenes["root"] / "square"], tmp_path / "out", "sift",
                       replicates=200)
    assert again["runs"]["sift"] == {"computed": 0, "cached": n}
    assert again["results"]["sift"]["pooled"] == sift["pooled"]


def test_posed_job_cli_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        posed.cli(["--dataset", str(tmp_path), "--outputs", str(tmp_path / "o"), "--methods", "sift"])
    assert "neither a posed scene nor a folder of them" in str(err.value)


# ---------------------------------------------------------------------------------------------
# The set builder
# ---------------------------------------------------------------------------------------------
def _exact_sfm(tmp_path: Path, scene: dict) -> tuple[Path, Path]:
    """The scene's exact many-view model (SIMPLE_RADIAL, k = 0) as pipelines.reconstruct leaves it."""
    images = scene["folder"] / "images"
    cams = scene["cameras"]
    rec = S.build_reconstruction(cams, scene["names"], [_depth(scene["world"], c) for c in cams], None,
                                 "SIMPLE_RADIAL", point_stride=12)
    sfm = tmp_path / "sfm"
    sfm.mkdir()
    rec.write(str(sfm))
    summary = {"num_images": len(cams), "num_reg_images": rec.num_reg_images(), "matcher": "exact",
               "mean_reprojection_error": 0.0, "fold_check": {"suspected": [], "pairs_checked": 12}}
    (sfm / "summary.json").write_text(json.dumps(summary))
    return sfm, images


@pytest.fixture(scope="module")
def big_scene(tmp_path_factory):
    return S.write_posed_scene(tmp_path_factory.mktemp("big") / "src", num_images=14, seed=3, max_pairs=1)


def test_build_posed_from_an_exact_model(big_scene, tmp_path):
    sfm, images = _exact_sfm(tmp_path, big_scene)
    facts = build_posed.main(sfm, images, tmp_path / "scene", source="generated test scene", num_pairs=8,
                             min_pairs=6, min_common=30, min_angle=1.0)
    assert facts["num_pairs"] == 8 and facts["candidates"] >= 8
    assert all(0.1 <= o <= 0.7 for o in facts["overlap"]) and min(facts["common_points"]) >= 30
    assert min(facts["triangulation_angle_deg"]) >= 1.0
    pairs, stats = datasets.read_posed_pairs(tmp_path / "scene")
    assert stats["pairs_with_images"] == 8
    cams = dict(zip(big_scene["names"], big_scene["cameras"]))
    for p in pairs:
        a, b = (k.split("/")[-1] for k in p.key)
        np.testing.assert_allclose(p.T_0to1, geo.relative_pose(cams[a].T_w2c, cams[b].T_w2c), atol=1e-6)
        expected = cams[a].K.copy()
        expected[:2, 2] -= geo.HLOC_TO_COLMAP
        np.testing.assert_allclose(p.K0, expected, atol=1e-6)
    assert "generated test scene" in (tmp_path / "scene" / "SOURCE.txt").read_text()
    # the same inputs and seed draw the same pairs; --overwrite is needed to replace
    with pytest.raises(DatasetError, match="exists and is not empty"):
        build_posed.main(sfm, images, tmp_path / "scene")
    again = build_posed.main(sfm, images, tmp_path / "scene", num_pairs=8, min_pairs=6, min_common=30,
                             min_angle=1.0, overwrite=True)
    assert again["overlap"] == facts["overlap"]


@pytest.mark.parametrize("change, message", [
    ({"num_reg_images": 10}, "10 of 14 images registered"),
    ({"mean_reprojection_error": 1.3}, "mean reprojection error 1.300 px"),
    ({"fold_check": {"suspected": ["view_00002.jpg"], "pairs_checked": 9}}, "fold check: 1 suspected"),
])
def test_build_posed_refuses_a_bad_model(big_scene, tmp_path, change, message):
    sfm, images = _exact_sfm(tmp_path, big_scene)
    summary = json.loads((sfm / "summary.json").read_text())
    (sfm / "summary.json").write_text(json.dumps({**summary, **change}))
    with pytest.raises(DatasetError, match=message):
        build_posed.main(sfm, images, tmp_path / "scene", min_pairs=1)
    assert not (tmp_path / "scene").exists()


def test_build_posed_refuses_too_few_pairs(big_scene, tmp_path):
    sfm, images = _exact_sfm(tmp_path, big_scene)
    with pytest.raises(DatasetError, match=r"only \d+ pair\(s\) have overlap 0.1-0.7.*needs 200"):
        build_posed.main(sfm, images, tmp_path / "scene", min_pairs=200)


def test_select_pairs_spreads_over_the_overlap_bins():
    n = 30
    rng = np.random.default_rng(0)
    ov = np.triu(rng.uniform(0, 0.8, (n, n)), 1)
    common, angle = np.full((n, n), 500), np.full((n, n), 10.0)
    chosen, cands = build_posed.select_pairs(ov, common, angle, num_pairs=30, seed=1)
    assert len(chosen) == 30 and cands == int(((ov >= 0.1) & (ov <= 0.7)).sum())
    counts = np.histogram([ov[p] for p in chosen], bins=[0.1, 0.3, 0.5, 0.7])[0]
    assert list(counts) == [10, 10, 10]
    assert build_posed.select_pairs(ov, common, angle, num_pairs=30, seed=1)[0] == chosen


@pytest.mark.skipif(not SHARED_POSED.is_dir(), reason="../shared/data/posed not present")
def test_the_real_posed_scenes_read():
    pairs, stats = datasets.read_posed_pairs(SHARED_POSED)
    assert stats["scenes"]["hololens_room"] == 40 and stats["scenes"]["fox"] == 40
    assert stats["pairs_missing_images"] == 0
    for p in pairs:
        assert np.isfinite(p.T_0to1).all() and np.isfinite(p.K0).all()
        assert np.linalg.norm(p.T_0to1[:3, 3]) > 0
