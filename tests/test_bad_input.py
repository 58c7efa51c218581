"""Bad input, full disks and refused runs: one clear line each, nothing left behind that changes
the next run (dense matching, HDF5 files, checkpoints, ``resize_max``, ``match_pair``).

Each test reproduces one case that a hostile user found (the reconstruct cases are in
``tests/test_reconstruct_model_check.py``).
"""

from __future__ import annotations

import argparse
import os
import resource
import signal
import stat
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

STUB = Path(__file__).resolve().parent / "hloc_stub"
if str(STUB) not in sys.path:
    sys.path.insert(0, str(STUB))

import dense_testkit as tk  # noqa: E402

from sgformer_hloc import build_model, confs, dense, jobs, match_pair  # noqa: E402
from sgformer_hloc import io as hio  # noqa: E402
from sgformer_hloc.images import check_resize_max, parse_resize_max, resized_size  # noqa: E402
from sgformer_hloc.model import CheckpointError  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
LOFTR = REPO / "sgformer_hloc" / "weights" / "loftr_tiny.pt"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return tk.make_scene(tmp_path_factory.mktemp("scene"), n_db=3, n_query=0)


def run(scene, out, **kw):
    kw.setdefault("matcher", tk.OracleMatcher(scene))
    kw.setdefault("num_workers", 0)
    return dense.main(confs["sgformer_aachen"], scene.db_pairs, scene.image_dir, out, **kw)


def cli_line(fn) -> str:
    """What ``jobs.run_cli`` prints for ``fn``'s error (it exits with status 1)."""
    with pytest.raises(SystemExit) as exc:
        jobs.run_cli("dense", fn, jobs.CLI_ERRORS + (ValueError,))
    message = str(exc.value.code)
    assert "\n" not in message and message.startswith("dense: error: "), message
    return message


# 1, 2: a damaged or foreign HDF5 file is said to be so, from its cause


