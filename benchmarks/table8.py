"""The paper's Table 8 ablation and its retrained-LoFTR baseline, at small scale: four models
trained with the identical recipe, budget (steps) and seed, evaluated on the same pairs.

Rows: full SGFormer (``tiny``), TSA with LoFTR's linear attention instead of structure attention
(``model.tsa_attention=linear``), TSA without RoPE (``model.tsa_rope=false``), and kornia's LoFTR
architecture shrunk to about the same parameter count (``model.arch=kornia_loftr``). Columns as
Table 8: pose AUC@5/10/20 and Acc (epipolar precision at 5e-4) on generated MegaDepth-format
pairs (rendered town squares with procedural textures, 640x480, through `pipelines/megadepth.py`),
plus MMA@1/3/5 on the trainer's fixed validation homographies (its final ``val.csv`` row).
OpenCV SIFT is evaluated on the same pairs for reference.

    python benchmarks/table8.py --train            # trains missing rows (resumable), then evaluates
    python benchmarks/table8.py                    # evaluates the finished runs under --runs

Training one row is ``python -m sgformer_hloc.train --config homography_tiny_cpu`` with the
overrides printed in the log (about 20-40 min each on a 2-core CPU at the default 1,200 steps).
"""

from __future__ import annotations

import argparse
import csv
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # `pipelines` from the checkout

from pipelines import megadepth  # noqa: E402
from sgformer_hloc import synthetic  # noqa: E402

logger = logging.getLogger("benchmarks.table8")

RECIPE = "homography_tiny_cpu"
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "full": ("SGFormer tiny (full: structure attention + RoPE)", []),
    "linear": ("TSA -> LoFTR linear attention", ["model.tsa_attention=linear"]),
    "norope": ("TSA without RoPE", ["model.tsa_rope=false"]),
    "loftr": ("LoFTR (kornia architecture, retrained)", ["model.arch=kornia_loftr"]),
}
PAPER_LABELS = {"full": "SGFormer (full)", "linear": "TSA -> LoFTR linear attention", "norope": "TSA without RoPE"}
# the paper's Table 8 (MegaDepth, full-size models): AUC@5/10/20, Acc
PAPER_ROWS = {"linear": (37.9, 53.9, 66.7, 85.1), "norope": (38.3, 53.7, 66.5, 85.4),
              "full": (39.2, 55.5, 67.9, 86.1)}


def overrides(name: str, runs: Path, steps: int, seed: int, rendered: Path) -> list[str]:
    """The training overrides of row ``name`` (same recipe, budget and seed for every row)."""
    return [f"output_dir={runs / name}", f"train.max_steps={steps}", f"seed={seed}", "train.max_minutes=null",
            "train.val_every=600", "train.progress=false",
            f"data.train.1.dir={rendered}"] + VARIANTS[name][1]


def train_missing(runs: Path, steps: int, seed: int, rendered: Path, names: list[str]) -> None:
    for name in names:
        if (runs / name / "final.pt").is_file():
            continue
        cmd = [sys.executable, "-m", "sgformer_hloc.train", "--config", RECIPE] + overrides(name, runs, steps, seed, rendered)
        logger.info("Training %s: %s", name, " ".join(cmd[1:]))
        subprocess.run(cmd, check=True, cwd=REPO)


def last_row(path: Path) -> dict[str, str]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path} is empty")
    return rows[-1]


def median_sec_per_step(path: Path) -> float:
    with open(path, newline="") as f:
        return float(np.median([float(r["sec_per_step"]) for r in csv.DictReader(f)]))


def spec_of(name: str, run: Path) -> str:
    return f"{'loftr' if name == 'loftr' else 'sgformer'}:{run / 'final.pt'}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=Path, default=REPO / "runs" / "table8", help="run folders (default: %(default)s)")
    parser.add_argument("--outputs", type=Path, default=REPO / "outputs" / "table8")
    parser.add_argument("--rows", default=",".join(VARIANTS), help="rows (default: %(default)s)")
    parser.add_argument("--steps", type=int, default=1200, help="training budget of every row (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=66, help="training seed of every row (default: %(default)s)")
    parser.add_argument("--rendered", type=Path, default=REPO / "runs" / "homography_tiny_cpu" / "rendered",
                        help="the recipe's rendered scenes, shared by all rows (rendered there if missing; "
                             "default: those of the demo's stage 1, %(default)s)")
    parser.add_argument("--train", action="store_true", help="train the rows that have no final.pt first")
    parser.add_argument("--pairs-per-bin", type=int, default=8,
                        help="evaluation pairs per overlap bin (2 scenes x 3 bins; default: %(default)s)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    names = args.rows.split(",")
    unknown = set(names) - set(VARIANTS)
    if unknown:
        parser.error(f"unknown rows {sorted(unknown)}; choose from {list(VARIANTS)}")
    if args.train:
        train_missing(args.runs, args.steps, args.seed, args.rendered, names)
    missing = [n for n in names if not (args.runs / n / "final.pt").is_file()]
    if missing:
        parser.error(f"no final.pt for {missing} under {args.runs} (run with --train)")

    data = args.outputs / "megadepth_generated"
    if not (data / "megadepth_test_1500_scene_info" / "megadepth_test_1500.txt").is_file():
        synthetic.write_megadepth_dataset(data, num_scenes=2, num_images=16, image_size=(640, 480), seed=8,
                                          pairs_per_bin=args.pairs_per_bin)
    specs = {n: spec_of(n, args.runs / n) for n in names}
    res = megadepth.main(data, args.outputs / "megadepth", list(specs.values()) + ["sift"])
    by_spec = res["results"]  # keyed by spec; AUC already in %
    print("\n## Table 8 at small scale (same recipe, budget and seed)\n")
    print(f"Recipe `{RECIPE}`, {args.steps} steps, seed {args.seed}; pose on {res['stats']['evaluated_pairs']} generated "
          "MegaDepth-format pairs (640x480); MMA on the trainer's validation homographies.\n")
    print("| Row | params | median s/step | AUC@5 | AUC@10 | AUC@20 | Acc | MMA@1 | MMA@3 | MMA@5 |")
    print("|:---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in names:
        run = args.runs / n
        val, sec = last_row(run / "val.csv"), median_sec_per_step(run / "log.csv")
        r = by_spec[specs[n]]
        params = num_parameters(run / "final.pt")
        print(f"| {VARIANTS[n][0]} | {params / 1e6:.2f} M | {sec:.2f} | "
              f"{r['auc']['5']:.1f} | {r['auc']['10']:.1f} | {r['auc']['20']:.1f} | "
              f"{100 * r['acc']:.1f} | {float(val['mma@1']):.2f} | {float(val['mma@3']):.2f} | {float(val['mma@5']):.2f} |")
    r = by_spec["sift"]
    print(f"| OpenCV SIFT (reference) | - | - | {r['auc']['5']:.1f} | {r['auc']['10']:.1f} | "
          f"{r['auc']['20']:.1f} | {100 * r['acc']:.1f} | - | - | - |")
    for n, (a5, a10, a20, acc) in PAPER_ROWS.items():
        print(f"| {PAPER_LABELS[n]} (paper, MegaDepth, full size) | - | - | {a5} | {a10} | {a20} | {acc} | - | - | - |")


def num_parameters(path: Path) -> int:
    import torch

    state = torch.load(path, map_location="cpu", weights_only=True)["model"]
    return sum(v.numel() for k, v in state.items() if v.is_floating_point() and "running_" not in k)


if __name__ == "__main__":
    main()
