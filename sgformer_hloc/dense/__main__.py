"""Command line of dense matching: ``python -m sgformer_hloc.dense`` (one process) or ``torchrun
--nproc_per_node N -m sgformer_hloc.dense`` (sharded); ``sgformer-hloc dense`` is the same program.

It sits above the dense engine (:mod:`sgformer_hloc.dense`), as every job's CLI does: it parses,
sets up the matcher (:func:`sgformer_hloc.matching.matching_setup`) and runs
:func:`sgformer_hloc.dense.main`.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Sequence
from pathlib import Path

import torch

from .. import argtypes as A
from .. import dense, jobs
from .. import io as hio
from ..matching import matching_setup

CLI_DOC = """Dense matching of a pairs file into hloc's features + matches HDF5 files (hloc's match_dense).

One process, or several with torchrun (every rank matches every N-th pair still to do, rank 0
merges them into the same two files a single process writes). A killed run loses no matched pair:
rerun the same command, with any number of processes.
"""

CLI_EPILOG = """examples:
  python -m sgformer_hloc.dense --pairs pairs-db.txt --images datasets/aachen/images_upright \\
      --export-dir outputs/aachen
  torchrun --nproc_per_node 2 -m sgformer_hloc.dense --pairs pairs-db.txt \\
      --images datasets/aachen/images_upright --export-dir outputs/aachen --resize-max 640

outputs (hloc's names): EXPORT_DIR/feats_<conf output>.h5 and
EXPORT_DIR/<conf output>_<pairs file stem>.h5; --features / --matches change them.
On a CPU, torchrun gives each process one torch thread (OMP_NUM_THREADS=1) unless set otherwise.
"""




def cli(argv: Sequence[str] | None = None) -> tuple[Path, Path]:
    """``python -m sgformer_hloc.dense``: parse, set up the matcher, run :func:`sgformer_hloc.dense.main`."""
    parser = jobs.job_parser("dense", CLI_DOC, CLI_EPILOG, prog="python -m sgformer_hloc.dense")
    parser.add_argument("--pairs", type=Path, required=True, help="pairs file (one 'name0 name1' per line)")
    parser.add_argument("--images", type=Path, required=True, help="folder the pair names are relative to")
    parser.add_argument("--export-dir", type=Path, default=None,
                        help="output folder of the two HDF5 files (needed unless --features and "
                             "--matches are file paths)")
    parser.add_argument("--features", default=None,
                        help="features file-name prefix (default 'feats_'), or a path ending in .h5 "
                             "(then --matches too)")
    parser.add_argument("--matches", type=Path, default=None, help="matches file path (default: hloc's name)")
    parser.add_argument("--features-ref", type=Path, nargs="+", default=None,
                        help="feature files whose keypoints stay fixed (localization: the reference "
                             "model's features)")
    parser.add_argument("--max-kps", default="8192",
                        help="keypoints kept per built image (default 8192, hloc's reference pass); "
                             "'none': no top-k, queries stay unquantized (hloc's localization pass)")
    parser.add_argument("--max-error", type=A.positive_float, default=None,
                        help=A.range_help(A.positive_float, "quantization: sub-bin size in px (default: the conf's)"))
    parser.add_argument("--cell-size", type=A.positive_float, default=None,
                        help=A.range_help(A.positive_float, "quantization: cell size in px (default: the conf's)"))
    parser.add_argument("--overwrite", action="store_true", help="recompute pairs that are already stored")
    parser.add_argument("--rotation-tta", action="store_true",
                        help="SGFormer on each pair and on image 1 rotated by 180 deg, the orientation with "
                             "more matches wins")
    parser.add_argument("--num-workers", type=A.nonnegative_int, default=None,
                        help=A.range_help(A.nonnegative_int, "image-decoding workers per process (default: the "
                                                             "cores per process minus 1, at least 1; used on runs "
                                                             "of 16 pairs or more; 0: decode in the process)"))
    parser.add_argument("--device", default=None,
                        help="torch device (default: cuda if available, else cpu; with torchrun cuda:LOCAL_RANK)")
    parser.add_argument("--stats", type=Path, default=None,
                        help="write the run's timings and counts as JSON to this file (rank 0)")
    jobs.add_matcher_arguments(parser)
    jobs.add_logging_arguments(parser)
    args = jobs.parse_job_args(parser, argv)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:  # every rank logs: say which
        fmt = logging.Formatter(f"[%(asctime)s rank {os.environ.get('RANK', '0')} %(name)s "
                                "%(levelname)s] %(message)s", "%H:%M:%S")
        for handler in logging.getLogger().handlers:
            handler.setFormatter(fmt)
    if args.max_kps.lower() == "none":
        max_kps = None
    else:
        try:
            max_kps = int(args.max_kps)
        except ValueError:
            parser.error(f"--max-kps must be an integer or 'none', not {args.max_kps!r}")
    features: Path | str | None = args.features
    if features is not None and str(features).endswith(".h5"):
        features = Path(features)

    device = args.device
    if device is None and torch.cuda.is_available():  # this rank's GPU, for the matcher hooks too
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"

    def run() -> tuple[Path, Path]:
        setup = matching_setup(args.matcher, args.conf, args.weights, args.preset,
                               args.match_threshold, rotation_tta=args.rotation_tta,
                               device=device, resize_max=args.resize_max)
        out = dense.main(setup.conf, args.pairs, args.images, export_dir=args.export_dir,
                   matches=args.matches, features=features, features_ref=args.features_ref,
                   max_error=args.max_error, cell_size=args.cell_size, max_kps=max_kps,
                   overwrite=args.overwrite, matcher=setup.hook, num_workers=args.num_workers,
                   device=device)
        if int(os.environ.get("RANK", "0")) == 0:
            if args.stats is not None and dense.last_stats is not None:
                s = dense.last_stats
                hio.write_json_atomic(args.stats, {**dataclasses.asdict(s), "pairs_per_s": s.pairs_per_s,
                                                   "outside_forward": s.outside_forward})
            print(f"features: {out[0]}\nmatches:  {out[1]}")
        return out

    return jobs.run_cli("dense", run, jobs.CLI_ERRORS + (ValueError,))


if __name__ == "__main__":
    cli()
