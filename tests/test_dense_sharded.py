"""Sharded dense matching: ``torchrun --nproc_per_node 2 -m sgformer_hloc.dense`` (gloo, CPU).

Every run goes through the real command line with the shipped weights at 320 px, one torch thread
per process, so a single process and two ranks compute bit-identical matches; the tests compare
the merged HDF5 files with a single-process run dataset by dataset (attributes and keypoint order
included), kill a rank and the merge, and run the localization job on the merged files.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from conftest import load_job
from sgformer_hloc import aachen, dense, matchers, retrieval, synthetic
from sgformer_hloc import io as hio
from sgformer_hloc.matching import matching_setup

REPO = Path(__file__).resolve().parents[1]
STUB = Path(__file__).resolve().parent / "hloc_stub"
RESIZE = "320"

pytestmark = [pytest.mark.usefixtures("one_torch_thread"),
              pytest.mark.skipif(not matchers.DEMO_WEIGHTS.is_file(), reason="no shipped weights")]


def h5_dump(path: Path) -> dict:
    out: dict = {}
    with h5py.File(path, "r") as fd:
        fd.visititems(lambda n, o: out.__setitem__(n, (o.dtype, o.shape, o[()].tobytes()))
                      if isinstance(o, h5py.Dataset) else None)
        out["@attrs"] = {k: fd.attrs[k] for k in fd.attrs}
        out["@order"] = [k for k in fd]  # group order as stored
    return out


def assert_same(a: Path, b: Path) -> None:
    da, db = h5_dump(a), h5_dump(b)
    assert sorted(da) == sorted(db), (a, b)
    for key in da:
        assert da[key] == db[key], f"{a.name}: {key} differs"


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """6 db views (320x240), 2 day + 1 night queries; db pairs from the model's covisibility."""
    root = tmp_path_factory.mktemp("sharded")
    w = synthetic.write_aachen_dataset(root, num_db=6, num_day=2, num_night=1, image_size=(320, 240),
                                       db_arc_deg=90, seed=3, num_retrieval=3)
    import pycolmap
    pairs = retrieval.covisibility_pairs(pycolmap.Reconstruction(str(w["model"])), 3)
    w["db_pairs"] = root / "pairs-db-covis3.txt"
    hio.write_pairs(w["db_pairs"], pairs)
    w["first_pairs"] = root / "pairs-first.txt"  # a first batch, extended later by the full list
    hio.write_pairs(w["first_pairs"], pairs[: len(pairs) // 2])
    return w


def run_dense(world: dict, pairs: Path, nproc: int, *extra: str, env: dict | None = None,
              check: bool = True) -> subprocess.CompletedProcess:
    launch = [sys.executable, "-m", "sgformer_hloc.dense"] if nproc == 1 else [
        sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
        "-m", "sgformer_hloc.dense"]
    cmd = launch + ["--pairs", str(pairs), "--images", str(world["images"]), "--weights",
                    str(matchers.DEMO_WEIGHTS), "--resize-max", RESIZE, "--num-workers", "0", *extra]
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), **(env or {})}
    proc = subprocess.run(cmd, cwd=REPO, env=full_env, capture_output=True, text=True, timeout=240)
    if check:
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return proc


def outputs(folder: Path, pairs: Path) -> tuple[Path, Path]:
    conf_out = "matches-sgformer_aachen"
    return folder / f"feats_{conf_out}.h5", folder / f"{conf_out}_{pairs.stem}.h5"


