"""The HPatches job on generated sequences in the exact on-disk layout: results, table, figures,
the resize / homography rule, the cache, dataset errors and the CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import load_job

from sgformer_hloc import datasets, evaluation, matchers
from sgformer_hloc import synthetic as S
from sgformer_hloc.errors import DatasetError

hpatches = load_job("hpatches")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("hpatches")
    S.write_hpatches_dataset(root, num_illumination=1, num_viewpoint=1, image_size=(160, 120), seed=3)
    return root


def test_job_writes_results_table_and_figures(dataset, tmp_path):
    out = hpatches.main(dataset, tmp_path / "out", "sgformer@tiny,sift", match_threshold=0.0)
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    assert res["job"] == "hpatches" and res["sgformer_hloc_version"]
    assert res["conf"]["short_side"] == 480 and res["conf"]["num_pairs"] == 10
    methods = {m["spec"]: m for m in res["methods"]}
    assert list(methods) == ["sgformer@tiny", "sift"]
    assert methods["sgformer@tiny"]["dfactor"] == 16 and methods["sift"]["dfactor"] == 8
    assert methods["sgformer@tiny"]["weights_sha256"] is None and methods["sgformer@tiny"]["random_init"]
    assert methods["sgformer@tiny"]["match_threshold"] == 0.0 and methods["sift"]["match_threshold"] == 0.8
    sift = res["results"]["sift"]
    assert sift["num_pairs"] == {"overall": 10, "illumination": 5, "viewpoint": 5}
    assert len(sift["mma"]["overall"]) == 10 and np.all(np.diff(sift["mma"]["overall"]) >= 0)
    assert sift["mma"]["viewpoint"][2] > 0.6  # SIFT on mild synthetic homographies
    for r in res["results"].values():
        assert all(0 <= v <= 1 for s in ("overall", "illumination", "viewpoint") for v in r["mma"][s])
        assert len(r["per_pair"]) == 10
    table = (tmp_path / "out" / "results.md").read_text()
    assert out["table"] in table
    for row in ("| sgformer@tiny |", "| sift |", "| SGFormer (paper) | 0.65 | 0.92 | 0.95 | 0.76 | 0.98 | 0.98 | "
                "0.55 | 0.86 | 0.91 |", "| LoFTR (paper) |"):
        assert row in table
    for fig in ("mma.png", "mma_splits.png", "matches.png"):
        assert (tmp_path / "out" / fig).stat().st_size > 1000
    assert res["paper"]["SGFormer (paper)"]["overall"] == [0.65, 0.92, 0.95]


def test_resize_rule_and_rescaled_homography(dataset, tmp_path):
    """Shorter side 480, sides floored to the multiple; SIFT stays accurate through H' = S2^-1 H S1."""
    import cv2

    big = tmp_path / "big.ppm"
    cv2.imwrite(str(big), np.random.default_rng(0).integers(0, 255, (500, 640, 3), dtype=np.uint8))
    image, scale = hpatches.load_resized(big, 480, 16)
    assert image.shape == (480, 608)  # 640 * 480 / 500 = 614.4 -> 614 -> floor 16 -> 608
    np.testing.assert_allclose(scale, [640 / 608, 500 / 480])
    assert hpatches.load_resized(big, 480, 8)[0].shape == (480, 608)
    assert hpatches.load_resized(big, 480, 1)[0].shape == (480, 614)
    small, _ = hpatches.load_resized(dataset / "v_synth000" / "1.ppm", 480, 16)
    assert small.shape == (112, 160)  # never upscaled; 120 floored to 112
    # the same protocol at a shorter side of 90 (160x120 -> 120x90, floored to 112x80 for sgformer)
    out = hpatches.main(dataset, tmp_path / "out", "sift", short_side=90)
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    pair = res["results"]["sift"]["per_pair"]["v_synth000/1.ppm v_synth000/2.ppm"]
    assert pair["num_matches"] > 10
    mma = out["results"]["sift"]["mma"]["viewpoint"]
    assert mma[2] > 0.6, mma  # would collapse with the unscaled H


