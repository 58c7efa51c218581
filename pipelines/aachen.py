"""Aachen Day-Night v1.0 / v1.1: reference model, localization and the submission file.

::

    python -m pipelines.aachen --dataset datasets/aachen_v1.1 --outputs outputs/aachen_v1.1 \\
        [--query-pairs pairs/aachen_v1.1/pairs-query-netvlad50.txt] [--fill-failed]

The job's flow is :func:`sgformer_hloc.aachen.localize`; that module's docstring gives the dataset
layouts (v1.1: COLMAP model; v1.0: NVM model converted to ``<outputs>/sfm_nvm``; ``--version
auto`` tells them apart) and the steps: :func:`sgformer_hloc.localization.localize` with db pairs
from covisibility, query pairs from ``--query-pairs``, else the first ``pairs-query-netvlad*.txt``
of the dataset folder (or its ``pairs/``), else the built-in retrieval, and the validated
submission ``Aachen-v1.x_<matcher>_<retrieval>.txt`` (the retrieval with the count used: ``vlad25``
when ``--num-retrieved 50`` meets 25 db images; the report's settings give both). Before matching
the log gives the pairs to match and the time estimated from the first pairs. A query is localized
only when its pose passes the inlier rule (``--min-inliers``, ``--min-inlier-ratio``); failed
queries are listed in the log and ``*_report.json``, and written with the best retrieved image's
pose only with ``--fill-failed``. A posed scene becomes such a dataset with
``pipelines.posed_to_aachen``; ``pipelines.score_localization`` scores the submission
(``docs/localization_posed.md``).
"""

from __future__ import annotations

from pathlib import Path

from sgformer_hloc import aachen, jobs

JOB = "aachen"

#: The job's ``main(dataset, outputs, version="auto", ...)`` is the library's flow (the same
#: function, so the same parameters); it returns the localization report plus ``version``.
main = aachen.localize


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.aachen``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(
        JOB, __doc__, "Outputs in OUTPUTS: sfm_nvm/ (v1.0 conversion), pairs-db-covisK.txt, feats_/matches- "
                      "HDF5 (hloc layout), sfm_<conf>/ (triangulated model), Aachen-v<version>_<matcher>_"
                      "<retrieval>.txt (submission) and its _report.json.",
        paths={"--dataset": "Aachen-Day-Night folder (images_upright/, queries/, 3D-models/)",
               "--outputs": "output folder"})
    parser.add_argument("--version", choices=["auto", "1.0", "1.1"], default="auto",
                        help="dataset version (default: auto, from the 3D-models folder)")
    parser.add_argument("--ground-truth", type=Path, default=None,
                        help="ground-truth query poses in the submission format (Aachen withholds "
                             "them; rendered worlds have queries/ground_truth_poses.txt)")
    jobs.add_matcher_arguments(parser)
    jobs.add_localization_arguments(parser, "pairs-query-netvlad<k>.txt in the dataset folder or its "
                                            "pairs/ (largest k), else the built-in retrieval")
    parser.set_defaults(num_retrieved=50)
    args = jobs.parse_job_args(parser, argv)

    def run() -> dict:
        return main(args.dataset, args.outputs, args.version, ground_truth=args.ground_truth,
                    **jobs.localization_kwargs(args))

    report = jobs.run_cli(JOB, run)
    return jobs.print_report(
        f"Aachen v{report['version']}: localized {report['num_localized']} / {report['num_queries']} "
        f"queries ({report['num_failed']} failed{', filled' if report['filled'] else ''}); "
        f"submission {report['submission']} ({report['submission_lines']} lines, validated)", report)


if __name__ == "__main__":
    cli()