def test_two_gloo_ranks_write_the_single_process_files(world, tmp_path, caplog):
    single, sharded = tmp_path / "single", tmp_path / "sharded"
    run_dense(world, world["db_pairs"], 1, "--export-dir", str(single))
    proc = run_dense(world, world["db_pairs"], 2, "--export-dir", str(sharded),
                     "--stats", str(tmp_path / "stats.json"))
    assert "rank 1" in proc.stderr and "on 2 processes" in proc.stderr
    for a, b in zip(outputs(single, world["db_pairs"]), outputs(sharded, world["db_pairs"])):
        assert_same(a, b)
    assert sorted(p.name for p in sharded.iterdir()) == sorted(p.name for p in outputs(sharded, world["db_pairs"]))
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["world_size"] == 2 and stats["pairs_matched"] == len(hio.parse_pairs(world["db_pairs"]))

    # hloc reads the merged files (its io module where installed, else the tests' stand-in)
    if importlib.util.find_spec("hloc") is None:
        sys.path.append(str(STUB))
    from hloc.utils.io import get_keypoints, get_matches
    feats, matches = outputs(sharded, world["db_pairs"])
    for a, b in hio.parse_pairs(world["db_pairs"]):
        m, s = get_matches(matches, a, b)
        k0, k1 = get_keypoints(feats, a), get_keypoints(feats, b)
        assert len(m) > 20 and m[:, 0].max() < len(k0) and m[:, 1].max() < len(k1) and len(s) == len(m)

    # the localization job takes the merged files as its reference matches (no re-matching)
    loc = load_job("localize")
    setup = matching_setup("sgformer", "sgformer_aachen", str(matchers.DEMO_WEIGHTS), resize_max=int(RESIZE))
    with caplog.at_level(logging.INFO, logger="sgformer_hloc.dense"):
        report = loc.main(world["model"], world["images"], str(world["root"] / aachen.QUERY_GLOB), sharded,
                          world["retrieval_pairs"], db_pairs=world["db_pairs"], num_loc=3,
                          ground_truth=world["ground_truth"], setup=setup)
    assert "All pairs exist. Skipping dense matching." in caplog.text
    assert report["reference"]["num_points3D"] > 50 and report["num_localized"] >= 2


def test_killed_rank_and_killed_merge_then_rerun(world, tmp_path):
    """A first batch of pairs, then the full list killed twice (a rank while matching, rank 0 while
    writing): the files still open and hold the first batch; the rerun gives what an uninterrupted
    single process gives for the same two runs."""
    ref, out = tmp_path / "ref", tmp_path / "out"

    def files(folder: Path) -> list[str]:
        return ["--features", str(folder / "feats.h5"), "--matches", str(folder / "matches.h5")]

    for pairs in (world["first_pairs"], world["db_pairs"]):
        run_dense(world, pairs, 1, *files(ref))
    run_dense(world, world["first_pairs"], 2, *files(out))
    first = tmp_path / "first"
    shutil.copytree(out, first)

    kills = [{dense.ENV_CRASH_AFTER: "1", dense.ENV_CRASH_RANK: "1"},  # rank 1 after one pair
             {dense.ENV_CRASH_IN: "matches", dense.ENV_CRASH_RANK: "0"}]  # rank 0 inside the merge
    for env in kills:
        proc = run_dense(world, world["db_pairs"], 2, *files(out), env=env, check=False)
        assert proc.returncode != 0 and "Injected crash" in proc.stderr, proc.stderr[-3000:]
        for name in ("feats.h5", "matches.h5"):  # they open and still hold the first batch
            assert_same(out / name, first / name)
        work = out / "matches.h5.sgformer-work"
        assert any(work.glob("journal.rank*.bin"))
    run_dense(world, world["db_pairs"], 2, *files(out))
    for name in ("feats.h5", "matches.h5"):
        assert_same(out / name, ref / name)
    assert sorted(p.name for p in out.iterdir()) == ["feats.h5", "matches.h5"]


def test_main_with_explicit_ranks_rejects_a_bad_rank(world, tmp_path):
    with pytest.raises(ValueError, match="outside world_size"):
        dense.main({"output": "x", "max_error": 2, "cell_size": 8}, world["db_pairs"], world["images"],
                   tmp_path, world_size=2, rank=2)


def test_refused_sharded_run_stops_every_rank_and_leaves_nothing(world, tmp_path):
    pairs = tmp_path / "pairs-missing.txt"
    hio.write_pairs(pairs, [("db/0000.jpg", "db/0001.jpg"), ("db/0000.jpg", "db/missing.jpg")])
    out = tmp_path / "out"
    proc = run_dense(world, pairs, 2, "--export-dir", str(out), check=False)
    assert proc.returncode != 0
    assert "missing.jpg" in proc.stderr and "Rank 0 refused the run" in proc.stderr
    assert not out.exists() or not any(out.iterdir())
