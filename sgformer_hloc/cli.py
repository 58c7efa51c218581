"""Console entry points: ``sgformer-hloc <job> ...`` and ``sgformer-match IMG0 IMG1``.

Every job module (``pipelines/<job>.py``, installed as ``sgformer_hloc.pipelines.<job>``) exposes
``cli(argv)``, so ``sgformer-hloc hpatches --help`` and ``python -m pipelines.hpatches --help``
are the same program.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import time
import warnings
from pathlib import Path

JOBS = {
    "demo": ("sgformer_hloc.pipelines.demo", "render a world, build a reference model, localize queries"),
    "match": ("sgformer_hloc.cli", "match two images and draw the matches"),
    "dense": ("sgformer_hloc.dense.__main__", "hloc dense matching of a pairs file (torchrun: sharded)"),
    "hpatches": ("sgformer_hloc.pipelines.hpatches", "HPatches MMA"),
    "megadepth": ("sgformer_hloc.pipelines.megadepth", "MegaDepth-1500 relative pose"),
    "posed": ("sgformer_hloc.pipelines.posed", "relative pose on real posed scenes, with bootstrap intervals"),
    "build_posed": ("sgformer_hloc.pipelines.build_posed", "a posed scene from an SfM model of a photo folder"),
    "divergence": ("sgformer_hloc.pipelines.divergence", "attention-divergence indicators"),
    "aachen": ("sgformer_hloc.pipelines.aachen", "Aachen-Day-Night reference model + localization"),
    "localize": ("sgformer_hloc.pipelines.localize", "localize queries against a COLMAP model"),
    "posed_to_aachen": ("sgformer_hloc.pipelines.posed_to_aachen",
                        "a posed scene as an Aachen v1.1-layout dataset (true query poses aside)"),
    "score_localization": ("sgformer_hloc.pipelines.score_localization",
                           "score localization submissions against true poses"),
    "reconstruct": ("sgformer_hloc.pipelines.reconstruct", "SfM of a photo folder"),
    "train": ("sgformer_hloc.train.__main__", "train a model from a recipe"),
}


def main(argv: list[str] | None = None) -> None:
    """``sgformer-hloc JOB [ARGS]``: dispatch to a job's ``cli``."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in JOBS:
        width = max(map(len, JOBS))
        lines = "\n".join(f"  {name:<{width}}  {text}" for name, (_, text) in JOBS.items())
        msg = f"usage: sgformer-hloc JOB [ARGS]  (JOB --help for its options)\n\njobs:\n{lines}"
        if argv and argv[0] not in ("-h", "--help"):
            sys.exit(f"sgformer-hloc: unknown job {argv[0]!r}\n{msg}")
        print(msg)
        return
    module_name = JOBS[argv[0]][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as err:
        sys.exit(f"sgformer-hloc: job {argv[0]!r} is not available in this installation ({err})")
    if module_name == __name__:
        return match_main(argv[1:])
    module.cli(argv[1:])


def match_main(argv: list[str] | None = None) -> None:
    """``sgformer-match IMG0 IMG1``: match two images, print the count and time, draw them."""
    from .images import RESIZE_MAX_HELP, parse_resize_max
    parser = argparse.ArgumentParser(
        prog="sgformer-match", description="Match two images with SGFormer and draw the matches.")
    parser.add_argument("image0", type=Path)
    parser.add_argument("image1", type=Path)
    parser.add_argument("--preset", choices=["tiny", "outdoor"], default=None,
                        help="architecture preset; alone (without --weights) it means random weights")
    parser.add_argument("--weights", default=None,
                        help="checkpoint path or 'demo' (default: 'demo', the shipped weights)")
    parser.add_argument("--resize-max", type=parse_resize_max, default=1024,
                        help=f"{RESIZE_MAX_HELP} (default: 1024)")
    parser.add_argument("--threshold", type=float, default=None,
                        help="coarse match threshold (default: the checkpoint's, 0.2)")
    parser.add_argument("--out", type=Path, default=Path("match.png"),
                        help="side-by-side picture, matches coloured by confidence (default: match.png)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    from . import build_model, match_pair
    from .images import ImageError, read_image
    from .model import CheckpointError

    try:
        images = [read_image(p, grayscale=False) for p in (args.image0, args.image1)]
    except ImageError as err:
        sys.exit(f"sgformer-match: {err}")
    weights = args.weights if args.weights is not None else (None if args.preset else "demo")
    overrides = {} if args.threshold is None else {"match_threshold": args.threshold}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore" if args.preset and weights is None else "default")
            model = build_model(args.preset, weights, **overrides)
    except (CheckpointError, ValueError) as err:
        sys.exit(f"sgformer-match: {err}")
    if weights is None:
        logging.warning("Random weights (--preset without --weights): the matches are meaningless.")
    start = time.perf_counter()
    try:
        out = match_pair(model, images[0], images[1], resize_max=args.resize_max)
    except ValueError as err:  # match_pair names its arguments image0 / image1: name the files
        sys.exit(f"sgformer-match: {str(err).replace('image0', str(args.image0), 1).replace('image1', str(args.image1), 1)}")
    elapsed = time.perf_counter() - start
    print(f"{len(out['scores'])} matches in {elapsed:.2f} s")
    from .viz import plot_matches

    plot_matches(images[0], images[1], out["keypoints0"], out["keypoints1"], out["scores"], args.out,
                 title=f"{args.image0.name} - {args.image1.name}: {len(out['scores'])} matches")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
