"""Trainer: overfitting one pair, exact resume after an interrupt, checkpoints, config overrides."""

from __future__ import annotations

import csv
import os
import signal
import time
from pathlib import Path

import pytest
import torch

import sgformer_hloc
from sgformer_hloc.train import load_config, train
from sgformer_hloc.train.config import parse_overrides
from sgformer_hloc.train.trainer import StopRequest, get_rng_state, lr_factor, set_rng_state


@pytest.fixture(scope="module")
def image_dir(tmp_path_factory) -> Path:
    from sgformer_hloc import synthetic as syn

    d = tmp_path_factory.mktemp("train_images")
    for k in range(3):
        syn.write_image(d / f"tex{k}.png", syn.procedural_texture(10 + k, 192, 256))
    return d


def _cfg(image_dir: Path, out: Path, **over) -> dict:
    cfg = {
        "seed": 3, "output_dir": str(out), "num_threads": 1,
        "model": {"preset": "tiny"},
        "data": {"train": [{"type": "homography", "images": str(image_dir), "size": 128}],
                 "n_samples_per_subset": 20},
        "optim": {"lr": 1e-3, "reference_batch": 1, "warmup_steps": 0, "schedule": "constant",
                  "grad_clip": 1.0},
        "train": {"max_steps": 6, "epochs": None, "log_every": 1, "ckpt_every": 1000, "val_every": 1000,
                  "plot_every": 1000, "progress": False},
    }
    return load_config(cfg, over)


def _losses(run: Path) -> dict[int, str]:
    return {int(r["step"]): r["loss"] for r in _read(run / "log.csv")}


def test_overfits_one_pair(image_dir, tmp_path):
    cfg = _cfg(image_dir, tmp_path / "overfit", **{
        "data": {"train": [{"type": "homography", "images": [str(image_dir / "tex0.png")], "size": 128,
                            "fixed_seed": 0, "illumination": {"p": 0.0},
                            "viewpoint": {"rotation_deg": 10, "perspective": 0.05}}],
                 "n_samples_per_subset": 50},
        "train": {"max_steps": 50}})
    tic = time.time()
    res = train(cfg)
    elapsed = time.time() - tic
    losses = [r["loss"] for r in res.history]
    assert len(losses) == 50 and res.stop_reason == "finished"
    assert losses[0] / min(losses[-5:]) >= 5.0, losses
    assert elapsed < 60, elapsed
    # the final checkpoint loads with the model API; curves and logs are there
    model = sgformer_hloc.build_model(weights=res.final_checkpoint)
    assert model.conf["preset"] == "tiny" and not model.training
    assert (res.output_dir / "curves.png").is_file() and (res.output_dir / "last.pt").is_file()


def _read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_interrupt_and_resume_reproduces_the_uninterrupted_run(image_dir, tmp_path):
    val = {"val": {"images": str(image_dir), "size": 128, "num_pairs": 2}, "train": {"val_every": 3}}
    ref = train(_cfg(image_dir, tmp_path / "ref", **val))
    assert ref.step == 6

    def interrupt(trainer, stats):
        if trainer.step == 2:  # Ctrl-C while step 3 is on its way: stop after step 3, checkpoint
            os.kill(os.getpid(), signal.SIGINT)

    run = tmp_path / "run"
    first = train(_cfg(image_dir, run, **val), callbacks=[interrupt])
    assert first.step == 3 and first.stop_reason == "SIGINT" and first.final_checkpoint is None
    state = torch.load(run / "last.pt", map_location="cpu", weights_only=True)["train_state"]
    assert state["step"] == 3 and state["epoch_batches"] == 3
    second = train(_cfg(image_dir, run, **val))
    assert second.step == 6 and [r["step"] for r in second.history] == [4, 5, 6]
    assert _losses(run) == _losses(tmp_path / "ref")  # bitwise-equal losses, steps 1..6
    val_rows = _read(run / "val.csv")
    assert [r["step"] for r in val_rows] == ["3", "6"] and val_rows == _read(tmp_path / "ref" / "val.csv")


def test_sigterm_sets_a_clean_stop_request():
    stop = StopRequest()
    stop.install()
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.reason == "SIGTERM"
    finally:
        stop.restore()
    assert signal.getsignal(signal.SIGTERM) is not stop._handle


def test_rng_state_roundtrip_is_weights_only_safe(tmp_path):
    state = get_rng_state()
    torch.save(state, tmp_path / "rng.pt")
    a = torch.rand(3)
    set_rng_state(torch.load(tmp_path / "rng.pt", weights_only=True))
    assert torch.equal(torch.rand(3), a)


