"""The demo: render a town square, build a reference model, localize day and night queries.

::

    sgformer-hloc demo [--outputs sgformer_demo]      # shipped weights sgformer_hloc/weights/demo.pt
    sgformer-hloc demo --weights PATH                 # another checkpoint
    sgformer-hloc demo --preset tiny                  # random weights: tests the pipeline only

No data is needed: :func:`sgformer_hloc.synthetic.write_aachen_dataset` renders a world of textured
planes (paved square, facades, kiosks, street lamps) in the Aachen v1.1 layout: ``--num-db`` (30)
database views on a ring with a COLMAP model of their poses, ``--num-day`` (20) and ``--num-night``
(20) queries 10-30 deg from their nearest db view (night = strong darkening, colour shift, lamps,
noise), ground-truth query poses, and a covisibility pairs list standing in for NetVLAD retrieval
(``--retrieval vlad`` uses the built-in VLAD retrieval instead).

Each matcher (``--matchers sgformer,sift``: SGFormer and OpenCV SIFT on the same world, pairs and
aggregation) runs the aachen flow (:func:`sgformer_hloc.aachen.localize`, v1.1 path): covisibility
db pairs, dense matching, known-pose triangulation, query matching,
``estimate_and_refine_absolute_pose``. Outputs in
``--outputs``: ``world/`` (the rendered dataset), ``<matcher>/`` (hloc files, the triangulated
model, the submission ``Aachen-v1.1_*.txt`` and its report), ``recall.md`` (the recall table, also
printed), ``demo_report.json``, ``top_view.png`` (reference model, true and estimated query
cameras), ``errors.png`` (cumulative position errors) and ``matches_<matcher>.png`` (a night query
and its best db image). Everything is reused on a rerun (``--overwrite`` recomputes).

Runtime: a few minutes on a 2-core CPU at the default size (320x240 images, 5 covisible db pairs
per db image, 3 retrieved db images per query).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import sgformer_hloc
from sgformer_hloc import aachen, jobs, matching, synthetic, viz
from sgformer_hloc import argtypes as A
from sgformer_hloc import io as hio
from sgformer_hloc import metrics as M
from sgformer_hloc import submissions
from sgformer_hloc.errors import LocalizationError
from sgformer_hloc.images import read_image

logger = logging.getLogger("sgformer_hloc.pipelines.demo")

JOB = "demo"
WORLD_FORMAT = 1
#: ``--db-arc``: degrees of the db ring, a full turn at most
DB_ARC = A.finite_float_in(0.0, 360.0, lo_open=True)


def render_world(root: Path, num_db: int = 30, num_day: int = 20, num_night: int = 20,
                 image_size: tuple[int, int] = (320, 240), seed: int = 0, db_arc_deg: float = 360.0,
                 num_retrieval: int = 10, overwrite: bool = False) -> dict:
    """Render (or reuse) the Aachen-layout world under ``root``; returns paths."""
    root = Path(root)
    settings = {"format": WORLD_FORMAT, "num_db": num_db, "num_day": num_day, "num_night": num_night,
                "image_size": list(image_size), "seed": seed, "db_arc_deg": db_arc_deg,
                "num_retrieval": num_retrieval, "version": sgformer_hloc.__version__}
    stamp = root / "world.json"
    paths = {"root": root, "images": root / "images_upright", "model": root / aachen.V11_MODEL,
             "ground_truth": root / "queries" / "ground_truth_poses.txt",
             "retrieval_pairs": root / f"pairs-query-covisibility{num_retrieval}.txt"}
    if not overwrite and stamp.is_file() and json.loads(stamp.read_text()) == settings \
            and paths["ground_truth"].is_file():
        logger.info("Reusing the rendered world in %s.", root)
        return paths
    t0 = time.perf_counter()
    logger.info("Rendering the town square: %d db views, %d day + %d night queries at %dx%d ...",
                num_db, num_day, num_night, *image_size)
    synthetic.write_aachen_dataset(root, num_db=num_db, num_day=num_day, num_night=num_night,
                                   image_size=tuple(image_size), seed=seed, db_arc_deg=db_arc_deg,
                                   num_retrieval=num_retrieval)
    hio.write_json_atomic(stamp, settings)
    logger.info("Rendered in %.1f s.", time.perf_counter() - t0)
    return paths


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise LocalizationError(f"--image-size takes WIDTHxHEIGHT (e.g. 320x240), not {text!r}") from None
    if w < 64 or h < 64:
        raise LocalizationError(f"--image-size {text}: at least 64x64")
    return w, h


def _night_example(report: dict) -> tuple[str, str] | None:
    queries = report["queries"]
    night = [n for n, r in queries.items() if r["condition"] == "night" and r["db"]] or \
        [n for n, r in queries.items() if r["db"]]
    if not night:
        return None
    return night[0], queries[night[0]]["db"][0]


def plot_example(report: dict, image_dir: Path, path: Path, label: str) -> Path | None:
    """Raw matches of a night query with its best retrieved db image."""
    pair = _night_example(report)
    if pair is None:
        return None
    q, db = pair
    matches = Path(report["reference_matches"])
    with hio.open_h5(matches, "r") as fd:
        key, reverse = hio.find_pair(fd, q, db)
        k0, k1, sc = fd[key]["keypoints0"][()], fd[key]["keypoints1"][()], fd[key]["scores"][()]
    if reverse:
        k0, k1 = k1, k0
    r = report["queries"][q]
    status = (f"pose: {r['num_inliers']} inliers over {len(r['db'])} db images" if r["success"]
              else "pose failed")
    viz.plot_matches(read_image(image_dir / q, grayscale=False), read_image(image_dir / db, grayscale=False),
                     k0, k1, sc / max(float(sc.max()), 1e-6) if len(sc) else sc, path,
                     title=f"{label}: {Path(q).name} - {Path(db).name}: {len(sc)} matches, {status}")
    return path


def side_by_side(evals: dict[str, dict], thresholds) -> str:
    """Recall (%) with one column per method: rows = condition x threshold, then medians."""
    methods = list(evals)
    conds = [c for c in ("day", "night", "all") if any(c in e for e in evals.values())]
    lines = ["| condition | threshold | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for cond in conds:
        for k, (m, d) in enumerate(thresholds):
            vals = [f"{100 * evals[x][cond]['recall'][k]:.1f}" if cond in evals[x] else "-" for x in methods]
            lines.append(f"| {cond} | {m:g} m, {d:g} deg | " + " | ".join(vals) + " |")
        med = [f"{evals[x][cond]['median_t']:.3f} m / {evals[x][cond]['median_R']:.2f} deg"
               if cond in evals[x] else "-" for x in methods]
        lines.append(f"| {cond} | median error | " + " | ".join(med) + " |")
    return "\n".join(lines)


def main(outputs: str | Path = "sgformer_demo", weights: str | Path | None = "demo",
         preset: str | None = None, matchers_list: tuple[str, ...] = ("sgformer", "sift"),
         num_db: int = 30, num_day: int = 20, num_night: int = 20,
         image_size: tuple[int, int] = (320, 240), db_arc_deg: float = 360.0, num_covis: int = 5,
         num_loc: int = 3, retrieval_method: str = "covisibility", seed: int = 0,
         thresholds="aachen", fill_failed: bool = False, overwrite: bool = False) -> dict:
    """Run the demo; returns ``{"table", "reports", ...}`` (also ``demo_report.json``)."""
    t_start = time.perf_counter()
    outputs = Path(outputs)
    thresholds = submissions.parse_thresholds(thresholds)
    unknown = [m for m in matchers_list if m not in matching.MATCHER_NAMES]
    if unknown or not matchers_list:
        raise LocalizationError(f"--matchers takes a comma-separated subset of {matching.MATCHER_NAMES}, "
                                f"not {','.join(matchers_list)!r}")
    # fail before rendering when the weights are missing
    setups = {m: matching.matching_setup(m, "sgformer_aachen", weights, preset) for m in matchers_list}
    world = render_world(outputs / "world", num_db, num_day, num_night, image_size, seed, db_arc_deg,
                         overwrite=overwrite)
    reports, evals = {}, {}
    for name, setup in setups.items():
        logger.info("=== %s ===", setup.label)
        query_pairs = world["retrieval_pairs"] if retrieval_method == "covisibility" else None
        report = aachen.localize(world["root"], outputs / name, version="1.1", num_covis=num_covis,
                                 query_pairs=query_pairs, num_loc=num_loc if query_pairs else None,
                                 retrieval_method="vlad" if retrieval_method == "covisibility" else retrieval_method,
                                 num_retrieved=num_loc, ground_truth=world["ground_truth"],
                                 thresholds=thresholds, seed=seed, fill_failed=fill_failed,
                                 overwrite=overwrite, setup=setup)
        reports[setup.label] = report
        evals[setup.label] = report["evaluation"]
    table = side_by_side(evals, thresholds)
    ref_rows = ["| method | db images | 3D points | mean track | localized | seconds |", "|---|---|---|---|---|---|"]
    for label, r in reports.items():
        ref_rows.append(f"| {label} | {r['reference']['num_reg_images']} | {r['reference']['num_points3D']} | "
                        f"{r['reference'].get('mean_track_length', 0):.2f} | {r['num_localized']} / "
                        f"{r['num_queries']} | {r['seconds']:.0f} |")
    ref_table = "\n".join(ref_rows)

    # pictures
    first = max(reports.values(), key=lambda r: r["reference"]["num_points3D"])
    import pycolmap

    gt = submissions.read_ground_truth(world["ground_truth"])
    extra = {"true query poses": {n: T[:3, :4] for n, T in gt.items()}}
    for label, r in reports.items():
        est = M.read_pose_file(r["submission"])
        extra[f"{label} estimates"] = {n: T[:3, :4] for n, T in est.items()}
    ref_model = pycolmap.Reconstruction(first["reference_model"])
    pictures = {"top_view": viz.plot_model(ref_model, outputs / "top_view.png", extra_cameras=extra,
                                           title=f"reference model ({first['matcher']}) and queries")}
    errors = {}
    for label, ev in evals.items():
        for cond in ("day", "night"):
            if cond in ev:
                errors[f"{label} {cond}"] = [e[0] for e in ev[cond]["errors"].values()]
    viz.plot_cumulative_errors(errors, outputs / "errors.png", max_error=2.0,
                               xlabel="camera position error [m]", title="localization: cumulative errors")
    pictures["errors"] = outputs / "errors.png"
    for label, r in reports.items():
        name = label.split(":")[0].split("@")[0]
        p = plot_example(r, world["images"], outputs / f"matches_{name}.png", label)
        if p is not None:
            pictures[f"matches_{name}"] = p

    text = (f"# SGFormer demo: rendered town square\n\n{num_db} db views, {num_day} day + {num_night} "
            f"night queries, {image_size[0]}x{image_size[1]} px; query pairs: "
            f"{'covisibility stand-in for NetVLAD' if retrieval_method == 'covisibility' else retrieval_method}"
            f" top {num_loc}.\n\n## Recall (%)\n\n{table}\n\n## Reference models\n\n{ref_table}\n")
    (outputs / "recall.md").write_text(text)
    out = {"job": JOB, "version": sgformer_hloc.__version__, "table": table, "reference_table": ref_table,
           "world": {k: str(v) for k, v in world.items()},
           "reports": {k: {kk: vv for kk, vv in v.items() if kk not in ("queries", "table")}
                       for k, v in reports.items()},
           "pictures": {k: str(v) for k, v in pictures.items()}, "seconds": time.perf_counter() - t_start}
    hio.write_json_atomic(outputs / "demo_report.json", hio.jsonable(out))
    logger.info("Demo done in %.0f s: %s", out["seconds"], outputs / "recall.md")
    return out


def cli(argv: list[str] | None = None) -> dict:
    """``sgformer-hloc demo``: :func:`main` with the command-line options."""
    parser = jobs.job_parser(
        JOB, __doc__, "Without weights: the demo stops with a message naming sgformer_hloc/weights/demo.pt; "
                      "pass --weights PATH, or --preset tiny for random weights (pipeline test only).",
        prog="sgformer-hloc demo")
    parser.add_argument("--outputs", type=Path, default=Path("sgformer_demo"),
                        help="output folder (default: ./sgformer_demo)")
    parser.add_argument("--weights", default=None,
                        help="SGFormer checkpoint (default: 'demo' = sgformer_hloc/weights/demo.pt)")
    parser.add_argument("--preset", choices=["tiny", "outdoor"], default=None,
                        help="random weights of this preset when --weights is not given")
    parser.add_argument("--baselines", action="store_true",
                        help="also run the installed pretrained baselines (disk_lg, aliked_lg, xfeat, xfeat_lg; "
                             "optional wheels, README 'Baselines') on the same world: one more column each")
    parser.add_argument("--matchers", default="sgformer,sift",
                        help="comma-separated, compared on the same world (default: sgformer,sift)")
    counts = {"--num-db": (30, "db views"), "--num-day": (20, "day queries"), "--num-night": (20, "night queries"),
              "--num-covis": (5, "db pairs per db image"), "--num-loc": (3, "db images per query")}
    for flag, (default, what) in counts.items():
        parser.add_argument(flag, type=A.positive_int, default=default,
                            help=A.range_help(A.positive_int, f"{what} (default: {default})"))
    parser.add_argument("--image-size", default="320x240", help="WIDTHxHEIGHT (default: 320x240)")
    parser.add_argument("--db-arc", type=DB_ARC, default=360.0,
                        help=A.range_help(DB_ARC, "arc of the db ring in degrees (default: 360; smaller for "
                                                  "small worlds)"))
    parser.add_argument("--retrieval", choices=["covisibility", "vlad", "bow"], default="covisibility",
                        help="query pairs: the rendered covisibility list (NetVLAD stand-in, default) "
                             "or the built-in retrieval")
    parser.add_argument("--thresholds", default="aachen",
                        help="'aachen' (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg) (default), 'paper' "
                             "(..., (1 m, 10 deg)), or 'M,DEG M,DEG ...'")
    parser.add_argument("--fill-failed", action="store_true",
                        help="write failed queries with the best retrieved db pose")
    parser.add_argument("--seed", type=int, default=0, help="world and RANSAC seed (default: 0)")
    parser.add_argument("--overwrite", action="store_true", help="re-render and recompute everything")
    jobs.add_logging_arguments(parser)
    args = jobs.parse_job_args(parser, argv)

    def run() -> dict:
        names = tuple(m.strip() for m in args.matchers.split(",") if m.strip())
        if args.baselines:
            from sgformer_hloc import baselines

            missing = [b for b in baselines.NAMES if not baselines.available(b)]
            if missing:
                logger.warning("--baselines: %s not installed (%s)", ", ".join(missing), baselines.INSTALL_HINT)
            names += tuple(b for b in baselines.NAMES if b not in names and b not in missing)
        return main(args.outputs, args.weights, args.preset, names,
                    args.num_db, args.num_day, args.num_night, parse_size(args.image_size),
                    args.db_arc, args.num_covis, args.num_loc, args.retrieval, args.seed,
                    args.thresholds, args.fill_failed, args.overwrite)

    out = jobs.run_cli(JOB, run)
    print(f"Recall (%) on the rendered town square ({args.outputs}):")
    print(out["table"])
    print()
    print(out["reference_table"])
    return out


if __name__ == "__main__":
    cli()
