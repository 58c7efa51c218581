"""The reconstruct job's summary: the model's numbers (``summary.json``), their markdown table
(``summary.md``) and the top view (``model_top.png``), and whether a rerun may reuse the model
(its inputs stamped in ``summary.json``)."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import pycolmap

from .. import io as hio
from .. import retrieval, viz
from .mapping import MODEL_FILES

logger = logging.getLogger(__name__)
#: the summary of a run, beside its model
SUMMARY_FILE = "summary.json"


def previous_run(sfm_dir: Path, stamp: Mapping) -> dict | None:
    """The summary of the run in ``sfm_dir`` when its model is there and its inputs were ``stamp``
    (a rerun then reuses the model), else None."""
    path = sfm_dir / SUMMARY_FILE
    if not path.exists() or not all((sfm_dir / f).exists() for f in MODEL_FILES[:3]):
        return None
    try:
        old = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return old if old.get("inputs") == hio.jsonable(stamp) else None


def summarize(rec: pycolmap.Reconstruction, names: Sequence[str]) -> dict:
    """The model's numbers: registered images (and which), points, track length, reprojection error."""
    reg = retrieval.reconstruction_poses(rec)
    return {"num_images": len(names), "num_reg_images": rec.num_reg_images(),
            "num_points3D": rec.num_points3D(),
            "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
            "mean_reprojection_error": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else None,
            "mean_observations_per_image": float(rec.compute_mean_observations_per_reg_image())
            if rec.num_reg_images() else 0.0,
            "registered": sorted(reg), "unregistered": sorted(set(names) - set(reg))}


PHASES = ("matching", "verification", "pair_filter", "mapping", "checks")


def summary_markdown(s: dict) -> str:
    """``summary.md``: the summary's numbers, one row each (model check, filters, times, camera errors)."""
    rows = [("images registered", f"{s['num_reg_images']} / {s['num_images']}"),
            ("3D points", s["num_points3D"]), ("mean track length", f"{s['mean_track_length']:.2f}"),
            ("mean reprojection error (px)", "-" if s["mean_reprojection_error"] is None
             else f"{s['mean_reprojection_error']:.3f}"),
            ("mapper", s.get("mapper", "incremental")),
            ("mapping attempts", f"{len(s['attempts'])} (of at most {s['max_attempts']})"
             if s.get("mapper", "incremental") == "incremental" else "1 (global: one solve)"),
            ("pairs", f"{s['num_pairs']} ({s['pairs']})"), ("matcher", s["matcher"])]
    mc = s.get("model_check")
    if mc is not None:
        rows.append(("model check", f"passed ({mc['num_reg_images']} images registered, "
                                    f"{mc['num_points_3plus_views']} points seen in >= 3 images)" if mc["passed"]
                     else f"**FAILED** ({', '.join(mc['failed'])}): {mc['reason']}"))
    pf, fc = s.get("pair_filter"), s.get("fold_check")
    rows.append(("pair filter", "none" if not pf else
                 f"rotation consensus: kept {pf['pairs_kept']} of {pf['pairs_verified']} verified pairs"))
    if fc is not None:
        rows.append(("fold check (no reference needed)",
                     f"{len(fc['suspected'])} suspected: {', '.join(fc['suspected'][:8])}" if fc["suspected"]
                     else f"no suspected fold ({fc['pairs_checked']} pairs checked)"))
    ph = s.get("phase_seconds") or {}
    if ph:
        rows.append(("time per phase (s)" + (", of the reused run" if s.get("reused") else ""),
                     ", ".join(f"{k.replace('_', ' ')} {ph[k]:.1f}" for k in PHASES if ph.get(k) is not None)))
    rows.append(("time (s)", f"{s['seconds']:.1f}"))
    ce = s.get("camera_errors") or {}
    if "centre_error" in ce:
        rows += [("camera centre error, median / max", f"{ce['centre_error']['median']:.4g} / "
                  f"{ce['centre_error']['max']:.4g} ({100 * ce['centre_error_relative']['median']:.2f}% / "
                  f"{100 * ce['centre_error_relative']['max']:.2f}% of the scene radius)"),
                 ("camera rotation error, median / max (deg)", f"{ce['rotation_error_deg']['median']:.3f} / "
                  f"{ce['rotation_error_deg']['max']:.3f}"),
                 ("cameras compared", f"{ce['num_common']} of {ce['num_reference']} (alignment inliers "
                  f"{ce['alignment_inliers']})")]
    elif ce:
        rows.append(("camera errors", ce.get("note", "-")))
    return "| quantity | value |\n|---|---|\n" + "\n".join(f"| {a} | {b} |" for a, b in rows)


def write_summary(summary: dict, rec: pycolmap.Reconstruction, sfm_dir: Path) -> dict:
    """The top view, ``summary.json`` and ``summary.md`` of ``summary`` (the model ``rec``) in
    ``sfm_dir``, and the run's last log lines; returns ``summary`` with ``picture`` and ``table``."""
    title = f"{summary['matcher']}: {rec.num_reg_images()}/{summary['num_images']} images, {rec.num_points3D()} points"
    summary["picture"] = str(viz.plot_model(rec, sfm_dir / "model_top.png", title=title))
    hio.write_json_atomic(sfm_dir / SUMMARY_FILE, hio.jsonable(summary))
    summary["table"] = summary_markdown(summary)
    (sfm_dir / "summary.md").write_text(summary["table"] + "\n")
    logger.info("Model: %d / %d images registered, %d points, mean track %.2f, reprojection error "
                "%s px, %d attempt(s).", summary["num_reg_images"], summary["num_images"], summary["num_points3D"],
                summary["mean_track_length"], f"{summary['mean_reprojection_error']:.3f}"
                if summary["mean_reprojection_error"] is not None else "-", len(summary["attempts"]))
    if summary["unregistered"]:
        logger.info("Not registered: %s", summary["unregistered"][:20])
    return summary