def test_lr_schedule_and_scaling():
    o = load_config()["optim"]
    assert lr_factor(0, o, 100, 100, 10000) == pytest.approx(0.1)
    assert lr_factor(50, o, 100, 100, 10000) == pytest.approx(0.55)
    assert lr_factor(100, o, 100, 100, 10000) == 1.0
    assert lr_factor(79, o, 10, 10, 1000) == 1.0
    assert lr_factor(80, o, 10, 10, 1000) == 0.5  # LoFTR's milestones: epochs 8, 12, ...
    assert lr_factor(120, o, 10, 10, 1000) == 0.25
    cos = {**o, "schedule": "cosine", "min_lr_factor": 0.0}
    assert lr_factor(1000, cos, 100, 10, 1000) == pytest.approx(0.0, abs=1e-9)


def test_recipes_and_ablation_overrides():
    for name in ("megadepth_outdoor", "homography_tiny_cpu"):
        cfg = load_config(name, ["model.tsa_attention=linear", "model.tsa_rope=false", "optim.lr=2e-4"])
        assert cfg["model"]["tsa_attention"] == "linear" and cfg["model"]["tsa_rope"] is False
        assert cfg["optim"]["lr"] == 2e-4
    md = load_config("megadepth_outdoor")
    assert md["model"]["preset"] == "outdoor" and md["data"]["train"][0]["img_resize"] == 832
    assert md["optim"]["lr"] == 4e-4 and md["optim"]["reference_batch"] == 4
    assert "0148" in md["data"]["train"][0]["exclude_scenes"]
    with pytest.raises(KeyError):
        load_config("homography_tiny_cpu", ["optim.lrr=1"])
    assert parse_overrides(["a.b=[1, 2]", "c=null"]) == {"a": {"b": [1, 2]}, "c": None}
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = sgformer_hloc.build_model(preset="tiny", tsa_attention="linear", tsa_rope=False)
    assert m.conf["tsa_attention"] == "linear" and m.conf["tsa_rope"] is False


def test_recipe_base_layers_and_fine_tune_recipe(tmp_path):
    ft = load_config("homography_tiny_cpu_ft")
    base = load_config("homography_tiny_cpu")
    assert ft["init_weights"] and ft["output_dir"] != base["output_dir"]
    assert ft["num_threads"] == base["num_threads"] and ft["val"] == base["val"]  # inherited
    assert ft["data"]["train"][0]["viewpoint"]["scale"] == [0.6, 1.7]  # lists replaced, not merged
    (tmp_path / "a.yaml").write_text(f"base: {tmp_path / 'b.yaml'}\n")
    (tmp_path / "b.yaml").write_text(f"base: {tmp_path / 'a.yaml'}\n")
    with pytest.raises(ValueError, match="cycle"):
        load_config(tmp_path / "a.yaml")


@pytest.mark.parametrize("name", sorted(p.stem for p in (Path(sgformer_hloc.__file__).parent / "configs").glob("*.yaml")))
def test_every_shipped_recipe_loads(name):
    """A typo in a shipped recipe (an unknown key, a broken base) fails here, not an hour into a run."""
    cfg = load_config(name)
    assert cfg["output_dir"] == f"runs/{name}" and cfg["data"]["train"]
    for source in cfg["data"]["train"]:
        assert source["type"] in {"homography", "rendered", "teacher", "multiview", "megadepth"}, source


def test_loftr_baseline_trains_and_loads_as_loftr_matcher(image_dir, tmp_path):
    """kornia's LoFTR architecture under the same trainer (the Table 8 baseline): it learns one
    pair, and its checkpoint is a ``loftr:PATH`` matcher with the same weights."""
    from sgformer_hloc import matchers
    from sgformer_hloc.train.loftr_baseline import TrainableLoFTR, build_loftr

    assert 2.4e6 < sum(p.numel() for p in build_loftr({"preset": "tiny"}).parameters()) < 2.8e6
    cfg = _cfg(image_dir, tmp_path / "loftr", **{
        "model": {"arch": "kornia_loftr", "preset": "tiny", "match_coarse": {"train_pad_num_gt_min": 50}},
        "data": {"train": [{"type": "homography", "images": [str(image_dir / "tex0.png")], "size": 128,
                            "fixed_seed": 0, "illumination": {"p": 0.0},
                            "viewpoint": {"rotation_deg": 10, "perspective": 0.05}}],
                 "n_samples_per_subset": 30},
        "train": {"max_steps": 30}})
    res = train(cfg)
    losses = [r["loss"] for r in res.history]
    assert losses[0] / min(losses[-5:]) >= 2.0, losses
    payload = torch.load(res.final_checkpoint, weights_only=True)
    assert payload["conf"]["arch"] == "kornia_loftr"
    m = matchers.load(f"loftr:{res.final_checkpoint}")
    net = build_loftr({"preset": "tiny"}, str(res.final_checkpoint))
    assert isinstance(net, TrainableLoFTR)
    for (k, a), b in zip(m.net.state_dict().items(), net.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(ValueError, match="model.arch"):
        train(_cfg(image_dir, tmp_path / "bad", **{"model": {"arch": "superglue"}}))
