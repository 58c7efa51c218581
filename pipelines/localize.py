"""Localize query images against a COLMAP reference model (hloc's ``localize_sfm``, on pycolmap 4.2.1).

::

    python -m pipelines.localize --reference MODEL --images DIR \\
        --queries "queries/*_time_queries_with_intrinsics.txt" --outputs OUT \\
        [--query-pairs pairs-query-netvlad50.txt] [--ground-truth poses.txt]

The job's flow is :func:`sgformer_hloc.localization.localize` (shared with the aachen job; its
module docstring gives the steps): the reference model re-triangulated with the chosen matcher
(unless ``--features/--matches`` of a model built from them are given, e.g. the output of
``pipelines.reconstruct``), query pairs from ``--query-pairs`` or the built-in retrieval, matching,
absolute poses (``--covisibility-clustering``: per cluster of the retrieved images), then the
submission ``<name>.txt``, ``<name>_report.json`` and, with ``--ground-truth``, recall at
``--thresholds`` per condition. Before matching the log gives the pairs to match and the time
estimated from the first pairs (``--no-estimate``: not timed). A query is localized only when its
pose passes the inlier rule (``--min-inliers``, ``--min-inlier-ratio``; 0 and 0: every RANSAC pose,
as hloc). Failed queries are listed in the log and the report, and written with the pose of the
best retrieved db image only with ``--fill-failed``.
"""

from __future__ import annotations

from pathlib import Path

from sgformer_hloc import jobs, localization

JOB = "localize"

#: The job's ``main(reference, image_dir, queries, outputs, ...)`` is the library's flow (the same
#: function, so the same parameters); it returns the report dict.
main = localization.localize


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.localize``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(
        JOB, __doc__, "Outputs in OUTPUTS: pairs files, feats_/matches- HDF5 (hloc layout), sfm_<conf>/ "
                      "(triangulated model), <name>.txt (submission), <name>_report.json.",
        paths={"--reference": "COLMAP model folder (reference poses)",
               "--images": "image folder that db and query names are relative to"})
    parser.add_argument("--queries", nargs="+", required=True,
                        help="queries-with-intrinsics list(s) or glob(s), 'name MODEL W H params...'")
    parser.add_argument("--outputs", type=Path, required=True, help="output folder")
    parser.add_argument("--features", type=Path, default=None,
                        help="keypoints the reference model was built from (with --matches): skip "
                             "re-triangulation (e.g. a pipelines.reconstruct output)")
    parser.add_argument("--matches", type=Path, default=None, help="matches of --features (HDF5)")
    parser.add_argument("--db-pairs", type=Path, default=None,
                        help="db pairs file for the triangulation (default: from covisibility)")
    parser.add_argument("--ground-truth", type=Path, default=None,
                        help="ground-truth poses 'name qw qx qy qz tx ty tz' (world-to-camera): recall")
    parser.add_argument("--results-name", default=None,
                        help="submission file name without .txt (default: results_<conf output>)")
    jobs.add_matcher_arguments(parser)
    jobs.add_localization_arguments(parser)
    args = jobs.parse_job_args(parser, argv)

    def run() -> dict:
        return main(args.reference, args.images, args.queries, args.outputs, features=args.features,
                    matches=args.matches, db_pairs=args.db_pairs, ground_truth=args.ground_truth,
                    results_name=args.results_name, **jobs.localization_kwargs(args))

    report = jobs.run_cli(JOB, run)
    return jobs.print_report(f"Localized {report['num_localized']} / {report['num_queries']} queries; "
                             f"submission {report['submission']}", report)


if __name__ == "__main__":
    cli()
