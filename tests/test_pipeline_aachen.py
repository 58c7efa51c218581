"""The aachen and localize jobs (sgformer_hloc.aachen, sgformer_hloc.localization): rendered town
square end to end, the Aachen v1.0 subset, NVM conversion, submission validation, bad inputs."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pycolmap
import pytest

from sgformer_hloc import aachen, localization, matchers, matching, synthetic
from sgformer_hloc.errors import LocalizationError, SubmissionError

from conftest import load_job

A = load_job("aachen")
L = load_job("localize")

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SUBSET = SHARED / "aachen_subset"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """8 db views on a 120 deg arc, 3 day + 3 night queries, 320x240."""
    root = tmp_path_factory.mktemp("town")
    return synthetic.write_aachen_dataset(root, num_db=8, num_day=3, num_night=3, image_size=(320, 240),
                                          db_arc_deg=120, seed=0)


def run_world(world, out, matcher="sift", **kw):
    kw.setdefault("num_covis", 7)
    kw.setdefault("num_loc", 5)
    setup = kw.pop("setup", None) or matching.matching_setup(matcher, "sgformer_aachen", kw.pop("weights", "demo"),
                                                             kw.pop("preset", None))
    return A.main(world["root"], out, query_pairs=world["retrieval_pairs"],
                  ground_truth=world["ground_truth"], setup=setup, **kw)


def recall_at(report, cond, threshold=(0.5, 5.0)):
    ev = report["evaluation"][cond]
    return ev["recall"][[tuple(t) for t in ev["thresholds"]].index(threshold)]


# ---------------------------------------------------------------------------------------------
# end to end on the rendered world


def test_end_to_end_sift(world, tmp_path):
    out = tmp_path / "sift"
    report = run_world(world, out)
    assert report["version"] == "1.1"
    assert report["reference"]["num_points3D"] >= 100  # triangulated from the known poses
    assert report["reference"]["num_reg_images"] == 8
    assert report["num_localized"] >= 4
    assert recall_at(report, "day") >= 2 / 3
    sub = Path(report["submission"])
    assert sub.name == "Aachen-v1.1_sift_covisibility10-top5.txt"
    lines = sub.read_text().splitlines()
    assert len(lines) == report["num_localized"]  # failures are not filled unless asked
    assert all("/" not in line.split()[0] for line in lines)
    saved = json.loads(Path(report["report_path"]).read_text())
    assert saved["failed"] == report["failed"] and saved["num_failed"] == len(report["failed"])
    assert set(saved["queries"]) == {n for n in world["gt_poses"]}
    # rerun: matches and triangulation reused, same poses
    again = run_world(world, out)
    assert again["reference"]["reused"]
    assert Path(again["submission"]).read_text() == "\n".join(lines) + "\n"
    # --fill-failed: every query gets a line, the failed ones with their best db image's pose
    filled = run_world(world, out, fill_failed=True)
    assert len(Path(filled["submission"]).read_text().splitlines()) == 6
    assert filled["filled"] == filled["failed"]
    localization.validate_submission(filled["submission"], list(world["gt_poses"]))
    # the localize job on the triangulated model with its own features / matches (no rebuild)
    given = L.main(report["reference_model"], world["images"], str(world["root"] / aachen.QUERY_GLOB),
                   out, world["retrieval_pairs"], features=report["reference_features"],
                   matches=report["reference_matches"], num_loc=5, ground_truth=world["ground_truth"],
                   setup=matching.matching_setup("sift"), results_name="given")
    assert given["reference"]["given"] and given["num_localized"] == report["num_localized"]
    assert given["evaluation"]["all"]["recall"] == report["evaluation"]["all"]["recall"]


def test_localize_cli(world, tmp_path, capsys):
    argv = ["--reference", str(world["model"]), "--images", str(world["images"]),
            "--queries", str(world["root"] / aachen.QUERY_GLOB), "--outputs", str(tmp_path), "--matcher", "sift",
            "--num-covis", "7", "--query-pairs", str(world["retrieval_pairs"]), "--num-loc", "5",
            "--ground-truth", str(world["ground_truth"]), "--thresholds", "paper"]
    report = L.cli(argv)
    printed = capsys.readouterr().out
    assert "| sift | night |" in printed and "1 m, 10 deg" in printed
    assert report["num_localized"] >= 4


@pytest.mark.skipif(not matchers.DEMO_WEIGHTS.is_file(), reason="sgformer_hloc/weights/demo.pt not trained yet")
def test_shipped_weights_localize_day_and_night(tmp_path_factory):
    # 10 queries per condition, so that one hard query does not decide the percentage (with 5 day
    # queries of a 10-view world the demo weights got 4/5 = 80%, the miss at 0.59 m)
    root = tmp_path_factory.mktemp("town_weights")
    w = synthetic.write_aachen_dataset(root, num_db=12, num_day=10, num_night=10, image_size=(320, 240),
                                       db_arc_deg=180, seed=1)
    kw = {"num_covis": 4, "num_loc": 3}
    sg = run_world(w, root / "out_sgformer", "sgformer", **kw)
    sift = run_world(w, root / "out_sift", "sift", **kw)
    assert sg["reference"]["num_points3D"] > 0
    assert recall_at(sg, "day") >= 0.9
    assert recall_at(sg, "night") >= 0.7
    for cond in ("day", "night"):
        assert recall_at(sg, cond) >= recall_at(sift, cond)


# ---------------------------------------------------------------------------------------------
# Aachen v1.0 layout (real subset: NVM, no database_intrinsics.txt, queries without GT)


@pytest.mark.skipif(not SUBSET.is_dir(), reason="../shared/data/aachen_subset is absent")
def test_aachen_v10_subset(tmp_path, caplog):
    setup = matching.matching_setup("sift", resize_max=480)
    with caplog.at_level(logging.WARNING):
        report = A.main(SUBSET, tmp_path, fill_failed=True, num_covis=2, num_retrieved=2, setup=setup)
    assert report["version"] == "1.0"
    assert any("database_intrinsics.txt" in r.message for r in caplog.records)
    queries = localization.read_queries(SUBSET / "queries" / "day_time_queries_with_intrinsics.txt")
    sub = Path(report["submission"])
    assert localization.validate_submission(sub, queries.names) == len(queries.names) == 4
    assert report["num_localized"] + report["num_failed"] == 4
    assert sorted(report["filled"]) == sorted(report["failed"])
    rec = pycolmap.Reconstruction(str(tmp_path / "sfm_nvm"))
    assert rec.num_reg_images() == 3 and rec.num_points3D() == 5


@pytest.mark.skipif(not SUBSET.is_dir(), reason="../shared/data/aachen_subset is absent")
def test_nvm_with_two_models(tmp_path, caplog):
    nvm = SUBSET / "3D-models" / "aachen_two_parts.nvm"
    models = aachen.read_nvm(nvm)
    assert [len(m.cameras) for m in models] == [2, 1] and [len(m.points) for m in models] == [3, 2]
    with caplog.at_level(logging.WARNING):
        rec = aachen.colmap_from_nvm(nvm, SUBSET / "images_upright", tmp_path)
    assert "keeping the largest" in caplog.text and "db/1135.jpg" in caplog.text
    assert sorted(im.name for im in rec.images.values()) == ["db/1045.jpg", "db/4446.jpg"]
    cam = models[0].cameras[0]
    image = rec.find_image_with_name(cam.name)
    np.testing.assert_allclose(image.projection_center(), cam.center, atol=1e-6)  # t = -R c


# ---------------------------------------------------------------------------------------------
# submission format


def test_validate_submission(tmp_path):
    good = tmp_path / "good.txt"
    good.write_text("a.jpg 1 0 0 0 1 2 3\nb.jpg 0.5 0.5 0.5 0.5 0 0 0\n")
    assert localization.validate_submission(good, ["query/day/x/a.jpg", "query/night/y/b.jpg"]) == 2
    bad = tmp_path / "bad.txt"
    bad.write_text("day/a.jpg 1 0 0 0 1 2 3\na.jpg 2 0 0 0 1 2 3\nc.jpg 1 0 0 0 1 2\nd.jpg 1 0 0 0 nan 0 0\n")
    with pytest.raises(SubmissionError) as err:
        localization.validate_submission(bad, ["query/a.jpg", "query/b.jpg"])
    text = str(err.value)
    for part in ("is a path", "norm 2.0", "7 fields", "d.jpg is not a listed query", "non-finite",
                 "1 listed queries have no line: ['b.jpg']"):
        assert part in text, part
    assert localization.validate_submission(good.with_name("good.txt"), ["a.jpg", "b.jpg", "z.jpg"],
                                            allow_missing=["z.jpg"]) == 2


# ---------------------------------------------------------------------------------------------
# bad inputs: clear messages naming the files


def test_wrong_layout(tmp_path, capsys):
    (tmp_path / "images").mkdir()
    with pytest.raises(aachen.AachenLayoutError) as err:
        aachen.detect_version(tmp_path)
    assert "images_upright/" in str(err.value) and "aachen_v_1_1" in str(err.value) and "images/" in str(err.value)
    with pytest.raises(SystemExit) as exit_:
        A.cli(["--dataset", str(tmp_path), "--outputs", str(tmp_path / "out"), "--matcher", "sift"])
    assert "aachen: error:" in str(exit_.value) and str(tmp_path) in str(exit_.value)


def test_query_list_with_missing_images(world, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(world["root"] / "queries", root / "queries")
    (root / "3D-models").symlink_to(world["root"] / "3D-models")
    (root / "images_upright").symlink_to(world["images"])
    qfile = root / "queries" / "night_time_queries_with_intrinsics.txt"
    qfile.write_text(qfile.read_text() + "query/night/synth_phone/gone.jpg SIMPLE_RADIAL 320 240 280 160 120 0\n")
    with pytest.raises(LocalizationError) as err:
        A.main(root, tmp_path / "out", setup=matching.matching_setup("sift"))
    assert "gone.jpg" in str(err.value) and str(qfile) in str(err.value)


def test_query_list_format_errors(tmp_path):
    q = tmp_path / "q.txt"
    q.write_text("a.jpg SIMPLE_RADIAL 100 100 50 50 50\nb.jpg NOPE 100 100 1 2 3\nc.jpg\n"
                 "d.jpg PINHOLE 100 100 1 1 50 50\nd.jpg PINHOLE 100 100 1 1 50 50\n")
    with pytest.raises(LocalizationError) as err:
        localization.read_queries(q)
    text = str(err.value)
    assert f"{q}:1: SIMPLE_RADIAL takes 4 parameters, got 3" in text
    assert f"{q}:2: unknown camera model" in text and f"{q}:3:" in text and f"{q}:5: duplicate" in text


def test_model_without_registered_images(tmp_path):
    pycolmap.Reconstruction().write(str(tmp_path))
    with pytest.raises(LocalizationError, match="no registered images"):
        localization.load_model(tmp_path)
    with pytest.raises(LocalizationError, match="does not exist"):
        localization.load_model(tmp_path / "nope")


def test_pairs_naming_images_absent_from_model(world, tmp_path):
    pairs = tmp_path / "pairs-query-netvlad5.txt"
    pairs.write_text("query/day/synth_phone/day_0000.jpg db/0001.jpg\n"
                     "query/day/synth_phone/day_0000.jpg db/9999.jpg\n")
    with pytest.raises(LocalizationError) as err:
        L.main(world["model"], world["images"], str(world["root"] / aachen.QUERY_GLOB), tmp_path / "out",
               pairs, setup=matching.matching_setup("sift"))
    assert str(pairs) in str(err.value) and "db/9999.jpg" in str(err.value)
    assert not (tmp_path / "out" / "feats_matches-sift_aachen.h5").exists()  # nothing was matched


def test_missing_demo_weights_message(monkeypatch, tmp_path):
    monkeypatch.setattr(matchers, "DEMO_WEIGHTS", tmp_path / "weights" / "demo.pt")
    with pytest.raises(LocalizationError) as err:
        matching.matching_setup("sgformer")
    assert str(tmp_path / "weights" / "demo.pt") in str(err.value)
    assert "--weights PATH" in str(err.value) and "--preset tiny" in str(err.value)
