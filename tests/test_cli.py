"""The console entry points: clear one-line errors, a working match run."""

import subprocess
import sys

import cv2
import numpy as np

from conftest import run_python

MATCH_MAIN = "import sys; from sgformer_hloc.cli import match_main; match_main(sys.argv[1:])"


def run(*args):
    """``sgformer-match ARGS...`` in a fresh interpreter."""
    return run_python(MATCH_MAIN, *args)


def test_missing_and_corrupt_images_give_one_line_error(tmp_path):
    res = run(tmp_path / "nope.png", tmp_path / "nope2.png", "--preset", "tiny")
    assert res.returncode != 0
    assert "Traceback" not in res.stderr
    assert "nope.png" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not a jpeg at all")
    res = run(bad, bad, "--preset", "tiny")
    assert res.returncode != 0 and "Traceback" not in res.stderr and "bad.jpg" in res.stderr


def test_match_writes_picture(tmp_path):
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (120, 160), dtype=np.uint8), (5, 5), 0)
    p0, p1 = tmp_path / "a é.png", tmp_path / "b.png"  # a unicode name with a space
    cv2.imencode(".png", img)[1].tofile(str(p0))
    cv2.imencode(".png", np.roll(img, 8, axis=1))[1].tofile(str(p1))
    out = tmp_path / "m.png"
    res = run(p0, p1, "--preset", "tiny", "--threshold", "0", "--out", out)
    assert res.returncode == 0, res.stderr
    assert "matches in" in res.stdout
    assert out.is_file() and cv2.imread(str(out)) is not None


def test_dispatcher_lists_jobs_and_rejects_unknown():
    res = subprocess.run([sys.executable, "-m", "sgformer_hloc.cli", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "reconstruct" in res.stdout
    res = subprocess.run([sys.executable, "-m", "sgformer_hloc.cli", "frobnicate"], capture_output=True, text=True)
    assert res.returncode != 0 and "unknown job" in res.stderr


def test_dense_cli_help_and_errors(tmp_path):
    res = subprocess.run([sys.executable, "-m", "sgformer_hloc.dense", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "torchrun" in res.stdout and "--max-kps" in res.stdout
    assert "default 8192" in res.stdout  # defaults are explained
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("")
    res = subprocess.run([sys.executable, "-m", "sgformer_hloc.cli", "dense", "--pairs", str(pairs),
                          "--images", str(tmp_path), "--export-dir", str(tmp_path / "out"), "--preset", "tiny"],
                         capture_output=True, text=True)
    assert res.returncode == 1 and res.stderr.strip().splitlines()[-1].startswith("dense: error:"), res.stderr
    res = subprocess.run([sys.executable, "-m", "sgformer_hloc.dense", "--pairs", str(pairs), "--images",
                          str(tmp_path), "--max-kps", "many"], capture_output=True, text=True)
    assert res.returncode == 2 and "--max-kps must be an integer or 'none'" in res.stderr