def test_cache_rerun_and_added_method(dataset, tmp_path, monkeypatch):
    first = hpatches.main(dataset, tmp_path / "out", "sift")
    assert first["runs"] == {"sift": {"computed": 10, "cached": 0}}
    second = hpatches.main(dataset, tmp_path / "out", "sift,sgformer@tiny", match_threshold=0.0)
    assert second["runs"] == {"sift": {"computed": 0, "cached": 10}, "sgformer@tiny": {"computed": 10, "cached": 0}}
    assert second["results"]["sift"]["mma"] == first["results"]["sift"]["mma"]

    def no_matcher(*args, **kwargs):
        raise AssertionError("a matcher was built although everything is cached")

    monkeypatch.setattr(evaluation, "load_matcher", no_matcher)
    third = hpatches.main(dataset, tmp_path / "out", "sift,sgformer@tiny", match_threshold=0.0)
    assert third["runs"] == {"sift": {"computed": 0, "cached": 10}, "sgformer@tiny": {"computed": 0, "cached": 10}}
    assert third["results"]["sgformer@tiny"]["mma"] == second["results"]["sgformer@tiny"]["mma"]
    assert len(list((tmp_path / "out" / "cache" / "hpatches").glob("*.journal"))) == 2
    monkeypatch.undo()
    # another threshold is another cache entry
    other = hpatches.main(dataset, tmp_path / "out", "sgformer@tiny", match_threshold=0.05)
    assert other["runs"]["sgformer@tiny"]["computed"] == 10


def test_dataset_errors_name_what_is_missing(dataset, tmp_path):
    with pytest.raises(DatasetError, match="i_\\*/ and v_\\*/"):
        hpatches.main(tmp_path, tmp_path / "o", "sift")
    with pytest.raises(DatasetError, match="did you mean"):
        shutil.copytree(dataset / "v_synth000", tmp_path / "release" / "v_synth000")
        hpatches.main(tmp_path, tmp_path / "o", "sift")
    (tmp_path / "release" / "v_synth000" / "H_1_3").unlink()
    (tmp_path / "release" / "v_synth000" / "5.ppm").unlink()
    with pytest.raises(DatasetError, match="v_synth000: missing 5.ppm, H_1_3"):
        hpatches.main(tmp_path / "release", tmp_path / "o", "sift")
    with pytest.raises(matchers.MatcherError, match="Unknown matcher"):
        hpatches.main(dataset, tmp_path / "o", "superglue")


def test_oversized_sequences_are_skipped(dataset, tmp_path):
    root = tmp_path / "hp"
    shutil.copytree(dataset / "v_synth000", root / "v_synth000")
    shutil.copytree(dataset / "v_synth000", root / "v_talent")
    assert [s.name for s in datasets.find_sequences(root)] == ["v_synth000"]
    assert [s.name for s in datasets.find_sequences(root, keep_oversized=True)] == ["v_synth000", "v_talent"]


def test_cli(dataset, tmp_path, capsys):
    hpatches.cli(["--dataset", str(dataset), "--outputs", str(tmp_path / "o"), "--methods", "sift",
                  "--max-sequences", "1", "--quiet"])
    printed = capsys.readouterr().out
    assert "| sift |" in printed and "(paper)" in printed
    with pytest.raises(SystemExit, match="hpatches: error: .*no HPatches sequence folder"):
        hpatches.cli(["--dataset", str(tmp_path / "o"), "--outputs", str(tmp_path / "o2"), "--methods", "sift"])
    with pytest.raises(SystemExit) as info:
        hpatches.cli(["--help"])
    assert info.value.code == 0
    assert "shorter side 480" in capsys.readouterr().out


def test_checkpoint_spec_records_its_sha256(dataset, tmp_path):
    import warnings

    import sgformer_hloc

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = sgformer_hloc.build_model(preset="tiny")
    ckpt = sgformer_hloc.save_checkpoint(tmp_path / "tiny.pt", model)
    out = hpatches.main(dataset, tmp_path / "out", f"sgformer:{ckpt},sift", max_sequences=1, match_threshold=0.0)
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    assert res["methods"][0]["weights_sha256"] == matchers.file_sha256(ckpt)
    assert res["methods"][0]["weights"] == str(ckpt.resolve()) and not res["methods"][0]["random_init"]
    assert f"| sgformer:{ckpt} |" in out["table"]


@pytest.mark.skipif(not matchers.DEMO_WEIGHTS.is_file(), reason="shipped SGFormer weights not trained yet")
def test_default_sgformer_spec(dataset, tmp_path):
    out = hpatches.main(dataset, tmp_path / "out", "sgformer,sift", max_sequences=1)
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    assert res["methods"][0]["weights_sha256"] == matchers.file_sha256(matchers.DEMO_WEIGHTS)
    assert set(out["results"]) == {"sgformer", "sift"}
