"""GPU check, for when a GPU machine is lent (a few minutes at most; also runs on CPU at small sizes).

1. AMP against fp32: the shipped weights match the same generated pairs in fp32 and under autocast
   (bf16 where supported, else fp16); agreement = the fraction of fp32 matches (same coarse cell of
   image 0) that AMP also returns with its image-1 point within 1 px, and the median point shift.
2. The trainer's own ``outdoor`` training step at 832x832 (the paper's MegaDepth size), batch
   ``--batch``: supervision + forward + loss + backward + AdamW under the trainer's AMP setting
   (bf16/fp16 on CUDA, off on CPU); peak memory and median seconds/step.
3. Inference pairs/s at 1024x768 for ``outdoor`` and ``tiny`` (fp32 and AMP) beside kornia's LoFTR
   architecture (random weights: speed does not depend on them), same process, same pair.

    python benchmarks/gpu_check.py                       # on the GPU machine
    python benchmarks/gpu_check.py --device cpu --train-size 256 --infer-size 320 240 --steps 2   # smoke
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

import sgformer_hloc
from sgformer_hloc import synthetic
from sgformer_hloc.train.data.homography import HomographyPairs
from sgformer_hloc.train.trainer import Trainer


def amp_dtype(device: torch.device) -> torch.dtype:
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def pairs_folder(root: Path, n: int = 4, size: int = 1024) -> Path:
    for k in range(n):
        synthetic.write_image(root / f"tex{k}.png", synthetic.procedural_texture(100 + k, size, size, "mixed"))
    return root


def amp_agreement(model: torch.nn.Module, dataset: HomographyPairs, device: torch.device, n: int) -> dict:
    agree, shifts, counts = [], [], []
    for k in range(n):
        s = dataset.get(k, seed=k)
        data = {"image0": s["image0"][None].to(device), "image1": s["image1"][None].to(device)}
        with torch.inference_mode():
            ref = model(data)
            with torch.autocast(device.type, dtype=amp_dtype(device)):
                amp = model(data)
        k0r, k1r = ref["keypoints0"].float().cpu().numpy(), ref["keypoints1"].float().cpu().numpy()
        k0a, k1a = amp["keypoints0"].float().cpu().numpy(), amp["keypoints1"].float().cpu().numpy()
        lookup = {tuple(p): q for p, q in zip(np.round(k0a).astype(int).tolist(), k1a)}
        d = [np.linalg.norm(lookup[tuple(p)] - q) for p, q in zip(np.round(k0r).astype(int).tolist(), k1r)
             if tuple(p) in lookup]
        agree.append(sum(x < 1.0 for x in d) / max(len(k0r), 1))
        shifts += d
        counts.append((len(k0r), len(k0a)))
    return {"dtype": str(amp_dtype(device)).replace("torch.", ""), "agreement": float(np.mean(agree)),
            "median_shift_px": float(np.median(shifts)) if shifts else None,
            "matches_fp32_amp": counts}


def train_step_check(device: torch.device, size: int, batch: int, steps: int, folder: Path, out: Path) -> dict:
    """Time the trainer's own step (:meth:`Trainer.train_step`: supervision, AMP forward, loss,
    backward, clipping, AdamW) for the ``outdoor`` preset on homography pairs of side ``size``."""
    cfg = {"output_dir": str(out), "device": device.type, "model": {"preset": "outdoor"},
           "data": {"train": [{"type": "homography", "images": str(folder), "size": size}], "batch_size": batch,
                    "n_samples_per_subset": (steps + 1) * batch},
           "optim": {"warmup_steps": 0}, "train": {"max_steps": steps + 1, "progress": False, "resume": None}}
    trainer = Trainer(cfg)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times, stats = [], {}
    try:
        for step, batch_data in zip(range(steps + 1), trainer.loader):
            sync(device)
            t0 = time.perf_counter()
            stats = trainer.train_step(batch_data)
            sync(device)
            if step:  # the first step warms up (allocator, kernels) and is not timed
                times.append(time.perf_counter() - t0)
    finally:
        trainer.close()
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else None
    amp = str(trainer.amp_dtype).replace("torch.", "") if trainer.amp_dtype else "off"
    return {"size": size, "batch": batch, "amp": amp, "steps": len(times),
            "sec_per_step": statistics.median(times), "peak_memory_gib": peak, "loss": stats.get("loss")}


def inference_speed(device: torch.device, width: int, height: int, runs: int) -> dict:
    import kornia.feature as KF

    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        models = {"loftr (kornia, random)": KF.LoFTR(pretrained=None).eval(),
                  "sgformer outdoor": sgformer_hloc.build_model(preset="outdoor"),
                  "sgformer tiny": sgformer_hloc.build_model(preset="tiny")}
    g = torch.Generator().manual_seed(0)
    data = {f"image{i}": torch.rand(1, 1, height, width, generator=g).to(device) for i in (0, 1)}
    out = {}
    for name, model in models.items():
        model.to(device)
        for label, dtype in (("fp32", None), ("amp", amp_dtype(device))):
            times = []
            for r in range(runs + 1):
                sync(device)
                t0 = time.perf_counter()
                with torch.inference_mode(), torch.autocast(device.type, dtype=dtype or torch.float32,
                                                            enabled=dtype is not None):
                    model(data)
                sync(device)
                if r:
                    times.append(time.perf_counter() - t0)
            out[f"{name} {label}"] = 1.0 / statistics.median(times)
        model.cpu()
    base = out["loftr (kornia, random) fp32"]
    return {"size": [width, height], "pairs_per_s": out,
            "ratio_to_loftr_fp32": {k: v / base for k, v in out.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda", help="cuda (default) or cpu (smoke test)")
    parser.add_argument("--weights", default="demo", help="weights of the AMP check (default: demo)")
    parser.add_argument("--pairs", type=int, default=8, help="pairs of the AMP check (default: %(default)s)")
    parser.add_argument("--train-size", type=int, default=832, help="training step side (default: %(default)s)")
    parser.add_argument("--batch", type=int, default=1, help="training batch per GPU (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=5, help="timed training steps (default: %(default)s)")
    parser.add_argument("--infer-size", type=int, nargs=2, default=(1024, 768), metavar=("W", "H"))
    parser.add_argument("--runs", type=int, default=5, help="timed inference runs (default: %(default)s)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("no CUDA device (use --device cpu for a smoke test)")
    report = {"device": torch.cuda.get_device_name() if device.type == "cuda" else "cpu",
              "torch": torch.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        folder = pairs_folder(Path(tmp), size=max(args.train_size, 512))
        model = sgformer_hloc.build_model(weights=args.weights).to(device)
        report["amp_agreement"] = amp_agreement(model, HomographyPairs(folder, size=512), device, args.pairs)
        print("AMP vs fp32:", json.dumps(report["amp_agreement"]), flush=True)
        report["train_step"] = train_step_check(device, args.train_size, args.batch, args.steps, folder,
                                                Path(tmp) / "run")
        print("outdoor training step:", json.dumps(report["train_step"]), flush=True)
    report["inference"] = inference_speed(device, *args.infer_size, args.runs)
    print("inference pairs/s:", json.dumps(report["inference"], indent=1), flush=True)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
