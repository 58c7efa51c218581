"""The command-line plumbing of the jobs: each ``pipelines/<job>.py`` keeps its own flow in
``main(...)`` and builds its ``cli(argv)`` from these pieces.

- :func:`job_parser`: the job's parser (``prog``, the first paragraph of the job's docstring as
  description, a raw epilog);
- argument groups: :func:`add_evaluation_arguments` (hpatches, megadepth, divergence, posed),
  :func:`add_pose_arguments` (megadepth, posed),
  :func:`add_matcher_arguments` with :func:`setup_from_args` (the matcher set-up of
  :func:`sgformer_hloc.matching.matching_setup`) and :func:`add_localization_arguments` with
  :func:`localization_kwargs` (localize, aachen);
- :func:`add_logging_arguments` and :func:`parse_job_args`: parse the arguments, then
  :func:`configure_logging` (``--quiet``: warnings only; ``--verbose``: debug logging, with the
  tracebacks of input errors);
- :func:`run_cli`: input errors become one line on stderr and exit status 1: :data:`CLI_ERRORS`
  in the hloc jobs (localize, aachen, reconstruct, demo), :data:`EVALUATION_ERRORS` in the
  evaluation jobs; errors of the disk (full, read-only) too, by their errno.

Moved here from ``pipelines/localize.py`` (its CLI section) and ``pipelines/_common.py``
(``add_common_arguments``, now :func:`add_evaluation_arguments`; ``setup_logging``, now part of
:func:`configure_logging`; ``run_cli``, whose narrower error list is :data:`EVALUATION_ERRORS`).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from . import argtypes as A
from . import confs, dense, matchers, relpose, retrieval
from . import io as hio
from .errors import DatasetError, SubmissionError
from .images import RESIZE_MAX_HELP, ImageError, parse_resize_max
from .matching import MATCHER_NAMES, MatchingSetup, matching_setup
from .model import CheckpointError

logger = logging.getLogger(__name__)

T = TypeVar("T")

#: The errors that the evaluation jobs (hpatches, megadepth, divergence) report in one line.
EVALUATION_ERRORS: tuple[type[BaseException], ...] = (
    DatasetError, matchers.MatcherError, CheckpointError, ImageError,
    hio.FileLockedError, hio.HDF5FileError, hio.JournalError, hio.PairsFileError)
#: The errors that the hloc jobs (localize, aachen, reconstruct, demo) report in one line.
CLI_ERRORS: tuple[type[BaseException], ...] = EVALUATION_ERRORS + (
    SubmissionError, dense.DenseMatchingError, retrieval.RetrievalError,
    FileNotFoundError)


def job_parser(job: str, doc: str, epilog: str, prog: str | None = None,
               paths: Mapping[str, str] | None = None) -> argparse.ArgumentParser:
    """The parser of a job: ``prog`` (default ``python -m pipelines.<job>``), the first paragraph
    of ``doc`` (the job module's docstring) as description, ``epilog`` as written; ``paths``: the
    job's required path options first, ``{flag: help}`` (its input and output folders)."""
    parser = argparse.ArgumentParser(prog=prog or f"python -m pipelines.{job}", description=doc.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=epilog)
    for flag, text in (paths or {}).items():
        parser.add_argument(flag, type=Path, required=True, help=text)
    return parser


def configure_logging(args: argparse.Namespace) -> None:
    """Log to stderr: INFO, or WARNING with ``args.quiet``; ``args.verbose`` turns on the package's
    DEBUG messages (tracebacks of the input errors that :func:`run_cli` reports)."""
    logging.basicConfig(level=logging.WARNING if getattr(args, "quiet", False) else logging.INFO,
                        format="[%(asctime)s %(name)s %(levelname)s] %(message)s", datefmt="%H:%M:%S")
    if getattr(args, "verbose", False):
        logging.getLogger("sgformer_hloc").setLevel(logging.DEBUG)


def add_logging_arguments(parser: argparse.ArgumentParser | argparse._ArgumentGroup,
                          verbose: str | None = "debug logging", quiet: str = "warnings only") -> None:
    """``--verbose`` (left out when ``verbose`` is None) and ``--quiet``, with these help texts; read
    by :func:`configure_logging`."""
    if verbose is not None:
        parser.add_argument("--verbose", action="store_true", help=verbose)
    parser.add_argument("--quiet", action="store_true", help=quiet)


def parse_job_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """``parser.parse_args(argv)``, then :func:`configure_logging`."""
    args = parser.parse_args(argv)
    configure_logging(args)
    return args


def run_cli(job: str, fn: Callable[[], T], errors: tuple[type[BaseException], ...] = CLI_ERRORS) -> T:
    """``fn()``; an input error (``errors``) becomes one line on stderr and exit status 1
    (``--verbose`` logs the traceback)."""
    try:
        return fn()
    except errors as err:
        logger.debug("error", exc_info=True)
        sys.exit(f"{job}: error: {err}")
    except OSError as err:  # the disk: full, read-only, not permitted (by errno, not by text)
        message = hio.disk_error_message(err)
        if message is None:
            raise
        logger.debug("error", exc_info=True)
        sys.exit(f"{job}: error: {message}")


def print_report(summary: str, report: dict) -> dict:
    """A localization job's end: its one-line summary, then its recall table when there is one."""
    print(summary)
    if report.get("table"):
        print(report["table"])
    return report


# =============================================================================================
# Argument groups
# =============================================================================================
def add_evaluation_arguments(parser: argparse.ArgumentParser, default_methods: str = "sgformer,sift") -> None:
    """Outputs, methods, threshold, cache, device and ``--quiet`` of the evaluation jobs
    (:mod:`sgformer_hloc.evaluation`)."""
    parser.add_argument("--outputs", type=Path, required=True,
                        help="output folder: results.json, results.md, figures, and cache/ (per-method, "
                             "per-pair results reused by later runs)")
    parser.add_argument("--methods", default=default_methods,
                        help="comma-separated matcher specs NAME[@PRESET][:WEIGHTS]: sgformer (shipped demo "
                             "weights), sgformer:PATH, sgformer@tiny|outdoor (random init, tests), sift, "
                             f"loftr:PATH (default: {default_methods})")
    parser.add_argument("--match-threshold", type=A.unit_interval, default=None,
                        help="coarse confidence threshold of the learned matchers (sgformer, loftr); default: "
                             f"the checkpoint's (0.2). SIFT keeps its ratio test (0.8); {A.unit_interval.range}")
    parser.add_argument("--cache", type=Path, default=None, help="cache folder (default: OUTPUTS/cache)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    add_logging_arguments(parser, verbose=None, quiet="warnings only (no progress log)")


def add_pose_arguments(parser: argparse.ArgumentParser, resize_max: int) -> None:
    """``--resize-max`` and ``--ransac-thresh`` of the relative-pose jobs (megadepth, posed;
    :mod:`sgformer_hloc.relpose`)."""
    parser.add_argument("--resize-max", type=parse_resize_max, default=resize_max,
                        help=f"{RESIZE_MAX_HELP} (default: {resize_max})")
    parser.add_argument("--ransac-thresh", type=A.positive_float, default=relpose.RANSAC_THRESH,
                        help=A.range_help(A.positive_float, "RANSAC threshold in pixels, divided by the mean focal "
                                          f"(default: {relpose.RANSAC_THRESH:g})"))


def add_matcher_arguments(parser: argparse.ArgumentParser, default_conf: str = "sgformer_aachen") -> None:
    """The ``matcher`` group: ``--matcher --weights --preset --conf --match-threshold
    --resize-max`` (read back by :func:`setup_from_args`)."""
    g = parser.add_argument_group("matcher")
    g.add_argument("--matcher", choices=MATCHER_NAMES, default="sgformer",
                   help="sgformer (dense SGFormer, default), sift (OpenCV SIFT + mutual ratio test "
                        "through the same aggregation; the classical baseline), or a pretrained sparse "
                        "baseline: disk_lg, aliked_lg, xfeat, xfeat_lg (optional wheels, README 'Baselines')")
    g.add_argument("--weights", default=None,
                   help="SGFormer checkpoint: 'demo' (the shipped sgformer_hloc/weights/demo.pt, "
                        "default) or a path")
    g.add_argument("--preset", choices=["tiny", "outdoor"], default=None,
                   help="with no --weights: randomly initialised weights of this preset (pipeline "
                        "tests only; default: the checkpoint's preset)")
    g.add_argument("--conf", default=default_conf, choices=list(confs.confs),
                   help=f"dense-matching conf (default: {default_conf})")
    g.add_argument("--match-threshold", type=A.unit_interval, default=None,
                   help=A.range_help(A.unit_interval, "SGFormer coarse confidence threshold (default: the conf's 0.2)"))
    g.add_argument("--resize-max", type=parse_resize_max, default=None,
                   help=f"{RESIZE_MAX_HELP} (default: the conf's, 1024)")


def setup_from_args(args: argparse.Namespace, rotation_tta: bool = False) -> MatchingSetup:
    """The :class:`~sgformer_hloc.matching.MatchingSetup` of :func:`add_matcher_arguments`'
    options (no ``--weights`` and no ``--preset``: the shipped demo weights)."""
    return matching_setup(args.matcher, args.conf, args.weights, args.preset, args.match_threshold,
                          rotation_tta=rotation_tta, resize_max=args.resize_max)


def add_localization_arguments(parser: argparse.ArgumentParser, query_pairs_default: str =
                               "the built-in retrieval") -> None:
    """The ``localization`` group of :func:`sgformer_hloc.localization.localize`'s settings, plus
    ``--overwrite``, ``--verbose`` and ``--quiet``."""
    g = parser.add_argument_group("localization")
    g.add_argument("--num-covis", type=A.positive_int, default=20,
                   help=A.range_help(A.positive_int, "db pairs: top-k covisible images per db image (default: 20)"))
    g.add_argument("--query-pairs", type=Path, default=None,
                   help="retrieval pairs file 'query db' (e.g. pairs-query-netvlad50.txt); default: "
                        f"{query_pairs_default}")
    g.add_argument("--num-loc", type=A.positive_int, default=None,
                   help=A.range_help(A.positive_int, "keep the first k db images per query of --query-pairs "
                                     "(default: all)"))
    g.add_argument("--retrieval", choices=retrieval.METHODS, default="vlad",
                   help="built-in retrieval: VLAD or bag of words over RootSIFT (default: vlad)")
    g.add_argument("--num-retrieved", type=A.positive_int, default=20,
                   help=A.range_help(A.positive_int, "built-in retrieval: db images per query (default: 20; "
                                     "aachen: 50)"))
    g.add_argument("--ignore-two-view-tracks", action="store_true",
                   help="triangulation: drop points seen by only two db images (COLMAP's default; "
                        "default here: keep them, the poses are known)")
    from .localization import MIN_INLIER_RATIO, MIN_INLIERS

    g.add_argument("--ransac-thresh", type=A.positive_float, default=12.0,
                   help=A.range_help(A.positive_float, "absolute-pose RANSAC max reprojection error in px "
                                     "(default: 12, hloc)"))
    g.add_argument("--min-inliers", type=A.nonnegative_int, default=MIN_INLIERS,
                   help=A.range_help(A.nonnegative_int, "inlier rule: a pose with fewer PnP inliers is a "
                                     f"failure (default: {MIN_INLIERS}; 0 with --min-inlier-ratio 0: every "
                                     "RANSAC pose counts, as hloc)"))
    g.add_argument("--min-inlier-ratio", type=A.unit_interval, default=MIN_INLIER_RATIO,
                   help=A.range_help(A.unit_interval, "inlier rule: a pose whose inliers are a smaller share of "
                                     f"the 2D-3D correspondences is a failure (default: {MIN_INLIER_RATIO:g})"))
    g.add_argument("--covisibility-clustering", action="store_true",
                   help="try each covisibility cluster of the retrieved images, keep the pose with "
                        "most inliers (hloc; default: all retrieved images at once)")
    g.add_argument("--fill-failed", action="store_true",
                   help="write the best retrieved db image's pose for failed queries (default: "
                        "leave them out of the submission; they are listed in the report)")
    g.add_argument("--seed", type=int, default=0, help="RANSAC / retrieval seed (default: 0)")
    g.add_argument("--thresholds", type=thresholds_arg, default="aachen",
                   help="recall thresholds: 'aachen' = (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg) "
                        f"(default), 'paper' = (0.25, 2), (0.5, 5), (1, 10), or {THRESHOLDS_HELP}")
    g.add_argument("--overwrite", action="store_true",
                   help="recompute matches and the triangulation (default: reuse them)")
    g.add_argument("--no-estimate", action="store_true",
                   help="do not time the first pairs before matching (default: log the planned pair "
                        "count and the estimated matching time)")
    add_logging_arguments(g, "debug logging (tracebacks of input errors)")


THRESHOLDS_HELP = "'M,DEG M,DEG ...' (M finite > 0, DEG in (0, 180])"


def thresholds_arg(text: str) -> str:
    """An argparse type: ``text`` when :func:`sgformer_hloc.submissions.parse_thresholds` takes it."""
    from .submissions import parse_thresholds

    try:
        parse_thresholds(text)
    except DatasetError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def localization_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of :func:`sgformer_hloc.localization.localize` (and of
    :func:`sgformer_hloc.aachen.localize`) that :func:`add_localization_arguments` and
    :func:`add_matcher_arguments` give (``setup``: :func:`setup_from_args`)."""
    return {"num_covis": args.num_covis, "query_pairs": args.query_pairs, "num_loc": args.num_loc,
            "retrieval_method": args.retrieval, "num_retrieved": args.num_retrieved,
            "ransac_thresh": args.ransac_thresh, "covisibility_clustering": args.covisibility_clustering,
            "fill_failed": args.fill_failed, "thresholds": args.thresholds, "seed": args.seed,
            "overwrite": args.overwrite, "two_view_tracks": not args.ignore_two_view_tracks,
            "min_inliers": args.min_inliers, "min_inlier_ratio": args.min_inlier_ratio,
            "estimate": not args.no_estimate, "setup": setup_from_args(args)}
