"""Throughput of hloc-style dense matching (``sgformer_hloc.dense.main``).

Renders a small synthetic scene (``sgformer_hloc.synthetic``), then runs the reference pass of each
``--matchers`` entry (default ``sgformer,sift``) through the same ``dense.main`` at the
``sgformer_aachen`` conf (1024 px): SGFormer with the shipped weights (``--weights``, default
``demo``; ``--weights none`` for the ``--preset`` with random weights), OpenCV SIFT through the same
aggregation (``matching.matching_setup``). Reports pairs/s and the share of the wall time spent
outside the matcher's forward (image decoding stalls, aggregation, HDF5 writing, setup; target
<= 10 %), one column per matcher. Prints a markdown table.

    python benchmarks/dense.py                      # 20 pairs, 1024 px, 2 threads
    python benchmarks/dense.py --pairs 40 --threads 4 --num-workers 2 --device cuda

``--world-size N`` compares one process with N processes (``torchrun --nproc_per_node N -m
sgformer_hloc.dense``, one torch thread each unless ``--threads``) on the same pairs, each run
through the command line into a fresh folder (model loading and process start-up included in the
whole-run rate)::

    python benchmarks/dense.py --world-size 2 --pairs 24 --resize-max 640 --weights demo
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

logger = logging.getLogger("benchmarks.dense")


def make_images(folder: Path, num_images: int, size: tuple[int, int], seed: int = 0) -> list[str]:
    """Views of a textured ground + facade along a short track (neighbours overlap)."""
    from sgformer_hloc import synthetic as syn
    rng = np.random.default_rng(seed)
    ground = syn.Plane.from_rectangle([-12, 16, 0], [1, 0, 0], [0, -1, 0], 24, 24,
                                      syn.procedural_texture(rng, 1024, 1024, "ground"), "ground")
    facade = syn.Plane.from_rectangle([-12, 16, 10], [1, 0, 0], [0, 0, -1], 24, 10,
                                      syn.procedural_texture(rng, 512, 1024, "facade"), "facade")
    world = syn.World([ground, facade])
    names = []
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(num_images):
        x = -4 + 8 * i / max(1, num_images - 1)
        cam = syn.Camera.looking_at([x, -2, 1.7], [x * 0.5, 14, 3], size[0], size[1], 60.0)
        name = f"{i:04d}.jpg"
        cv2.imwrite(str(folder / name), cv2.cvtColor(syn.render(world, cam, supersample=1).image,
                                                     cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        names.append(name)
    return names


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pairs", type=int, default=20)
    parser.add_argument("--resize-max", type=int, default=1024)
    parser.add_argument("--size", type=int, nargs=2, default=(1024, 768), metavar=("W", "H"))
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--num-workers", type=int, default=None,
                        help="DataLoader workers (default: dense.default_num_workers())")
    parser.add_argument("--preset", default="tiny", help="with --weights none: the random-weight preset")
    parser.add_argument("--weights", default="demo", help="SGFormer checkpoint (default: demo, the shipped one)")
    parser.add_argument("--matchers", default="sgformer,sift",
                        help="comma-separated matchers of matching.matching_setup (default: sgformer,sift)")
    parser.add_argument("--device", default=None)
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--world-size", type=int, default=None,
                        help="compare 1 and N processes through torchrun (threads per process: "
                             "--threads, default 1 here)")
    args = parser.parse_args()
    if str(args.weights).lower() == "none":
        args.weights = None
    if args.world_size is not None and "--threads" not in sys.argv:
        args.threads = 1
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    torch.set_num_threads(args.threads)
    from sgformer_hloc import dense
    from sgformer_hloc import io as hio

    tmp = tempfile.TemporaryDirectory() if args.workdir is None else None
    root = Path(tmp.name) if tmp else args.workdir
    num_images = max(3, math.ceil(args.pairs / 2) + 2)
    t0 = time.perf_counter()
    names = make_images(root / "images", num_images, tuple(args.size))
    pairs = [(names[i], names[j]) for i in range(len(names)) for j in (i + 1, i + 2)
             if j < len(names)][: args.pairs]
    hio.write_pairs(root / "pairs.txt", pairs)
    logger.warning("rendered %d images in %.1f s", num_images, time.perf_counter() - t0)

    if args.world_size is not None:
        compare_world_sizes(args, root, names)
        if tmp:
            tmp.cleanup()
        return
    from sgformer_hloc.matching import matching_setup

    columns = {}
    for name in args.matchers.split(","):
        setup = matching_setup(name, "sgformer_aachen", weights=args.weights, preset=args.preset,
                               resize_max=args.resize_max, device=args.device)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            dense.main(setup.conf, root / "pairs.txt", root / "images", root / f"out-{name}",
                       num_workers=args.num_workers, device=args.device, overwrite=True,
                       matcher=setup.hook)
        columns[setup.label] = dense.last_stats
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    workers = dense.default_num_workers() if args.num_workers is None else args.num_workers
    print(f"{device}, {args.threads} torch threads, {workers} decoding workers; images "
          f"{args.size[0]} x {args.size[1]} -> resize_max {args.resize_max}; sgformer: "
          f"{args.weights or args.preset + ' (random)'}\n")
    rows = [
        ("pairs", lambda s: f"{s.pairs_matched}"),
        ("wall time of dense.main (s)", lambda s: f"{s.wall:.2f}"),
        ("pairs/s (matching loop)", lambda s: f"{s.pairs_per_s:.3f}"),
        ("pairs/s (whole run)", lambda s: f"{s.pairs_matched / s.wall:.3f}"),
        ("matcher forward (s)", lambda s: f"{s.forward:.2f}"),
        ("setup: pairs, image checks, journal (s)", lambda s: f"{s.setup:.2f}"),
        ("model build (s)", lambda s: f"{s.model_build:.2f}"),
        ("matching loop outside forward (s)", lambda s: f"{s.matching - s.model_build - s.forward:.2f}"),
        ("aggregation (s)", lambda s: f"{s.aggregation:.2f}"),
        ("HDF5 writing + commit (s)", lambda s: f"{s.writing:.2f}"),
        ("keypoints / image", lambda s: f"{s.keypoints_per_image:.0f}"),
        ("**share outside the forward**", lambda s: f"**{100 * s.outside_forward:.1f} %**"),
    ]
    print("| quantity | " + " | ".join(columns) + " |\n|---|" + "---|" * len(columns))
    for label, fmt in rows:
        print(f"| {label} | " + " | ".join(fmt(st) for st in columns.values()) + " |")
    if tmp:
        tmp.cleanup()


def compare_world_sizes(args: argparse.Namespace, root: Path, names: list[str]) -> None:
    """The same pairs through ``python -m sgformer_hloc.dense`` (with T and N x T threads) and
    torchrun with N processes of T threads."""
    repo = Path(__file__).resolve().parents[1]
    n, t = args.world_size, args.threads
    rows = []
    for world, threads in dict.fromkeys([(1, t), (1, n * t), (n, t)]):
        launch = [sys.executable, "-m", "sgformer_hloc.dense"] if world == 1 else [
            sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={world}",
            "-m", "sgformer_hloc.dense"]
        stats_path = root / f"stats-{world}x{threads}.json"
        cmd = launch + ["--pairs", str(root / "pairs.txt"), "--images", str(root / "images"),
                        "--export-dir", str(root / f"out-{world}x{threads}"), "--resize-max",
                        str(args.resize_max), "--stats", str(stats_path), "--quiet"]
        cmd += ["--weights", args.weights] if args.weights else ["--preset", args.preset]
        if args.num_workers is not None:
            cmd += ["--num-workers", str(args.num_workers)]
        if args.device:
            cmd += ["--device", args.device]
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(repo)}
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"{world} process(es) x {threads} thread(s) failed:\n{proc.stderr[-3000:]}")
        rows.append((world, threads, json.loads(stats_path.read_text()), wall))
    base = rows[0][2]["pairs_per_s"]
    print(f"{rows[0][2]['pairs_total']} pairs, {args.size[0]} x {args.size[1]} -> {args.resize_max} px, "
          f"weights {args.weights or args.preset + ' (random)'}\n")
    print("| processes x torch threads | pairs/s (matching loop) | vs 1 x {t} | pairs/s (whole command, "
          "start-up included) | wall of the command (s) |\n|---|---|---|---|---|".format(t=t))
    for world, threads, st, wall in rows:
        print(f"| {world} x {threads} | {st['pairs_per_s']:.3f} | {st['pairs_per_s'] / base:.2f}x | "
              f"{st['pairs_total'] / wall:.3f} | {wall:.1f} |")


if __name__ == "__main__":
    main()
