"""Score localization submissions against true query poses: per-query errors, recall, medians, failures.

::

    python -m pipelines.score_localization --dataset datasets/posed_aachen/hololens_room \\
        --submission OUT/Aachen-v1.1_sift_vlad10.txt [OUT2/Aachen-v1.1_sgformer_vlad10.txt ...]

Per query: the camera-centre distance and the rotation angle of ``R_est R_gt^T`` (the
visuallocalization.net definitions, :func:`sgformer_hloc.metrics.localization_error`); a failed
query (no line in the submission, or listed as failed by the ``*_report.json`` beside it, e.g.
filled by ``--fill-failed``) is listed as such and, when it has no line, counts with infinite
errors. Recall at ``--thresholds`` (default Aachen's (0.25 m, 2 deg), (0.5 m, 5 deg),
(5 m, 10 deg)) and median errors over all queries, per condition. Scenes in arbitrary units
(``--units arbitrary``, or ``ground_truth/conversion.json`` of ``pipelines.posed_to_aachen``):
the position thresholds are multiplied by S / 3 m, S = the median distance between the database
camera centres (:func:`sgformer_hloc.submissions.scene_size`), as if the scene were a 3 m room.
The scoring is :mod:`sgformer_hloc.submissions` (what the aachen and localize jobs'
``--ground-truth`` run too), with the dataset's defaults from :func:`sgformer_hloc.aachen.score`. Writes ``<submission stem>_score.json`` beside each submission and prints a table, one row
per submission.
"""

from __future__ import annotations

from pathlib import Path

from sgformer_hloc import aachen, jobs
from sgformer_hloc import argtypes as A
from sgformer_hloc import io as hio
from sgformer_hloc import submissions as S
from sgformer_hloc.errors import LocalizationError

JOB = "score_localization"


def main(submissions: list[str | Path], dataset: str | Path | None = None,
         ground_truth: str | Path | None = None, queries: list[str] | None = None, units: str = "auto",
         thresholds: str = "aachen", size: float | None = None, report: str | Path | None = None,
         labels: list[str] | None = None) -> dict:
    """Score each submission (:func:`sgformer_hloc.aachen.score`), write ``<stem>_score.json``
    beside it; returns ``{"scores": {label: score}, "table": markdown}``. Labels default to the
    submissions' file names."""
    labels = S.submission_labels(submissions, labels)
    if report is not None and len(submissions) > 1:
        raise LocalizationError("--report goes with one submission")
    scores = {}
    for label, sub in zip(labels, submissions):
        sub = Path(sub)
        if not sub.is_file():
            raise LocalizationError(f"Submission not found: {sub}")
        r = aachen.score(sub, dataset, ground_truth, queries, units, thresholds, size, report)
        path = sub.with_name(sub.stem + "_score.json")
        hio.write_json_atomic(path, hio.jsonable(r))
        r["score_path"] = str(path)
        scores[label] = r
    return {"scores": scores, "table": S.recall_table(scores)}


def cli(argv: list[str] | None = None) -> dict:
    """``python -m pipelines.score_localization``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(JOB, __doc__, "Writes <submission stem>_score.json beside each submission.")
    parser.add_argument("--submission", nargs="+", required=True,
                        help="submission file(s) 'name qw qx qy qz tx ty tz'")
    parser.add_argument("--labels", nargs="+", default=None,
                        help="row labels, one per submission (default: file names, with their folders when "
                             "two share one)")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="Aachen-layout dataset: true poses, query lists, units and scene size from it")
    parser.add_argument("--ground-truth", type=Path, default=None,
                        help="true query poses, submission format (default: the dataset's "
                             "ground_truth/query_poses.txt or queries/ground_truth_poses.txt)")
    parser.add_argument("--queries", nargs="+", default=None,
                        help="query list(s) with intrinsics: names and conditions (default: the dataset's)")
    parser.add_argument("--units", choices=["auto", "metric", "arbitrary"], default="auto",
                        help="metric: thresholds in metres; arbitrary: position thresholds x scene size / "
                             "3 m; auto (default): the dataset's conversion.json, else metric")
    parser.add_argument("--scene-size", type=A.positive_float, default=None,
                        help="scene size in its units (default: median distance between the dataset's "
                             f"db camera centres); {A.positive_float.range}")
    parser.add_argument("--thresholds", type=jobs.thresholds_arg, default="aachen",
                        help=f"'aachen' (default), 'paper' or {jobs.THRESHOLDS_HELP}")
    parser.add_argument("--report", type=Path, default=None,
                        help="the localization *_report.json (default: the one beside the submission)")
    jobs.add_logging_arguments(parser)
    args = jobs.parse_job_args(parser, argv)
    out = jobs.run_cli(JOB, lambda: main(args.submission, args.dataset, args.ground_truth, args.queries,
                                         args.units, args.thresholds, args.scene_size, args.report,
                                         args.labels))
    for label, r in out["scores"].items():
        size = f", scene size {r['scene_size']:.3g}" if r["scene_size"] else ""
        print(f"{label}: {r['num_localized']} / {r['num_queries']} localized, {r['num_failed']} failed "
              f"(units {r['units']}{size}, thresholds x {r['scale']:.3g}); {r['score_path']}")
        for name in r["failed"]:
            q = r["queries"][name]
            print(f"  failed: {name} ({q['reason'] or 'no pose in the submission'}"
                  f"{', filled: ' + q['filled_from'] if q['filled_from'] else ''})")
    print(out["table"])
    return out


if __name__ == "__main__":
    cli()
