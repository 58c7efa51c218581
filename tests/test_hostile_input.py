"""A hostile user's inputs to the data tools and the scorer: nothing is deleted or replaced that the
job did not write, the scorer cannot be fooled, every numeric option is checked where it is parsed,
and every refusal is one line naming the file, line or argument (one test per numbered case of
the issue; the names with spaces end to end are in ``tests/test_names_with_spaces.py``).

Small generated data only (a few rendered views, hand-made pose files), so CI runs them all.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pytest

from sgformer_hloc import aachen, datasets, synthetic
from sgformer_hloc import geometry as geo
from sgformer_hloc import metrics as M
from sgformer_hloc.dense import __main__ as dense_cli
from sgformer_hloc.errors import DatasetError
from sgformer_hloc.train.data import scene as train_scene

from conftest import load_job

AJ = load_job("aachen")
BP = load_job("build_posed")
DM = load_job("demo")
DV = load_job("divergence")
HP = load_job("hpatches")
MD = load_job("megadepth")
P2A = load_job("posed_to_aachen")
PJ = load_job("posed")
Rc = load_job("reconstruct")
SL = load_job("score_localization")

SHARED_FOX = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "posed" / "fox"


def refused(fn, *needles: str) -> str:
    """The one line that ``fn`` (a job's ``cli``) exits with (status 1); it holds ``needles``."""
    with pytest.raises(SystemExit) as exc:
        fn()
    line = str(exc.value.code)
    assert exc.value.code not in (0, None) and "\n" not in line, line
    for n in needles:
        assert n in line, (n, line)
    return line


def bad_option(capsys, cli, argv: list[str], option: str, *needles: str) -> str:
    """``cli(argv)`` is refused by argparse (status 2), naming ``option``; returns its last line."""
    with pytest.raises(SystemExit) as exc:
        cli(argv)
    assert exc.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"argument {option}" in line, line
    for n in needles:
        assert n in line, (n, line)
    return line


def photo(path: Path, seed: int = 0, size=(60, 80)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.random.default_rng(seed).integers(0, 255, (*size, 3), dtype=np.uint8))
    return path


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A small generated posed scene (6 views, 160x120, exact poses)."""
    root = tmp_path_factory.mktemp("posed")
    return synthetic.write_posed_scene(root / "scene", num_images=6, image_size=(160, 120), seed=1, max_pairs=4)


def copy_scene(scene, to: Path) -> Path:
    shutil.copytree(scene["folder"], to)
    return to


# ---------------------------------------------------------------------------------------------
# Data destroyed or silently replaced


def test_01_build_posed_never_writes_over_its_input(tmp_path):
    photos = tmp_path / "photos"
    for i in range(3):
        photo(photos / f"p{i}.jpg", i)
    sfm = tmp_path / "sfm"
    sfm.mkdir()
    (sfm / "summary.json").write_text("{}")
    before = sorted(p.name for p in photos.iterdir())
    args = ["--sfm", str(sfm), "--images", str(photos), "--overwrite"]
    refused(lambda: BP.cli(args + ["--out", str(photos)]), f"the output folder {photos} is the input --images")
    refused(lambda: BP.cli(args + ["--out", str(photos / "scene")]), "lies inside the input --images")
    refused(lambda: BP.cli(args + ["--out", str(tmp_path)]), "holds the input --images")
    # --overwrite replaces only a folder that build_posed wrote
    foreign = tmp_path / "foreign"
    photo(foreign / "keep.jpg")
    refused(lambda: BP.cli(args + ["--out", str(foreign)]), "was not written by build_posed")
    assert sorted(p.name for p in photos.iterdir()) == before and (foreign / "keep.jpg").is_file()


def test_02_scene_refuses_name_collisions_and_mixed_reruns(tmp_path):
    src = tmp_path / "F"
    photo(src / "a_b.jpg", 1)
    photo(src / "a" / "b.jpg", 2)
    line = refused(lambda: train_scene.cli(["--from", str(src), "--out", str(tmp_path / "T")]), "a_b.jpg")
    assert str(src / "a" / "b.jpg") in line and "would both be written as a_b.jpg" in line
    src2 = tmp_path / "G"
    photo(src2 / "x.jpg", 1)
    photo(src2 / "x.png", 2)
    out = tmp_path / "T2"
    refused(lambda: train_scene.cli(["--from", str(src2), "--out", str(out), "--max-side", "32"]),
            str(src2 / "x.jpg"), str(src2 / "x.png"))
    (src2 / "x.png").rename(src2 / "y.png")
    train_scene.cli(["--from", str(src2), "--out", str(out), "--max-side", "32"])
    assert sorted(p.name for p in (out / "images").iterdir()) == ["x.jpg", "y.jpg"]
    # a rerun with other settings is refused, the old files kept as they were
    sizes = {p.name: p.stat().st_size for p in (out / "images").iterdir()}
    for extra in (["--max-side", "16"], ["--every", "2", "--max-side", "32"]):
        refused(lambda: train_scene.cli(["--from", str(src2), "--out", str(out)] + extra),
                f"{out} was written with other settings")
    assert {p.name: p.stat().st_size for p in (out / "images").iterdir()} == sizes
    assert "longest side <= 32 px" in (out / "SOURCE.txt").read_text()


def test_03_posed_to_aachen_overwrite_replaces_only_its_own_output(scene, tmp_path):
    hand_made = tmp_path / "aachen"
    for sub in ("images_upright/db/a.jpg", "queries/day_time_queries_with_intrinsics.txt"):
        (hand_made / sub).parent.mkdir(parents=True, exist_ok=True)
        (hand_made / sub).write_text("mine")
    argv = ["--scene", str(scene["folder"]), "--overwrite"]
    refused(lambda: P2A.cli(argv + ["--out", str(hand_made)]), "was not written by posed_to_aachen")
    assert (hand_made / "images_upright/db/a.jpg").read_text() == "mine"
    assert (hand_made / "queries/day_time_queries_with_intrinsics.txt").is_file()
    refused(lambda: P2A.cli(argv + ["--out", str(scene["folder"] / "aachen")]), "lies inside the input --scene")
    # its own output is replaced with --overwrite
    ours = tmp_path / "ours"
    P2A.cli(argv + ["--out", str(ours)])
    P2A.cli(argv + ["--out", str(ours)])
    refused(lambda: P2A.cli(argv[:2] + ["--out", str(ours)]), "exists and is not empty (pass --overwrite")


# ---------------------------------------------------------------------------------------------
# The scorer and the inputs it trusts


@pytest.fixture
def scoring(tmp_path):
    """Four queries with true poses (metric units), a query list, and a correct submission."""
    rng = np.random.default_rng(0)
    gt = {}
    for i in range(4):
        R = geo.qvec_to_rotmat(rng.normal(size=4) / 1.0)
        gt[f"q{i}.jpg"] = geo.pose_matrix(R, rng.normal(size=3))
    M.write_pose_file(tmp_path / "gt.txt", gt)
    queries = tmp_path / "day_time_queries_with_intrinsics.txt"
    queries.write_text("".join(f"query/q{i}.jpg PINHOLE 100 80 50 50 50 40\n" for i in range(4)))
    sub = tmp_path / "sub.txt"
    shutil.copy(tmp_path / "gt.txt", sub)
    return {"gt": tmp_path / "gt.txt", "queries": queries, "sub": sub, "lines": sub.read_text().splitlines()}


def score_cli(s, sub: Path | None = None, *extra: str):
    return SL.cli(["--submission", str(sub or s["sub"]), "--ground-truth", str(s["gt"]), "--queries",
                   str(s["queries"])] + list(extra))


@pytest.mark.parametrize("values, problem", [
    ("0 0 0 0 1 2 3", "quaternion norm 0.000000000 != 1 (unit quaternions: |norm - 1| <= 1e-06)"),
    ("nan 0 0 0 1 2 3", "non-finite pose values"),
    ("1 0 0 0 nan 2 3", "non-finite pose values"),
    ("1 0 0 0 inf 2 3", "non-finite pose values"),
])
def test_04_bad_numbers_are_refused_with_the_line(scoring, values, problem):
    lines = list(scoring["lines"])
    lines[1] = "q1.jpg " + values
    scoring["sub"].write_text("\n".join(lines) + "\n")
    refused(lambda: score_cli(scoring), f"{scoring['sub']} is not a valid submission", f"line 2: {problem}")
    assert score_cli(scoring, scoring["gt"])["scores"]["gt"]["num_localized"] == 4


def test_05_duplicates_unknown_names_and_unnormalised_quaternions(scoring):
    sub, lines = scoring["sub"], scoring["lines"]
    wrong = "q0.jpg 1 0 0 0 9 9 9"
    for text in ([*lines, wrong], [wrong, *lines]):  # a wrong duplicate after or before the right line
        sub.write_text("\n".join(text) + "\n")
        refused(lambda: score_cli(scoring), "q0.jpg listed again (first on line")
    sub.write_text("\n".join([*lines, "other.jpg 1 0 0 0 0 0 0"]) + "\n")
    refused(lambda: score_cli(scoring), "line 5: other.jpg is not a listed query")
    sub.write_text("a.jpg 1 0 0 0 0 0 0\nb.jpg 1 0 0 0 0 0 0\n")
    refused(lambda: score_cli(scoring), "none of its 2 names is a listed query (a submission of another dataset?)")
    sub.write_text("\n".join([lines[0], "q1.jpg 5 0 0 0 1 2 3"]) + "\n")
    refused(lambda: score_cli(scoring), "line 2: quaternion norm 5.000000000 != 1")
    # missing lines are failures, not errors
    sub.write_text(lines[0] + "\n")
    r = score_cli(scoring)["scores"]["sub"]
    assert r["num_localized"] == 1 and r["num_failed"] == 3


def test_06_two_submissions_with_one_file_name_get_two_rows(scoring, tmp_path, capsys):
    a, b = tmp_path / "a" / "sub.txt", tmp_path / "b" / "sub.txt"
    for p in (a, b):
        p.parent.mkdir()
    shutil.copy(scoring["gt"], a)
    b.write_text(scoring["lines"][0] + "\n")
    out = SL.cli(["--submission", str(a), str(b), "--ground-truth", str(scoring["gt"]), "--queries",
                  str(scoring["queries"])])
    assert list(out["scores"]) == ["a/sub", "b/sub"]
    table = capsys.readouterr().out
    assert "| a/sub | 4 | 4 / 0 |" in table and "| b/sub | 4 | 1 / 3 |" in table
    refused(lambda: SL.cli(["--submission", str(a), str(b), "--labels", "x", "x", "--ground-truth",
                            str(scoring["gt"])]), "one submission per label: x given twice")


@pytest.mark.parametrize("argv, option", [
    (["--thresholds=-1,-2"], "--thresholds"), (["--thresholds", "nan,nan"], "--thresholds"),
    (["--thresholds", "1,200"], "--thresholds"), (["--scene-size", "inf"], "--scene-size"),
    (["--scene-size", "0"], "--scene-size"),
])
def test_07_score_thresholds_and_scene_size_are_checked(capsys, argv, option):
    bad_option(capsys, SL.cli, ["--submission", "s.txt"] + argv, option)


@pytest.mark.parametrize("argv, option, needle", [
    (["--thresholds=-1,-2"], "--thresholds", "finite distance > 0"),
    (["--min-inliers", "-5"], "--min-inliers", "an integer >= 0"),
    (["--min-inlier-ratio", "1.5"], "--min-inlier-ratio", "a number in [0, 1]"),
    (["--min-inlier-ratio", "inf"], "--min-inlier-ratio", "a number in [0, 1]"),
    (["--min-inlier-ratio=-0.2"], "--min-inlier-ratio", "a number in [0, 1]"),
    (["--min-inlier-ratio", "nan"], "--min-inlier-ratio", "a number in [0, 1]"),
    (["--ransac-thresh", "0"], "--ransac-thresh", "> 0"),
    (["--num-retrieved", "0"], "--num-retrieved", ">= 1"),
])
def test_07_aachen_numeric_options_are_checked(capsys, tmp_path, argv, option, needle):
    bad_option(capsys, AJ.cli, ["--dataset", str(tmp_path), "--outputs", str(tmp_path / "o")] + argv, option,
               needle)


def test_07_ranges_are_in_the_help(capsys):
    for cli in (AJ.cli, SL.cli, PJ.cli, BP.cli):
        with pytest.raises(SystemExit):
            cli(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for part in ("(M finite > 0, DEG in (0, 180])", "a number in [0, 1]", "an integer >= 0", "a finite number > 0",
                 "bootstrap replicates (default: 2000); an integer >= 1", "0 <= LO < HI <= 1"):
        assert part in text, part


def _duplicated_camera(folder: Path) -> tuple[Path, str]:
    """``folder``'s cameras.txt with the second camera's line repeated under the first's name."""
    path = folder / datasets.POSED_CAMERAS
    lines = path.read_text().splitlines()
    first, second = lines[1].split()[0], lines[2]
    lines.append(first + " " + second.split(maxsplit=1)[1])
    path.write_text("\n".join(lines) + "\n")
    return path, first


def test_08_a_name_twice_in_cameras_txt_is_refused_by_every_job(scene, tmp_path):
    folder = copy_scene(scene, tmp_path / "scene")
    path, name = _duplicated_camera(folder)
    needle = f"{path}:{len(path.read_text().splitlines())}: {name} listed again (first on line 2)"
    refused(lambda: P2A.cli(["--scene", str(folder), "--out", str(tmp_path / "ds")]), needle)
    assert not (tmp_path / "ds").exists()
    refused(lambda: PJ.cli(["--dataset", str(folder), "--outputs", str(tmp_path / "p"), "--methods", "sift"]),
            needle)
    with pytest.raises(DatasetError, match="listed again"):
        Rc.read_reference_cameras(path)


@pytest.mark.parametrize("argv, option", [
    (["--ransac-thresh=-1"], "--ransac-thresh"), (["--ransac-thresh", "0"], "--ransac-thresh"),
    (["--replicates", "0"], "--replicates"), (["--replicates=-3"], "--replicates"),
])
def test_09_posed_numeric_options(capsys, argv, option):
    bad_option(capsys, PJ.cli, ["--dataset", "x", "--outputs", "y"] + argv, option)


@pytest.mark.parametrize("argv, option", [
    (["--min-pairs=-1"], "--min-pairs"), (["--num-pairs", "0"], "--num-pairs"),
    (["--overlap", "-1", "5"], "--overlap"), (["--min-registered=-1"], "--min-registered"),
    (["--max-reprojection", "nan"], "--max-reprojection"), (["--min-angle", "180"], "--min-angle"),
])
def test_09_build_posed_numeric_options(capsys, argv, option):
    bad_option(capsys, BP.cli, ["--sfm", "x", "--images", "y", "--out", "z"] + argv, option, "out of range")


@pytest.mark.parametrize("argv, option", [
    (["--max-kps", "0"], "--max-kps"), (["--exhaustive-max=-1"], "--exhaustive-max"),
    (["--num-matched", "0"], "--num-matched"), (["--overlap", "0"], "--overlap"),
    (["--max-attempts", "0"], "--max-attempts"), (["--num-threads=-2"], "--num-threads"),
    (["--num-threads", "x"], "--num-threads"),
])
def test_09_reconstruct_numeric_options(capsys, argv, option):
    needle = "is not an integer" if argv[-1] == "x" else "out of range"
    bad_option(capsys, Rc.cli, ["--images", "x", "--outputs", "y"] + argv, option, needle)


@pytest.mark.parametrize("job, argv, option", [
    ("hpatches", ["--dataset", "d", "--short-side", "0"], "--short-side"),
    ("hpatches", ["--dataset", "d", "--max-sequences=-1"], "--max-sequences"),
    ("megadepth", ["--dataset", "d", "--max-pairs", "0"], "--max-pairs"),
    ("megadepth", ["--dataset", "d", "--figure-pairs=-1"], "--figure-pairs"),
    ("divergence", ["--dataset", "d", "--max-pairs=-1"], "--max-pairs"),
    ("divergence", ["--dataset", "d", "--hcr-threshold", "1.5"], "--hcr-threshold"),
    ("divergence", ["--dataset", "d", "--centre-threshold", "nan"], "--centre-threshold"),
    ("divergence", ["--dataset", "d", "--eps", "0"], "--eps"),
    ("divergence", ["--dataset", "d", "--figure-pairs=-3"], "--figure-pairs"),
    ("demo", ["--num-db", "0"], "--num-db"), ("demo", ["--num-night=-1"], "--num-night"),
    ("demo", ["--db-arc", "inf"], "--db-arc"), ("demo", ["--db-arc", "0"], "--db-arc"),
    ("demo", ["--num-covis", "0"], "--num-covis"), ("demo", ["--num-loc=-2"], "--num-loc"),
    ("dense", ["--pairs", "p", "--images", "i", "--max-error", "0"], "--max-error"),
    ("dense", ["--pairs", "p", "--images", "i", "--cell-size", "nan"], "--cell-size"),
    ("dense", ["--pairs", "p", "--images", "i", "--num-workers=-1"], "--num-workers"),
])
def test_09_evaluation_job_numeric_options(capsys, job, argv, option):
    cli = {"hpatches": HP.cli, "megadepth": MD.cli, "divergence": DV.cli, "demo": DM.cli, "dense": dense_cli.cli}[job]
    outputs = [] if job in ("demo", "dense") else ["--outputs", "o"]
    bad_option(capsys, cli, argv + outputs, option, "out of range")


def test_09_job_ranges_are_in_the_help(capsys):
    for cli in (Rc.cli, HP.cli, MD.cli, DV.cli, DM.cli, dense_cli.cli):
        with pytest.raises(SystemExit):
            cli(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for part in ("keypoints kept per image (default: 8192); an integer >= 1", "an integer >= -1",
                 "shorter image side (default: 480); an integer >= 1", "T of HCR (default: 0.2); a number in [0, 1]",
                 "a number in (0, 1]", "a number in (0, 360]", "0: decode in the process); an integer >= 0"):
        assert part in text, part


def test_09_build_posed_overlap_order(tmp_path):
    sfm = tmp_path / "sfm"
    sfm.mkdir()
    (sfm / "summary.json").write_text("{}")
    refused(lambda: BP.cli(["--sfm", str(sfm), "--images", str(tmp_path / "i"), "--out", str(tmp_path / "o"),
                            "--overlap", "0.7", "0.1"]), "--overlap 0.7 0.1: needs 0 <= LO < HI <= 1")


def test_10_scene_refuses_the_photos_of_a_validation_scene(scene, tmp_path):
    refused(lambda: train_scene.cli(["--from", str(scene["folder"] / "images"), "--out", str(tmp_path / "t")]),
            "the photos of a validation scene")
    assert not (tmp_path / "t").exists()
    if SHARED_FOX.is_dir():
        refused(lambda: train_scene.cli(["--from", str(SHARED_FOX / "images"), "--out", str(tmp_path / "t")]),
                "the photos of a validation scene")


# ---------------------------------------------------------------------------------------------
# Leftovers and raw tracebacks


def test_12_posed_to_aachen_corrupt_image_then_the_correct_run(scene, tmp_path):
    folder = copy_scene(scene, tmp_path / "scene")
    victim = folder / "images" / scene["names"][2]
    good = victim.read_bytes()
    victim.write_bytes(b"garbage")
    out = tmp_path / "ds"
    refused(lambda: P2A.cli(["--scene", str(folder), "--out", str(out)]), f"{victim}: not a readable image")
    assert not out.exists()
    victim.write_bytes(good[: len(good) // 2])  # truncated: the header alone would pass
    refused(lambda: P2A.cli(["--scene", str(folder), "--out", str(out)]), f"{victim}: not a readable image")
    victim.write_bytes(good)
    facts = P2A.cli(["--scene", str(folder), "--out", str(out)])
    assert facts["num_db"] + facts["num_queries"] == 6


def test_13_reconstruct_outputs_inside_the_photos_are_refused(tmp_path):
    photos = tmp_path / "D"
    for i in range(3):
        photo(photos / f"p{i}.jpg", i)
    refused(lambda: Rc.cli(["--images", str(photos), "--outputs", str(photos / "out"), "--matcher", "sift"]),
            f"the output folder {photos / 'out'} lies inside the input --images")
    assert sorted(p.name for p in photos.iterdir()) == ["p0.jpg", "p1.jpg", "p2.jpg"]


@pytest.mark.parametrize("content, needle", [
    ("garbage\n", "line 1: 1 fields, expected 8"),
    ("q0.jpg 1 0 0 0 1 2\n", "line 1: 7 fields, expected 8"),
    ("q0.jpg 1 0 0 0 a b c\n", "line 1: non-numeric pose values"),
    (b"\x89PNG\r\n\x1a\n\xff\xfe", "not a UTF-8 text submission (byte"),
])
def test_14_bad_submission_and_ground_truth_files_are_one_line(scoring, content, needle):
    write = scoring["sub"].write_bytes if isinstance(content, bytes) else scoring["sub"].write_text
    write(content)
    refused(lambda: score_cli(scoring), str(scoring["sub"]), needle)
    shutil.copy(scoring["sub"], scoring["gt"])
    sub = scoring["gt"].with_name("good.txt")
    sub.write_text("\n".join(scoring["lines"]) + "\n")
    refused(lambda: score_cli(scoring, sub), str(scoring["gt"]),
            needle.replace("submission", "ground-truth file"))


def test_14_reconstruct_reference_that_is_not_text(tmp_path):
    photos = tmp_path / "D"
    for i in range(2):
        photo(photos / f"p{i}.jpg", i)
    refused(lambda: Rc.cli(["--images", str(photos), "--outputs", str(tmp_path / "out"), "--matcher", "sift",
                            "--reference", str(photos / "p0.jpg")]), f"{photos / 'p0.jpg'}: not a UTF-8 text")


def test_14_posed_bad_pairs_line(scene, tmp_path):
    folder = copy_scene(scene, tmp_path / "scene")
    a, b, c = scene["names"][:3]
    (folder / datasets.POSED_PAIRS).write_text(f"{a} {b} {c}\n")
    refused(lambda: PJ.cli(["--dataset", str(folder), "--outputs", str(tmp_path / "p"), "--methods", "sift"]),
            "do not hold exactly two image names")


def test_14_scene_inputs_are_one_line(tmp_path, capsys):
    out = str(tmp_path / "T")
    refused(lambda: train_scene.cli(["--from", str(tmp_path / "missing"), "--out", out]), "not found")
    (tmp_path / "empty").mkdir()
    refused(lambda: train_scene.cli(["--from", str(tmp_path / "empty"), "--out", out]), "No images")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("x")
    refused(lambda: train_scene.cli(["--from", str(junk), "--out", out]), "No images")
    bad = tmp_path / "bad"
    photo(bad / "a.jpg")
    (bad / "b.jpg").write_bytes(b"garbage")
    for extra in ([], ["--max-side", "32"]):  # copied or re-encoded: never written
        refused(lambda: train_scene.cli(["--from", str(bad), "--out", out] + extra), f"{bad / 'b.jpg'}: not a readable")
        assert not (tmp_path / "T" / "images" / "b.jpg").exists()
        shutil.rmtree(tmp_path / "T", ignore_errors=True)
    for option, value in (("--every", "0"), ("--max-side", "-5")):
        bad_option(capsys, train_scene.cli, ["--from", str(bad), "--out", out, option, value], option, ">= 1")
