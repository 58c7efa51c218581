"""The MegaDepth-1500 job: generated scenes in LoFTR's layout, the protocol on exact matches, the
cache, missing images, the real 1500-pair index and the real sample pair (both skip when
../shared/data is absent)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import load_job

from sgformer_hloc import geometry as geo
from sgformer_hloc import datasets, matchers
from sgformer_hloc import synthetic as S
from sgformer_hloc.errors import DatasetError

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "megadepth_sample"
INDEX_1500 = SHARED / "loftr_megadepth_test_1500_scene_info"

megadepth = load_job("megadepth")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("megadepth")
    info = S.write_megadepth_dataset(root, num_images=6, image_size=(160, 120), pairs_per_bin=3, seed=0)
    return info


def test_job_writes_results_table_and_figures(dataset, tmp_path):
    out = megadepth.main(dataset["root"], tmp_path / "out", "sgformer@tiny,sift", match_threshold=0.0)
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    n = res["dataset_stats"]["unique_pairs"]
    assert n >= 2 and res["dataset_stats"]["pairs_with_images"] == n and res["dataset_stats"]["evaluated_pairs"] == n
    assert [m["spec"] for m in res["methods"]] == ["sgformer@tiny", "sift"]
    assert res["conf"]["resize_max"] == 832 and res["sgformer_hloc_version"]
    for label, r in res["results"].items():
        assert set(r["auc"]) == {"5", "10", "20"} and all(0 <= v <= 100 for v in r["auc"].values())
        assert r["auc"]["5"] <= r["auc"]["10"] <= r["auc"]["20"]
        assert 0 <= r["acc"] <= 1 and r["num_pairs"] == n and len(r["per_pair"]) == n
        if r["pairs_without_matches"] < n:
            assert r["mre"] > 0 and r["var"] >= 0
    assert res["results"]["sift"]["acc"] > 0.3
    table = out["table"]
    assert "| sgformer@tiny |" in table and "| sift |" in table
    assert "| SGFormer (paper) | 52.2 | 68.9 | 81.0 | 0.982 | 1.433e-04 | 2.278e-05 |" in table
    assert f"Evaluated {n} of {n} listed pairs" in table
    assert (tmp_path / "out" / "results.md").read_text().strip() == table.strip()
    for fig in ("pose_error_curve.png", "matches.png"):
        assert (tmp_path / "out" / fig).stat().st_size > 1000


def test_protocol_on_exact_matches(dataset):
    """Depth-warped grid points (exact correspondences) give ~0 pose error, epipolar error and
    full precision: the hloc -> COLMAP frame shift and the protocol are consistent."""

    pairs, _ = datasets.read_megadepth_pairs(dataset["root"])
    pair = max(pairs, key=lambda p: p.overlap)
    import h5py

    depths = []
    for path in (pair.depth0, pair.depth1):
        with h5py.File(path) as f:
            depths.append(f["depth"][()])
    ys, xs = np.mgrid[4:120:6, 4:160:6]
    k0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    k1, valid = geo.warp_points_depth(k0, depths[0], pair.K0, pair.K1, pair.T_0to1, depths[1])
    assert valid.sum() > 50
    ev = megadepth.evaluate_pair({"keypoints0": k0[valid], "keypoints1": k1[valid]}, pair)
    assert ev["pose_error"] < 1.0 and ev["precision"] == 1.0 and ev["mre"] < 1e-6
    shifted = megadepth.evaluate_pair({"keypoints0": k0[valid], "keypoints1": k1[valid] + 3.0}, pair)
    assert shifted["mre"] > 100 * ev["mre"]
    none = megadepth.evaluate_pair({"keypoints0": np.zeros((0, 2)), "keypoints1": np.zeros((0, 2))}, pair)
    assert math.isinf(none["pose_error"]) and none["precision"] == 0 and math.isnan(none["mre"])
    agg = megadepth.aggregate({"a": ev, "b": none})
    assert agg["auc"]["5"] > 0 and agg["acc"] == pytest.approx(0.5) and agg["mre"] == pytest.approx(ev["mre"])
    assert agg["pairs_without_matches"] == 1 and agg["pose_failures"] == 1


def test_cache_and_missing_images(dataset, tmp_path):
    import shutil

    root = tmp_path / "md"
    shutil.copytree(dataset["root"], root)
    pairs, stats = datasets.read_megadepth_pairs(root)
    victim = pairs[0].key[0]
    (root / victim).unlink()
    expected_missing = sum(victim in p.key for p in pairs)
    first = megadepth.main(root, tmp_path / "out", "sift")
    assert first["stats"]["pairs_missing_images"] == expected_missing
    assert first["stats"]["evaluated_pairs"] == len(pairs) - expected_missing
    assert first["runs"] == {"sift": {"computed": len(pairs) - expected_missing, "cached": 0}}
    second = megadepth.main(root, tmp_path / "out", "sift,sgformer@tiny", match_threshold=0.0)
    assert second["runs"]["sift"] == {"computed": 0, "cached": len(pairs) - expected_missing}
    assert second["runs"]["sgformer@tiny"]["computed"] == len(pairs) - expected_missing
    assert second["results"]["sift"]["auc"] == first["results"]["sift"]["auc"]
    assert f"({expected_missing} skipped: images missing)" in second["table"]


def test_dataset_errors(dataset, tmp_path):
    with pytest.raises(DatasetError, match="megadepth_test_1500.txt"):
        megadepth.main(tmp_path, tmp_path / "o", "sift")
    index = tmp_path / "index"
    index.mkdir()
    (index / "megadepth_test_1500.txt").write_text("9000_0.3_0.5\n0015_0.1_0.3")
    with pytest.raises(DatasetError, match="missing from .*9000_0.3_0.5.npz, 0015_0.1_0.3.npz"):
        megadepth.main(dataset["root"], tmp_path / "o", "sift", scene_info=index)
    np.save(index / "bad.npy", np.zeros(3))
    (index / "bad.npy").rename(index / "bad.npz")
    with pytest.raises(DatasetError, match="bad.npz"):
        megadepth.main(dataset["root"], tmp_path / "o", "sift", scene_info=index / "bad.npz")
    with pytest.raises(DatasetError, match="none of the .* listed pairs"):
        megadepth.main(tmp_path, tmp_path / "o", "sift", scene_info=dataset["index_dir"])
    with pytest.raises(SystemExit, match="megadepth: error: .*megadepth_test_1500.txt"):
        megadepth.cli(["--dataset", str(tmp_path), "--outputs", str(tmp_path / "o"), "--methods", "sift"])


def test_cli(dataset, tmp_path, capsys):
    megadepth.cli(["--dataset", str(dataset["root"]), "--outputs", str(tmp_path / "o"), "--methods", "sift",
                   "--max-pairs", "2", "--figure-pairs", "1", "--quiet"])
    assert "| sift |" in capsys.readouterr().out
    with pytest.raises(SystemExit) as info:
        megadepth.cli(["--help"])
    assert info.value.code == 0 and "longest side 832" in capsys.readouterr().out.lower()


@pytest.mark.skipif(not INDEX_1500.is_dir(), reason="../shared/data/megadepth_sample absent")
def test_real_1500_index(tmp_path):
    pairs, stats = datasets.read_megadepth_pairs(INDEX_1500)
    assert stats["listed_pairs"] == 1500 and stats["unique_pairs"] == 1500
    assert stats["scenes"] == ["0015_0.1_0.3", "0015_0.3_0.5", "0022_0.1_0.3", "0022_0.3_0.5", "0022_0.5_0.7"]
    assert sum(p.scene.startswith("0015") for p in pairs) == 600
    assert len({k for p in pairs for k in p.key}) == 806
    assert stats["pairs_with_images"] == 0  # the index ships without its images
    first = [p for p in pairs if p.scene == "0022_0.1_0.3"][0]
    assert first.key[0].startswith("Undistorted_SfM/0022/images/")
    assert first.overlap == pytest.approx(0.128, abs=1e-3)
    assert np.linalg.det(first.T_0to1[:3, :3]) == pytest.approx(1.0)
    with pytest.raises(DatasetError, match="none of the 1500 listed pairs"):
        megadepth.main(SHARED, tmp_path / "o", "sift")


@pytest.mark.skipif(not (SHARED / "sample.npz").is_file(), reason="../shared/data/megadepth_sample absent")
def test_real_sample_pair(tmp_path):
    """The one real pair with its images (pair_infos[0] of sample.npz; image_paths are bare file
    names next to it). Longest side 320 here to keep the test short; the protocol default is 832."""

    out = megadepth.main(SHARED, tmp_path / "out", "sgformer@tiny,sift", scene_info=SHARED / "sample.npz",
                         resize_max=320, match_threshold=0.0)
    stats = out["stats"]
    assert stats["listed_pairs"] == 601 and stats["pairs_with_images"] == 1 and stats["pairs_missing_images"] == 600
    sift = out["results"]["sift"]
    (pair, r), = sift["per_pair"].items()
    assert pair == "5122787062_7ef463a806_o.jpg 8583256543_96562c14f2_o.jpg"
    assert r["num_matches"] > 20 and r["pose_error"] < 10.0  # real images: SIFT recovers the pose
    assert set(out["results"]) == {"sgformer@tiny", "sift"}
    assert "Evaluated 1 of 601 listed pairs (600 skipped: images missing)" in out["table"]
    assert (tmp_path / "out" / "matches.png").is_file()


@pytest.mark.skipif(not matchers.DEMO_WEIGHTS.is_file(), reason="shipped SGFormer weights not trained yet")
def test_default_sgformer_spec(dataset, tmp_path):
    out = megadepth.main(dataset["root"], tmp_path / "out", "sgformer,sift", max_pairs=2)
    assert set(out["results"]) == {"sgformer", "sift"}
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    assert res["methods"][0]["weights_sha256"] == matchers.file_sha256(matchers.DEMO_WEIGHTS)
