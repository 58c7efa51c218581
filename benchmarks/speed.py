"""Speed, memory and FLOPs of SGFormer (outdoor, tiny) against kornia's LoFTR architecture.

Same 640x480 gray pair, same process, same thread count; rounds interleave the models so that
machine noise hits all of them alike. Peak memory is measured per model in a fresh subprocess
(peak RSS is a per-process high-water mark). Random weights for all: speed does not depend on
them, except through the number of coarse matches that reach the fine stage (printed).

    python benchmarks/speed.py [--runs 5] [--threads 2] [--size 640 480]

``--end-to-end``: instead, ``matcher.match(image0, image1)`` of :mod:`sgformer_hloc.matchers` on a
real pair (default: the MegaDepth sample pair of ../shared/data, else a rendered pair) at
``--resize-max`` (default 640): the shipped SGFormer weights, OpenCV SIFT and the pretrained
baselines (``disk_lg``, ``aliked_lg``, ``xfeat``, ``xfeat_lg``) when installed; detection of both
images included (their caches are cleared every run); ratio to SIFT, matches per pair.

    python benchmarks/speed.py --end-to-end [--runs 3] [--threads 2] [--resize-max 640]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
import warnings
from collections import defaultdict
from pathlib import Path

import torch

MODELS = ("loftr", "sgformer-outdoor", "sgformer-tiny")


def build(name: str) -> tuple[torch.nn.Module, dict[str, torch.nn.Module]]:
    """The model and its parts to time (name -> submodule)."""
    warnings.simplefilter("ignore")
    torch.manual_seed(0)
    if name == "loftr":
        import kornia.feature as KF

        model = KF.LoFTR(pretrained=None).eval()
        parts = {"backbone (ResNet-FPN)": model.backbone, "coarse transformer": model.loftr_coarse,
                 "coarse matching": model.coarse_matching, "fine preprocess": model.fine_preprocess,
                 "fine transformer": model.loftr_fine, "fine matching": model.fine_matching}
        return model, parts
    import sgformer_hloc

    model = sgformer_hloc.build_model(preset=name.split("-")[1])
    bb = model.backbone
    parts = {"stage 1 (TSA, 1/2)": bb.stages[0], "stage 2 (TSA, 1/4)": bb.stages[1],
             "stage 3 (self/cross, 1/8)": bb.stages[2], "stage 4 (self/cross, 1/16)": bb.stages[3],
             "FPN": bb.fpn, "coarse matching": model.coarse_matching,
             "fine preprocess": model.fine_preprocess, "fine matching": model.fine_matching}
    return model, parts


def pair(width: int, height: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    base = torch.nn.functional.avg_pool2d(torch.rand(1, 1, height, width + 32, generator=g), 5, 1, 2)
    return {"image0": base[..., :width].contiguous(), "image1": base[..., 32:].contiguous()}


def attach_timers(parts: dict[str, torch.nn.Module], sink: dict[str, float]) -> None:
    for label, module in parts.items():
        def pre(_m, _i, label=label):
            sink[label + "@start"] = time.perf_counter()

        def post(_m, _i, _o, label=label):
            sink[label] = sink.get(label, 0.0) + time.perf_counter() - sink.pop(label + "@start")

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)


def count_flops(model: torch.nn.Module, data: dict) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        model(dict(data))
    return counter.get_total_flops()


def worker(name: str, width: int, height: int, threads: int) -> None:
    """Subprocess: build, run twice, print peak RSS (MB) as JSON."""
    torch.set_num_threads(threads)
    model, _ = build(name)
    data = pair(width, height)
    with torch.inference_mode():
        for _ in range(2):
            model(dict(data))
    # VmHWM, not ru_maxrss: the latter keeps the parent's high-water mark across fork + exec
    status = Path("/proc/self/status").read_text()
    peak = int(next(line for line in status.splitlines() if line.startswith("VmHWM")).split()[1]) / 1024
    print(json.dumps({"peak_rss_mb": peak}))


def real_pair() -> tuple[str, "np.ndarray", "np.ndarray"]:
    """The MegaDepth sample pair of ../shared/data, else a rendered pair of the town square."""
    from sgformer_hloc import synthetic
    from sgformer_hloc.images import read_image

    mega = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "megadepth_sample"
    images = sorted(mega.glob("*.jpg"))
    if len(images) >= 2:
        return "MegaDepth sample pair", read_image(images[0], grayscale=False), read_image(images[1], grayscale=False)
    world = synthetic.town_square(0)
    import numpy as np

    rng = np.random.default_rng(0)
    cams = synthetic.scattered_cameras(rng, world, 2, (1024, 768))
    return "rendered pair", *(synthetic.render(world, c).image for c in cams)


def end_to_end(specs: list[str], runs: int, resize_max: int) -> None:
    """Time ``match()`` of each matcher on the same real pair, interleaved rounds."""
    from sgformer_hloc import matchers

    label, im0, im1 = real_pair()
    built = {s: matchers.load(s, resize_max=resize_max) for s in specs}
    times, counts = defaultdict(list), {}
    for spec, m in built.items():  # warm-up
        counts[spec] = len(m.match(im0, im1)["scores"])
    for _ in range(runs):
        for spec, m in built.items():
            getattr(m, "_cache", {}).clear()  # sparse baselines cache detections by content
            t = time.perf_counter()
            m.match(im0, im1)
            times[spec].append(time.perf_counter() - t)
    base = statistics.median(times["sift"]) if "sift" in times else None
    print(f"\n{label} ({im0.shape[1]}x{im0.shape[0]}, {im1.shape[1]}x{im1.shape[0]}) -> longest side "
          f"{resize_max}, {torch.get_num_threads()} threads, median of {runs} runs, both detections included\n")
    print("| matcher | s / pair | ratio to SIFT | matches |")
    print("|---|---|---|---|")
    for spec in specs:
        med = statistics.median(times[spec])
        print(f"| {spec} | {med:.2f} | {med / base:.2f} | {counts[spec]} |" if base else
              f"| {spec} | {med:.2f} | - | {counts[spec]} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5, help="timed runs per model (default: 5)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default: 2)")
    parser.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    parser.add_argument("--models", default=",".join(MODELS), help="comma-separated subset of " + ",".join(MODELS))
    parser.add_argument("--end-to-end", action="store_true",
                        help="time matchers.load(...).match() on a real pair instead (see above)")
    parser.add_argument("--matchers", default=None,
                        help="--end-to-end: comma-separated specs (default: sgformer, sift and the installed baselines)")
    parser.add_argument("--resize-max", type=int, default=640, help="--end-to-end: longest side (default: 640)")
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    w, h = args.size
    if args.end_to_end:
        from sgformer_hloc import baselines

        torch.set_num_threads(args.threads)
        specs = (args.matchers.split(",") if args.matchers else
                 ["sgformer", "sift"] + [b for b in baselines.NAMES if baselines.available(b)])
        return end_to_end(specs, args.runs, args.resize_max)
    if args.worker:
        return worker(args.worker, w, h, args.threads)
    torch.set_num_threads(args.threads)
    names = args.models.split(",")
    data = pair(w, h)
    built = {n: build(n) for n in names}
    times, parts_time, matches = defaultdict(list), {n: defaultdict(list) for n in names}, {}
    sinks = {n: {} for n in names}
    for n, (model, parts) in built.items():
        attach_timers(parts, sinks[n])
        with torch.inference_mode():  # warm-up
            matches[n] = len(model(dict(data))["keypoints0"])
    for _ in range(args.runs):
        for n, (model, _) in built.items():
            sinks[n].clear()
            with torch.inference_mode():
                t = time.perf_counter()
                model(dict(data))
                times[n].append(time.perf_counter() - t)
            for label, sec in sinks[n].items():
                parts_time[n][label].append(sec)
    flops = {n: count_flops(built[n][0], data) for n in names}
    peak = {}
    for n in names:
        res = subprocess.run([sys.executable, __file__, "--worker", n, "--size", str(w), str(h),
                              "--threads", str(args.threads)], capture_output=True, text=True, check=True)
        peak[n] = json.loads(res.stdout.strip().splitlines()[-1])["peak_rss_mb"]
    base = statistics.median(times["loftr"]) if "loftr" in times else None
    print(f"\n{w}x{h} gray pair, {args.threads} threads, median of {args.runs} runs, "
          f"torch {torch.__version__}\n")
    print("| model | params | s / pair | ratio to LoFTR | GFLOP / pair | GFLOP/s | peak RSS (MB) | coarse matches |")
    print("|---|---|---|---|---|---|---|---|")
    for n in names:
        med = statistics.median(times[n])
        params = sum(p.numel() for p in built[n][0].parameters())
        ratio = f"{med / base:.2f}" if base else "-"
        print(f"| {n} | {params / 1e6:.2f} M | {med:.2f} | {ratio} | {flops[n] / 1e9:.1f} | "
              f"{flops[n] / 1e9 / med:.1f} | {peak[n]:.0f} | {matches[n]} |")
    for n in names:
        med = statistics.median(times[n])
        print(f"\n{n}: where the time goes (median s, share of the forward)\n")
        print("| part | s | share |")
        print("|---|---|---|")
        for label, vals in parts_time[n].items():
            s = statistics.median(vals)
            print(f"| {label} | {s:.3f} | {100 * s / med:.0f}% |")


if __name__ == "__main__":
    main()
