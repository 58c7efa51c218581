"""``python -m sgformer_hloc.train.soup A.pt B.pt [...] --out SOUP.pt [--alphas 0.5 0.5]``

Average the weights of checkpoints of one architecture into a new checkpoint (a model soup). With a
fine-tune and its starting point this is WiSE-FT (Wortsman et al., CVPR 2022): the average keeps
much of what the start knew and much of what the fine-tune learned. The output loads like any
trained checkpoint (``--weights SOUP.pt``) and records its sources and weights.

Example::

    python -m sgformer_hloc.train.soup demo runs/v3_soup_tiny_cpu/final.pt --out runs/v3_soup_tiny_cpu/soup.pt
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Sequence

from ..io import file_sha256
from ..model import average_checkpoints, model_from_state, resolve_weights, save_checkpoint

logger = logging.getLogger(__name__)


def soup(paths: Sequence[str | Path], out: str | Path, alphas: Sequence[float] | None = None) -> Path:
    """Write the weighted average of ``paths`` to ``out`` (atomic); returns ``out``."""
    state, conf, alphas = average_checkpoints(paths, alphas)
    model = model_from_state(state, conf)
    sources = [{"path": str(p), "sha256": file_sha256(resolve_weights(p)), "alpha": a}
               for p, a in zip(paths, alphas)]
    path = save_checkpoint(out, model, soup=sources)
    logger.info("Wrote %s: %s", path, ", ".join(f"{s['alpha']:g} x {s['path']}" for s in sources))
    return path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sgformer_hloc.train.soup", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", nargs="+", help="two or more checkpoints ('demo' = the shipped weights)")
    parser.add_argument("--out", type=Path, required=True, help="the averaged checkpoint to write")
    parser.add_argument("--alphas", type=float, nargs="+",
                        help="one weight per checkpoint, summing to 1 (default: uniform)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    soup(args.checkpoints, args.out, args.alphas)
    return 0


if __name__ == "__main__":
    sys.exit(main())