def test_truncated_matches_file_is_damaged_not_locked(scene, tmp_path):
    _, matches = run(scene, tmp_path / "out")
    data = matches.read_bytes()
    matches.write_bytes(data[: len(data) // 2])
    line = cli_line(lambda: run(scene, tmp_path / "out"))
    assert str(matches) in line and "damaged HDF5 file" in line and "truncated" in line
    assert "lock" not in line.replace("sblock", "")


def test_unreadable_h5_is_one_line_naming_the_file(scene, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    features, _ = run(scene, tmp_path / "ref")
    junk = out / features.name
    junk.write_bytes(b"not hdf5 at all")
    line = cli_line(lambda: run(scene, out))
    assert str(junk) in line and "not an HDF5 file" in line
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    with pytest.raises(hio.HDF5FileError, match="empty"):
        hio.open_h5(empty)


def test_locked_file_is_still_reported_as_locked(scene, tmp_path):
    features, _ = run(scene, tmp_path / "out")
    code = f"import h5py, time\nf = h5py.File({str(features)!r}, 'a')\nprint('open', flush=True)\ntime.sleep(30)"
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(hio.FileLockedError, match="locked"):
            hio.open_h5(features)
    finally:
        holder.kill()
        holder.wait()


# 3: a refused run leaves nothing that blocks the next, correct one


def _no_work_left(out: Path) -> None:
    assert not list(out.glob("*.sgformer-work")), list(out.iterdir())


def test_refused_weights_then_the_correct_run(scene, tmp_path):
    out = tmp_path / "out"
    conf = {**confs["sgformer_aachen"], "model": {**confs["sgformer_aachen"]["model"], "weights": str(LOFTR)}}
    with pytest.raises(CheckpointError) as exc:
        dense.main(conf, scene.db_pairs, scene.image_dir, out, num_workers=0)
    message = str(exc.value)
    assert str(LOFTR) in message and "kornia_loftr" in message and len(message) < 600
    if out.exists():
        _no_work_left(out)
    features, matches = dense.main(confs["sgformer_aachen"], scene.db_pairs, scene.image_dir, out,
                                   num_workers=0)  # the shipped weights
    assert matches.exists() and features.exists()


def test_refused_sizes_then_the_correct_run(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a.png", "b.png"):  # 1100 px unresized: 137 x 137 coarse cells > 16384
        cv2.imwrite(str(images / name), (rng.random((1100, 1100)) * 255).astype(np.uint8))
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png b.png\n")
    out = tmp_path / "out"
    conf = {**confs["sgformer_aachen"], "preprocessing": {**confs["sgformer_aachen"]["preprocessing"],
                                                          "resize_max": 0}}
    with pytest.raises(dense.DenseMatchingError, match="too large: 1100x1100 px.*max_coarse_tokens"):
        dense.main(conf, pairs, images, out, num_workers=0)
    _no_work_left(out)
    conf["preprocessing"]["resize_max"] = 256
    dense.main(conf, pairs, images, out, num_workers=0)
    with pytest.raises(ValueError, match="resize_max must be >= 0"):
        conf["preprocessing"]["resize_max"] = -5
        dense.main(conf, pairs, images, tmp_path / "out2", num_workers=0)
    assert not (tmp_path / "out2").exists()


def test_refused_images_then_the_correct_run(scene, tmp_path):
    image_dir = tmp_path / "images"
    import shutil
    shutil.copytree(scene.image_dir, image_dir)
    victim = image_dir / scene.db[1]
    good = victim.read_bytes()
    victim.write_bytes(b"garbage")
    out = tmp_path / "out"
    oracle = tk.OracleMatcher(scene)
    with pytest.raises(dense.DenseMatchingError, match="unreadable"):
        dense.main(confs["sgformer_aachen"], scene.db_pairs, image_dir, out, matcher=oracle, num_workers=0)
    _no_work_left(out)
    victim.write_bytes(good)
    dense.main(confs["sgformer_aachen"], scene.db_pairs, image_dir, out, matcher=oracle, num_workers=0)


def test_an_empty_journal_of_another_run_never_blocks(scene, tmp_path):
    out = tmp_path / "out"
    features, matches = run(scene, tmp_path / "ref")
    work = out / (matches.name + ".sgformer-work")
    hio.PairJournal(work / "journal.bin", {"fingerprint": "another run"}).open().close()
    run(scene, out)
    assert (out / matches.name).exists() and not work.exists()
    # a journal that holds pairs of another configuration still blocks, with the reason
    journal = hio.PairJournal(work / "journal.bin", {"fingerprint": "another run"}).open()
    journal.append("x", "y", {"scores": np.zeros(1, np.float32)})
    journal.close()
    with pytest.raises(dense.DenseMatchingError, match="different configuration"):
        run(scene, out, overwrite=True)


# 4: one meaning of resize_max


def test_resize_max_has_one_meaning():
    assert resized_size(640, 480, 0) == resized_size(640, 480, None) == (640, 480)
    assert resized_size(640, 480, 320) == (320, 240)
    assert check_resize_max(0) is None and check_resize_max(512) == 512
    with pytest.raises(ValueError, match=">= 0"):
        resized_size(640, 480, -5)
    assert parse_resize_max("none") == 0 and parse_resize_max("640") == 640
    for bad in ("-5", "big"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_resize_max(bad)


@pytest.fixture(scope="module")
def demo():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_model(weights="demo")


@pytest.fixture(scope="module")
def pair(scene):
    return [cv2.imread(str(scene.image_dir / n), cv2.IMREAD_GRAYSCALE) for n in scene.db[:2]]


def test_match_pair_resize_max_zero_is_full_size(demo, pair):
    full = match_pair(demo, *pair, resize_max=None)
    zero = match_pair(demo, *pair, resize_max=0)
    assert len(full["scores"]) > 20
    np.testing.assert_array_equal(full["keypoints0"], zero["keypoints0"])


# 6: match_pair states what it accepts


def test_match_pair_takes_floats_gray_rgb_rgba(demo, pair):
    ref = match_pair(demo, *pair)
    unit = match_pair(demo, *(p.astype(np.float32) / 255.0 for p in pair))
    np.testing.assert_array_equal(ref["keypoints1"], unit["keypoints1"])
    as255 = match_pair(demo, *(p.astype(np.float64) for p in pair))
    np.testing.assert_array_equal(ref["keypoints1"], as255["keypoints1"])
    rgb = [np.repeat(p[..., None], 3, axis=2).astype(np.float64) for p in pair]
    assert len(match_pair(demo, *rgb)["scores"]) == len(ref["scores"])
    rgba = [np.concatenate([np.repeat(p[..., None], 3, 2), np.full_like(p[..., None], 255)], 2) for p in pair]
    assert len(match_pair(demo, *rgba)["scores"]) == len(ref["scores"])
    assert len(match_pair(demo, *(p[..., None] for p in pair))["scores"]) == len(ref["scores"])


@pytest.mark.parametrize("bad, message", [
    (np.zeros((240, 320, 2), np.uint8), r"image1 has shape \(240, 320, 2\)"),
    (np.zeros((0, 0), np.uint8), "image1 is empty"),
    (np.full((240, 320), 300.0), r"values in \[300, 300\]"),
    (np.full((240, 320), np.nan), "NaN"),
    (np.zeros((1, 1), np.uint8), "image1 is too small: 1x1 px"),
    (np.zeros((300, 20000), np.uint8), "image1 is too small: 20000x300 px, 1024x15 px after resizing"),
])
def test_match_pair_refuses_what_it_cannot_match(demo, pair, bad, message):
    with pytest.raises(ValueError, match=message):
        match_pair(demo, pair[0], bad, resize_max=1024)


# 7: a full disk: one line, the journal kept, the rerun completes


def test_full_disk_before_writing_the_files(scene, tmp_path, monkeypatch):
    out = tmp_path / "out"
    real = hio.shutil.disk_usage
    monkeypatch.setattr(hio.shutil, "disk_usage", lambda p: real(p)._replace(free=1000))
    line = cli_line(lambda: run(scene, out))
    assert "no space left on the device" in line and "MB free" in line
    journal = next(out.glob("*.sgformer-work")) / "journal.bin"
    assert journal.exists() and not list(out.glob("*.h5"))
    monkeypatch.undo()
    features, matches = run(scene, out)
    want = run(scene, tmp_path / "uninterrupted")
    for a, b in ((features, want[0]), (matches, want[1])):
        with h5py.File(a) as fa, h5py.File(b) as fb:
            assert sorted(fa) == sorted(fb)


def test_full_disk_while_journaling_is_one_line(scene, tmp_path):
    """A file-size limit (EFBIG, as a full disk) hit in the middle of the journal."""
    code = f"""
import resource, signal, sys
sys.path.insert(0, {str(STUB)!r})
import dense_testkit as tk, pickle
from sgformer_hloc import confs, dense, jobs
scene = pickle.load(open({str(tmp_path / 'scene.pkl')!r}, 'rb'))
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
jobs.run_cli('dense', lambda: dense.main(confs['sgformer_aachen'], scene.db_pairs, scene.image_dir,
             {str(tmp_path / 'out')!r}, matcher=tk.OracleMatcher(scene), num_workers=0))
"""
    import pickle
    with open(tmp_path / "scene.pkl", "wb") as f:
        pickle.dump(scene, f)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env=tk.subprocess_env())
    assert r.returncode == 1, r.stderr[-2000:]
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "no space left on the device" in lines[0] and "journal.bin" in lines[0], r.stderr


# 8: smaller cases


def test_random_bytes_checkpoint_gives_no_unsafe_advice(tmp_path):
    path = tmp_path / "weights.pt"
    path.write_bytes(os.urandom(4096))
    with pytest.raises(CheckpointError) as exc:
        build_model(weights=path)
    assert str(path) in str(exc.value) and "weights_only" not in str(exc.value)


def test_too_small_images_are_refused_by_dense(scene, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "dot.png"), np.zeros((1, 1), np.uint8))
    cv2.imwrite(str(images / "pano.png"), np.zeros((300, 20000), np.uint8))
    cv2.imwrite(str(images / "ok.png"), np.zeros((240, 320), np.uint8))
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("ok.png dot.png\nok.png pano.png\n")
    with pytest.raises(dense.DenseMatchingError) as exc:
        dense.main(confs["sgformer_aachen"], pairs, images, tmp_path / "out", num_workers=0)
    text = str(exc.value)
    assert "2 of 3 images" in text and "dot.png: too small: 1x1 px" in text
    assert "pano.png: too small: 20000x300 px, 1024x16 px after resizing" in text


def test_write_protected_features_file_is_honoured(scene, tmp_path):
    features, matches = run(scene, tmp_path / "out")
    before = features.read_bytes()
    features.chmod(0o444)
    try:
        with pytest.raises(dense.DenseMatchingError, match="write-protected"):
            run(scene, tmp_path / "out", overwrite=True)
        assert features.read_bytes() == before
        assert stat.S_IMODE(features.stat().st_mode) == 0o444
    finally:
        features.chmod(0o644)
