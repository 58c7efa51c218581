"""Localization on posed scenes: the posed_to_aachen converter, the inlier rule, the submission's
name (retrieval count used) and the score_localization scorer, on a generated scene with exact
poses (sgformer_hloc.synthetic.write_posed_scene) and on hand-made poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pycolmap
import pytest

from sgformer_hloc import aachen, colmap, datasets, localization, matching, synthetic
from sgformer_hloc import geometry as geo
from sgformer_hloc import metrics as M
from sgformer_hloc.errors import DatasetError, LocalizationError

from conftest import load_job

A = load_job("aachen")
P2A = load_job("posed_to_aachen")
S = load_job("score_localization")

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def posed(tmp_path_factory):
    """A generated posed scene (synthetic.write_posed_scene: 12 scattered views, 320x240, exact
    poses) and its Aachen-layout conversion."""
    root = tmp_path_factory.mktemp("posed")
    scene = synthetic.write_posed_scene(root / "scene", num_images=12, image_size=(320, 240), seed=0)
    facts = aachen.posed_to_aachen(scene["folder"], root / "aachen", units="metric")
    return {"scene": scene, "facts": facts, "root": root / "aachen"}


def write_ring_scene(folder: Path, num: int = 9, seed: int = 0) -> Path:
    """A posed scene of the rendered town square: ``num`` views 10 deg apart on an arc, looking at
    the facades (a sequence, as a video gives), exact poses. The split rule (every second view by
    sorted name) makes the 1st, 3rd, ... db images, so every query sits between two of them."""
    rng = np.random.default_rng(seed)
    world = synthetic.town_square(int(rng.integers(2**31)))
    cams = synthetic.ring_cameras(rng, num, 6.0, (320, 240), arc_deg=10.0 * (num - 1), prefix="v")
    opencv = np.eye(3) - np.array([[0, 0, geo.HLOC_TO_COLMAP], [0, 0, geo.HLOC_TO_COLMAP], [0, 0, 0]])
    posed = {}
    for cam in cams:
        image = synthetic.render(world, cam, synthetic.Lighting.day(rng, 0.3)).image
        synthetic.write_image(folder / datasets.POSED_IMAGES / f"{cam.name}.jpg", image)
        posed[f"{cam.name}.jpg"] = (opencv @ cam.K, cam.T_w2c)  # the format's K is OpenCV's frame
    return datasets.write_posed_scene(folder, posed, [("v0000.jpg", "v0001.jpg")])


@pytest.fixture(scope="module")
def ring(tmp_path_factory):
    """The ring scene converted (5 db images, 4 queries), then the aachen job with SIFT and the
    built-in retrieval asked for 50 db images."""
    root = tmp_path_factory.mktemp("ring")
    aachen.posed_to_aachen(write_ring_scene(root / "scene"), root / "aachen", units="metric")
    report = A.main(root / "aachen", root / "out", "1.1", num_covis=5, num_retrieved=50,
                    setup=matching.matching_setup("sift"))
    return {"root": root / "aachen", "out": root / "out", "report": report}


# ---------------------------------------------------------------------------------------------
# the converter


def test_posed_to_aachen_layout(posed):
    scene, facts, root = posed["scene"], posed["facts"], posed["root"]
    cams = datasets.read_posed_cameras(scene["folder"] / datasets.POSED_CAMERAS)
    order = sorted(cams)
    db, queries = order[0::2], order[1::2]  # the split rule: every second view by sorted name
    assert facts["db"] == [f"db/{n}" for n in db] and len(queries) == facts["num_queries"] == 6
    assert aachen.detect_version(root) == "1.1"
    rec = pycolmap.Reconstruction(str(root / aachen.V11_MODEL))
    assert (root / aachen.V11_MODEL / "images.txt").is_file()  # a text model ...
    assert rec.num_points3D() == 0 and rec.num_reg_images() == 6  # ... of the db views, without points
    for n in db:
        image = rec.find_image_with_name(f"db/{n}")
        T = np.eye(4)
        T[:3] = image.cam_from_world().matrix()
        np.testing.assert_allclose(T, cams[n][1], atol=1e-9)
        cam = rec.cameras[image.camera_id]
        K = cams[n][0]
        np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])  # COLMAP frame
        assert (cam.width, cam.height) == (320, 240)
    q = localization.read_queries(root / "queries" / "day_time_queries_with_intrinsics.txt")
    assert q.names == [f"{aachen.POSED_QUERY_FOLDER}/{n}" for n in queries]
    assert all((root / "images_upright" / n).is_file() for n in q.names)
    # the true query poses sit aside: not in queries/ (the job's glob), keyed by file name
    assert not list(root.glob(aachen.QUERY_GLOB.replace("*_time_queries_with_intrinsics", "*pose*")))
    gt = M.read_pose_file(root / aachen.POSED_GROUND_TRUTH)
    assert sorted(gt) == sorted(queries)
    for n in queries:
        np.testing.assert_allclose(gt[n], cams[n][1], atol=1e-9)
    saved = aachen.read_conversion(root)
    assert saved["units"] == "metric" and saved["num_db"] == 6 and "sorted by name" in saved["split"]


def test_posed_to_aachen_refusals(posed, tmp_path):
    with pytest.raises(DatasetError, match="not empty"):
        aachen.posed_to_aachen(posed["scene"]["folder"], posed["root"])
    with pytest.raises(DatasetError, match="not a posed scene"):
        aachen.posed_to_aachen(tmp_path, tmp_path / "out")
    with pytest.raises(DatasetError, match="units"):
        aachen.posed_to_aachen(posed["scene"]["folder"], tmp_path / "out", units="feet")


def test_posed_to_aachen_cli(posed, tmp_path, capsys):
    facts = P2A.cli(["--scene", str(posed["scene"]["folder"]), "--out", str(tmp_path / "ds"), "--link"])
    assert facts["units"] == "arbitrary" and (tmp_path / "ds" / "images_upright" / facts["db"][0]).is_symlink()
    assert "6 db images, 6 day queries" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------
# localization of the converted scene and its score


def test_posed_scene_localized_exactly(ring):
    report = ring["report"]
    # the submission's name carries the retrieval count used: 50 asked, 5 db images
    assert Path(report["submission"]).name == "Aachen-v1.1_sift_vlad5.txt"
    assert report["settings"]["num_retrieved"] == 50 and report["settings"]["num_retrieved_used"] == 5
    assert report["settings"]["query_pairs"] == "built-in retrieval (vlad, top 5)"
    # the plan was counted before matching; SIFT's conf carries no SGFormer threshold
    plan = report["matching_plan"]
    assert plan["query_pairs"] == 20 and plan["pairs_to_match"] == plan["db_pairs"] + 20
    assert plan["seconds_per_pair"] > 0 and plan["estimated_matching_s"] > 0
    assert report["settings"]["conf"]["model"].get("match_threshold") is None
    assert report["settings"]["min_inliers"] == localization.MIN_INLIERS
    scored = S.main([report["submission"]], ring["root"])["scores"]["Aachen-v1.1_sift_vlad5"]
    assert scored["units"] == "metric" and scored["scale"] == 1.0
    assert scored["num_queries"] == 4 and scored["num_failed"] == 0, scored["failed"]
    assert scored["recall"][0] == 1.0  # every query within (0.25 m, 2 deg)
    assert all(r["num_inliers"] >= localization.MIN_INLIERS for r in scored["queries"].values())
    assert Path(report["submission"]).with_name("Aachen-v1.1_sift_vlad5_score.json").is_file()


def test_wrong_poses_become_failures(posed, tmp_path):
    """The scattered views: some queries see no db view, RANSAC still returns poses (tens of metres
    off, a few inliers). Without the rule they are submitted; with it they are failures, and every
    localized query is right."""
    setup = matching.matching_setup("sift")
    before = A.main(posed["root"], tmp_path, "1.1", num_covis=5, num_retrieved=6, setup=setup,
                    min_inliers=0, min_inlier_ratio=0, estimate=False)
    gt = posed["root"] / aachen.POSED_GROUND_TRUTH
    b = aachen.score_submission(before["submission"], gt)
    wrong = sorted(n for n, r in b["queries"].items() if r["dt"] > 5 or r["dR"] > 10)
    assert before["num_failed"] == 0 and wrong  # every pose counted, some far off
    assert all(b["queries"][n]["num_inliers"] < localization.MIN_INLIERS for n in wrong)
    after = A.main(posed["root"], tmp_path, "1.1", num_covis=5, num_retrieved=6, setup=setup, estimate=False)
    a = aachen.score_submission(after["submission"], gt)
    assert sorted(Path(n).name for n in after["rejected"]) == wrong and after["num_localized"] >= 2
    assert a["failed"] == wrong and a["recall"][0] == b["recall"][0]  # recall at (0.25 m, 2 deg) kept
    assert all(r["dt"] < 0.25 and r["dR"] < 2 for r in a["queries"].values() if r["localized"])
    assert all("unsupported pose" in after["queries"][n]["reason"] for n in after["rejected"])


def test_unsupported_poses_are_failures(ring):
    # the same matches, an inlier rule no pose passes: every query fails, none is submitted ...
    root, out = ring["root"], ring["out"]
    strict = A.main(root, out, "1.1", num_covis=5, num_retrieved=50, min_inliers=10**6,
                    setup=matching.matching_setup("sift"), estimate=False)
    assert strict["num_localized"] == 0 and strict["num_failed"] == strict["num_rejected"] == 4
    assert Path(strict["submission"]).read_text() == ""
    saved = json.loads(Path(strict["report_path"]).read_text())
    assert saved["rejected"] == strict["failed"] and "rejected_cam_from_world" in saved["queries"][strict["failed"][0]]
    scored = aachen.score_submission(strict["submission"], root / aachen.POSED_GROUND_TRUTH)
    assert scored["num_failed"] == 4 and scored["recall"] == [0.0, 0.0, 0.0]
    # ... unless --fill-failed: then each gets its best retrieved db image's pose, still a failure
    filled = A.main(root, out, "1.1", num_covis=5, num_retrieved=50, min_inliers=10**6,
                    fill_failed=True, setup=matching.matching_setup("sift"), estimate=False)
    assert len(Path(filled["submission"]).read_text().splitlines()) == 4
    scored = aachen.score_submission(filled["submission"], root / aachen.POSED_GROUND_TRUTH)
    assert scored["num_failed"] == 4 and all(r["filled_from"] for r in scored["queries"].values())


# ---------------------------------------------------------------------------------------------
# the inlier rule


def test_pose_support_rule():
    assert localization.pose_support(100, 150) is None
    assert localization.pose_support(localization.MIN_INLIERS, localization.MIN_INLIERS) is None
    few = localization.pose_support(localization.MIN_INLIERS - 1, localization.MIN_INLIERS - 1)
    assert few and f"< {localization.MIN_INLIERS}" in few
    low = localization.pose_support(40, 1000)
    assert low and "inlier ratio 0.04" in low
    assert localization.pose_support(3, 4, 0, 0) is None  # turned off: any RANSAC pose counts (hloc)


def test_wrong_pose_with_few_inliers_is_rejected():
    """RANSAC returns a pose for 6 consistent correspondences among 300 outliers; the rule refuses
    it, and accepts the pose of 200 consistent ones."""
    rng = np.random.default_rng(0)
    K = geo.intrinsics_matrix(300.0, 300.0, 160.0, 120.0)
    camera = pycolmap.Camera(model="PINHOLE", width=320, height=240, params=[300.0, 300.0, 160.0, 120.0])
    T = geo.pose_matrix(geo.rotation_about_axis([0, 1, 0], 10.0), np.array([0.2, -0.1, 0.5]))

    def projected(n):
        xyz = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(4, 8, n)]
        world = geo.transform_points(geo.invert_pose(T), xyz)
        uv, _ = geo.project(xyz, K)
        return uv, world

    uv, world = projected(6)
    out_uv = rng.uniform([0, 0], [320, 240], (300, 2))
    out_xyz = rng.uniform(-5, 5, (300, 3)) + [0, 0, 8]
    p2d, p3d = np.r_[uv, out_uv], np.r_[world, out_xyz]
    ret = colmap.localize(None, camera, p2d, p3d, 12.0, estimation={"ransac": {"random_seed": 0}})
    assert ret is not None  # pycolmap gives a pose ...
    why = localization.pose_support(int(ret["num_inliers"]), len(p2d))
    assert why is not None and "unsupported pose" in why  # ... that is not a localization
    uv, world = projected(200)
    p2d, p3d = np.r_[uv, out_uv[:50]], np.r_[world, out_xyz[:50]]
    ret = colmap.localize(None, camera, p2d, p3d, 12.0, estimation={"ransac": {"random_seed": 0}})
    assert localization.pose_support(int(ret["num_inliers"]), len(p2d)) is None


# ---------------------------------------------------------------------------------------------
# names and scores


def test_retrieval_tag_counts_used():
    assert localization.retrieval_tag(None, None, "vlad", 25) == "vlad25"
    assert localization.retrieval_tag(Path("x/pairs-query-netvlad50.txt"), 5, "vlad", 5) == "netvlad50-top5"
    assert localization.retrieval_tag(Path("pairs-query-netvlad50.txt"), None, "vlad", 50) == "netvlad50"


def test_score_submission_failures_and_scaled_thresholds(tmp_path):
    def pose(angle, t):
        return geo.pose_matrix(geo.rotation_about_axis([0, 0, 1], angle), np.asarray(t, float))

    gt = {"a.png": pose(0, [0, 0, 0]), "b.png": pose(0, [1, 0, 0]), "c.png": pose(0, [2, 0, 0]),
          "d.png": pose(30, [0, 0, 0])}
    M.write_pose_file(tmp_path / "gt.txt", gt)
    est = {"a.png": pose(1.0, [0.1, 0, 0]), "b.png": pose(0, [1.4, 0, 0]), "d.png": pose(180, [9, 0, 0])}
    M.write_pose_file(tmp_path / "sub.txt", est)
    r = aachen.score_submission(tmp_path / "sub.txt", tmp_path / "gt.txt")
    assert r["num_queries"] == 4 and r["failed"] == ["c.png"] and r["num_localized"] == 3
    assert r["recall"] == [0.25, 0.5, 0.5]  # a; a, b; not d (150 deg), not c (missing)
    assert r["queries"]["d.png"]["dR"] == pytest.approx(150.0, abs=1e-6)
    assert r["queries"]["b.png"]["dt"] == pytest.approx(0.4, abs=1e-9)
    # arbitrary units, scene size 6 (2 x the 3 m reference): thresholds x 2, b (0.4 < 0.5) passes all three
    r = aachen.score_submission(tmp_path / "sub.txt", tmp_path / "gt.txt", units="arbitrary", size=6.0)
    assert r["scale"] == pytest.approx(6.0 / aachen.SCENE_SIZE_REFERENCE_M)
    assert r["thresholds_used"][0] == pytest.approx((0.5, 2.0)) and r["recall"] == [0.5, 0.5, 0.5]
    with pytest.raises(LocalizationError, match="size"):
        aachen.score_submission(tmp_path / "sub.txt", tmp_path / "gt.txt", units="arbitrary")
    # the scene size: median distance between camera centres
    assert aachen.scene_size(gt) == pytest.approx(np.median([1, 2, 0, 1, 1, 2]))


def test_score_cli(posed, tmp_path, capsys):
    gt = M.read_pose_file(posed["root"] / aachen.POSED_GROUND_TRUTH)
    names = sorted(gt)
    M.write_pose_file(tmp_path / "sub.txt", {n: gt[n] for n in names[1:]})
    out = S.cli(["--dataset", str(posed["root"]), "--submission", str(tmp_path / "sub.txt"), "--units", "arbitrary"])
    printed = capsys.readouterr().out
    r = out["scores"]["sub"]
    assert r["failed"] == [f"{aachen.POSED_QUERY_FOLDER}/{names[0]}"] and f"failed: {r['failed'][0]}" in printed
    assert r["units"] == "arbitrary" and r["scene_size"] > 0 and "| sub | 6 | 5 / 1 |" in printed
    assert (tmp_path / "sub_score.json").is_file()
