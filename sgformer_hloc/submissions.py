"""Localization submissions, in one home: reading and validating them (and the true poses they
are scored against), scoring them against true poses at metric or scene-scaled thresholds, and
the recall table that every job prints.

- :func:`read_ground_truth` / :func:`validate_submission`: ``name qw qx qy qz tx ty tz`` lines
  (world-to-camera), every line checked first (8 fields, finite numbers, unit quaternions within
  :data:`QUATERNION_TOLERANCE`, each name once; a submission lists file names of known queries);
- :func:`parse_thresholds`: ``aachen`` | ``paper`` | ``"M,DEG M,DEG ..."``;
- :func:`evaluate`: recall and median errors per condition (what the localize and aachen jobs'
  ``--ground-truth`` report); :func:`score_submission`: the scorer (validation, per-query rows,
  failures, arbitrary units scaled by :func:`scene_size` / :data:`SCENE_SIZE_REFERENCE_M`);
- :func:`recall_table`: one markdown form for every job (localize, aachen, score_localization).

The Aachen layout's defaults (where the true poses and query lists of a dataset are) stay in
:func:`sgformer_hloc.aachen.score`; the localization flow in :mod:`sgformer_hloc.localization`.
Both import from here; this module imports neither.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from . import geometry as geo
from . import io as hio
from . import metrics as M
from .errors import DatasetError, LocalizationError, SubmissionError

if TYPE_CHECKING:
    import pycolmap

logger = logging.getLogger(__name__)


class QueryList(Protocol):
    """What a query list gives the scorer (:class:`sgformer_hloc.localization.Queries`)."""

    condition: dict[str, str]

    @property
    def names(self) -> list[str]: ...


THRESHOLD_SETS = {
    "aachen": ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0)),
    "paper": ((0.25, 2.0), (0.5, 5.0), (1.0, 10.0)),
}
#: Scenes in arbitrary units: the position thresholds are scaled by scene size / this many metres,
#: the scene size being the median distance between the database camera centres
#: (:func:`scene_size`); i.e. the metric thresholds are read as if the scene were a 3 m room
#: (hololens_room, metric, has 3.24 m: its scaled thresholds are 1.08 x the metric ones).
SCENE_SIZE_REFERENCE_M = 3.0


# =============================================================================================
# Reading and validating
# =============================================================================================
#: unit quaternions in submission and ground-truth lines: ``|norm - 1|`` at most this
QUATERNION_TOLERANCE = 1e-6
POSE_FIELDS = "name qw qx qy qz tx ty tz"


def _pose_lines(path: Path, what: str, comments: bool
                ) -> Iterator[tuple[int, str | None, np.ndarray | None, str | None]]:
    """``(lineno, name, values, problem)`` of each line of a pose file (``comments``: blank and
    ``#`` lines skipped, else they are problems); the name may hold spaces, the 7 numbers may not."""
    for lineno, line in enumerate(hio.read_text(path, what).splitlines(), 1):
        if comments and (not line.strip() or line.lstrip().startswith("#")):
            continue
        parts = line.rsplit(maxsplit=7)
        if not parts:
            yield lineno, None, None, "empty line"
            continue
        if len(parts) != 8:
            yield lineno, None, None, f"{len(parts)} fields, expected 8 ({POSE_FIELDS})"
            continue
        try:
            values = np.array([float(v) for v in parts[1:]])
        except ValueError:
            yield lineno, parts[0], None, "non-numeric pose values"
            continue
        norm = np.linalg.norm(values[:4])
        if not np.all(np.isfinite(values)):
            yield lineno, parts[0], values, "non-finite pose values"
        elif abs(norm - 1.0) > QUATERNION_TOLERANCE:
            yield lineno, parts[0], values, (f"quaternion norm {norm:.9f} != 1 (unit quaternions: "
                                             f"|norm - 1| <= {QUATERNION_TOLERANCE:g})")
        else:
            yield lineno, parts[0], values, None


def _problems(path: Path, what: str, problems: list[str]) -> str:
    more = f" (and {len(problems) - 10} more)" if len(problems) > 10 else ""
    n = len(problems)
    return f"{path} is not a valid {what} ({n} problem{'s' if n > 1 else ''}): " + "; ".join(problems[:10]) + more


def read_ground_truth(path: str | Path) -> dict[str, np.ndarray]:
    """True poses (``name qw qx qy qz tx ty tz`` lines, the submission format) -> ``{name: 4x4
    world-to-camera}``, every line checked first (8 fields, finite numbers, unit quaternions, each
    name once); a bad file is a :class:`DatasetError` naming its lines."""
    path = Path(path)
    poses: dict[str, np.ndarray] = {}
    first: dict[str, int] = {}
    problems = []
    for lineno, name, values, problem in _pose_lines(path, "ground-truth file", comments=True):
        if name is not None and name in first:
            problem = f"{name} listed again (first on line {first[name]})"
        if problem:
            problems.append(f"line {lineno}: {problem}")
            continue
        first[name] = lineno
        poses[name] = geo.pose_matrix(geo.qvec_to_rotmat(values[:4]), values[4:])
    if problems:
        raise DatasetError(_problems(path, "ground-truth file", problems))
    if not poses:
        raise DatasetError(f"{path}: no ground-truth poses ({POSE_FIELDS} lines)")
    return poses


def validate_submission(path: str | Path, query_names: list[str] | tuple[str, ...],
                        allow_missing=()) -> int:
    """Check an Aachen / visuallocalization.net submission: lines ``name qw qx qy qz tx ty tz``,
    names are file names only, each listed query exactly once (except ``allow_missing``), no other
    names, finite numbers, unit quaternions. Returns the number of lines; raises
    :class:`SubmissionError` listing every problem."""
    path = Path(path)
    expected = {Path(n).name for n in query_names}
    may_miss = {Path(n).name for n in allow_missing}
    seen: dict[str, int] = {}
    problems: list[str] = []
    num_lines = 0
    for lineno, name, _, problem in _pose_lines(path, "submission", comments=False):
        num_lines = lineno
        if name is not None:
            if "/" in name or "\\" in name:
                problems.append(f"line {lineno}: {name!r} is a path; write the file name only")
            if name in seen:
                problems.append(f"line {lineno}: {name} listed again (first on line {seen[name]})")
            seen.setdefault(name, lineno)
            if Path(name).name not in expected:
                problems.append(f"line {lineno}: {name} is not a listed query")
        if problem:
            problems.append(f"line {lineno}: {problem}")
    if seen and not expected & {Path(n).name for n in seen}:
        problems.append(f"none of its {len(seen)} names is a listed query (a submission of another dataset?)")
    missing = sorted(expected - {Path(n).name for n in seen} - may_miss)
    if missing:
        problems.append(f"{len(missing)} listed queries have no line: {missing[:10]}"
                        f"{' ...' if len(missing) > 10 else ''}")
    if problems:
        raise SubmissionError(_problems(path, "submission", problems))
    return num_lines


# =============================================================================================
# Scoring
# =============================================================================================
def parse_thresholds(text: str | Sequence[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    """``aachen`` | ``paper`` | ``"0.25,2 0.5,5 5,10"`` -> ((m, deg), ...)."""
    if not isinstance(text, str):
        out = tuple((float(a), float(b)) for a, b in text)
    elif text in THRESHOLD_SETS:
        return THRESHOLD_SETS[text]
    else:
        try:
            out = tuple(tuple(float(v) for v in item.split(",")) for item in text.replace(";", " ").split())
        except ValueError:
            out = ()
        if not out or any(len(t) != 2 for t in out):
            raise LocalizationError(f"--thresholds takes 'aachen', 'paper' or 'M,DEG M,DEG ...', not {text!r}")
    bad = [t for t in out if not (0 < t[0] < np.inf and 0 < t[1] <= 180)]
    if bad:
        raise LocalizationError(f"--thresholds {text!r}: each needs a finite distance > 0 and an angle in "
                                f"(0, 180] degrees, not {', '.join(f'{m:g},{d:g}' for m, d in bad)}")
    return out  # type: ignore[return-value]


def query_conditions(queries: QueryList | Mapping[str, str] | Sequence[str]) -> dict[str, str]:
    """{name: condition} of a query list (:class:`sgformer_hloc.localization.Queries`), of a
    mapping, or of names (condition ``all``)."""
    if not isinstance(queries, Mapping) and hasattr(queries, "condition") and hasattr(queries, "names"):
        return {n: queries.condition[n] for n in queries.names}
    return dict(queries) if isinstance(queries, Mapping) else {n: "all" for n in queries}


def evaluate(submission: Path, ground_truth: Path | Mapping[str, np.ndarray],
             queries: QueryList | Mapping[str, str] | Sequence[str],
             thresholds: Sequence[tuple[float, float]], scale: float = 1.0) -> dict:
    """Recall and median errors of a submission file against ground-truth poses, per condition and
    overall; queries missing from the submission count as failures. ``queries``: a
    query list, ``{name: condition}`` or names (one condition, ``all``). ``scale``
    multiplies the position thresholds (arbitrary units, :func:`score_submission`)."""
    estimates = M.read_pose_file(submission)
    gt = read_ground_truth(ground_truth) if isinstance(ground_truth, (str, Path)) else dict(ground_truth)
    gt_base = {Path(n).name: T for n, T in gt.items()}
    condition = query_conditions(queries)
    without = [n for n in condition if Path(n).name not in gt_base]
    if without:
        logger.warning("%d queries have no ground-truth pose, not evaluated: %s", len(without), without[:5])
    used = scaled_thresholds(thresholds, scale)
    out: dict[str, dict] = {}
    conditions = list(dict.fromkeys(condition.values()))
    for cond in conditions + (["all"] if len(conditions) > 1 else []):
        names = [n for n, c in condition.items() if (cond == "all" or c == cond) and Path(n).name in gt_base]
        if not names:
            continue
        r = M.localization_recall(estimates, {Path(n).name: gt_base[Path(n).name] for n in names}, used)
        r["errors"] = {k: [float(v) for v in e] for k, e in r["errors"].items()}
        out[cond] = r
    return out


def scene_size(rec: pycolmap.Reconstruction | Mapping[str, np.ndarray]) -> float:
    """The median distance between the camera centres of the registered images of a model (or of
    ``{name: 4x4 world-to-camera}`` poses), over all pairs: the size of a scene in its own units."""
    if isinstance(rec, Mapping):
        centres = np.array([-np.asarray(T)[:3, :3].T @ np.asarray(T)[:3, 3] for T in rec.values()])
    else:
        centres = np.array([im.projection_center() for im in rec.images.values() if im.has_pose])
    if len(centres) < 2:
        raise LocalizationError(f"The scene size needs at least 2 camera centres, got {len(centres)}")
    i, j = np.triu_indices(len(centres), 1)
    return float(np.median(np.linalg.norm(centres[i] - centres[j], axis=1)))


def scaled_thresholds(thresholds: Sequence[tuple[float, float]], scale: float
                      ) -> tuple[tuple[float, float], ...]:
    """Position thresholds times ``scale``, rotation thresholds as they are."""
    return tuple((float(m) * scale, float(d)) for m, d in thresholds)


def score_submission(submission: str | Path, ground_truth: str | Path | Mapping[str, np.ndarray],
                     queries: QueryList | Mapping[str, str] | Sequence[str] | None = None,
                     thresholds: str | Sequence[tuple[float, float]] = "aachen", units: str = "metric",
                     size: float | None = None, report: str | Path | Mapping | None = None) -> dict:
    """Score a submission against true poses (:func:`evaluate`, which the jobs' ``--ground-truth``
    use too, plus the per-query rows and the failures): every line validated first, per-query
    position / rotation errors, recall at ``thresholds`` and median errors (failures count as
    infinite errors), per condition, and the failed queries listed.

    ``units``: ``metric`` (thresholds in metres) or ``arbitrary``: the position thresholds are
    multiplied by ``size / SCENE_SIZE_REFERENCE_M`` (``size``: :func:`scene_size` of the
    database cameras; required then). ``report``: the localization ``*_report.json`` (default:
    the one beside the submission, when there): a query it lists as failed is a failure even when
    ``--fill-failed`` gave it a line (its filled pose is scored as submitted, as the benchmark
    would), and its inlier counts join the per-query rows."""
    submission = Path(submission)
    thresholds = parse_thresholds(thresholds)
    gt = read_ground_truth(ground_truth) if isinstance(ground_truth, (str, Path)) else dict(ground_truth)
    if units not in ("metric", "arbitrary"):
        raise LocalizationError(f"units must be 'metric' or 'arbitrary', not {units!r}")
    if units == "arbitrary" and not (size and size > 0):
        raise LocalizationError("Scoring a scene in arbitrary units needs its size (median distance "
                                "between the database camera centres)")
    scale = size / SCENE_SIZE_REFERENCE_M if units == "arbitrary" else 1.0
    condition = query_conditions(queries) if queries is not None else {n: "all" for n in gt}
    # every line checked first; a query without a line is a failure, not an error
    validate_submission(submission, list(condition), allow_missing=list(condition))
    if report is None and submission.with_name(submission.stem + "_report.json").is_file():
        report = submission.with_name(submission.stem + "_report.json")
    if isinstance(report, (str, Path)):
        report = json.loads(Path(report).read_text(encoding="utf-8"))
    details = {Path(n).name: r for n, r in (report or {}).get("queries", {}).items()}
    reported_failed = {Path(n).name for n in (report or {}).get("failed", [])}
    evals = evaluate(submission, gt, condition, thresholds, scale)
    submitted = {Path(n).name for n in M.read_pose_file(submission)}
    overall = evals.get("all") or next(iter(evals.values()), None)
    rows: dict[str, dict] = {}
    for name in condition:
        base = Path(name).name
        if overall is None or base not in gt:
            continue
        dt, dR = overall["errors"][base]
        d = details.get(base, {})
        failed = base not in submitted or base in reported_failed
        rows[name] = {"condition": condition[name], "localized": not failed, "submitted": base in submitted,
                      "dt": dt, "dR": dR, "dt_scene": dt / size if size else None,
                      "num_inliers": d.get("num_inliers"), "num_correspondences": d.get("num_correspondences"),
                      "inlier_ratio": d.get("inlier_ratio"), "reason": d.get("reason"),
                      "filled_from": d.get("filled_from")}
    failed = [n for n, r in rows.items() if not r["localized"]]
    ok = [r for r in rows.values() if r["localized"]]
    out = {"submission": str(submission), "units": units, "scene_size": size, "scale": scale,
           "thresholds": [tuple(t) for t in thresholds],
           "thresholds_used": [tuple(t) for t in scaled_thresholds(thresholds, scale)],
           "num_queries": len(rows), "num_localized": len(ok), "num_failed": len(failed), "failed": failed,
           "median_t_localized": float(np.median([r["dt"] for r in ok])) if ok else float("nan"),
           "median_R_localized": float(np.median([r["dR"] for r in ok])) if ok else float("nan"),
           "evaluation": evals, "queries": rows}
    if overall is not None:
        out.update(recall=overall["recall"], median_t=overall["median_t"], median_R=overall["median_R"])
    return out


def submission_labels(submissions: Sequence[str | Path], labels: Sequence[str] | None = None) -> list[str]:
    """One row label per submission: ``labels``, else the file stems, made unique by their folders
    (``a/sub.txt``, ``b/sub.txt`` -> ``a/sub``, ``b/sub``); a label given twice is an error."""
    if labels is None:
        paths = [Path(s) for s in submissions]
        labels = [p.stem for p in paths]
        depth = 1
        while len(set(labels)) < len(labels) and depth < 64:
            labels = ["/".join(p.with_suffix("").parts[-1 - depth:]) for p in paths]
            depth += 1
    labels = list(labels)
    if len(labels) != len(submissions):
        raise LocalizationError(f"{len(labels)} labels for {len(submissions)} submissions")
    twice = sorted({lbl for lbl in labels if labels.count(lbl) > 1})
    if twice:
        raise LocalizationError(f"one submission per label: {', '.join(twice)} given twice")
    return labels


def recall_table(scores: Mapping[str, dict]) -> str:
    """The recall table of every job, in markdown: one row per method (per condition too, in a
    column of its own, when a method's queries have more than one): queries, localized / failed,
    recall in % at each threshold (the thresholds used: scaled for arbitrary units), median errors
    over all queries (failures infinite). ``scores``: ``{method: score}``, each a
    :func:`score_submission` result."""
    first = next(iter(scores.values()))
    unit = "m" if first["units"] == "metric" else "u"
    by_condition = any(len(r.get("evaluation") or {}) > 1 for r in scores.values())
    heads = [f"{m:.3g} {unit}, {d:g} deg" for m, d in first["thresholds_used"]]
    lead = "| method | condition |" if by_condition else "| method |"
    lines = [f"{lead} queries | localized / failed | " + " | ".join(heads)
             + f" | median t ({unit}) | median R (deg) |", "|---" * (5 + by_condition + len(heads)) + "|"]
    nan = float("nan")
    for method, r in scores.items():
        per = (r.get("evaluation") or {}).items() if by_condition else [(None, r)]
        for cond, e in per:
            rows = [q for q in r["queries"].values() if cond in (None, "all") or q["condition"] == cond]
            ok = sum(q["localized"] for q in rows)
            vals = " | ".join(f"{100 * v:.1f}" for v in e.get("recall", []))
            cell = f"| {method} | {cond} |" if by_condition else f"| {method} |"
            lines.append(f"{cell} {e.get('num_queries', len(rows))} | {ok} / {len(rows) - ok} | {vals} | "
                         f"{e.get('median_t', nan):.3f} | {e.get('median_R', nan):.2f} |")
    return "\n".join(lines)
