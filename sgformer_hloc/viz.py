"""Figures for reports and pipelines: matches, confidence heatmaps, metric curves, models seen from
above, and several figures tiled into one picture (:func:`compose_figures`).

Uses matplotlib's object API with the Agg canvas only (no pyplot, no global backend switch), so it
works headless and from worker processes. Every ``plot_*`` function writes ``path`` (PNG/PDF/... by
suffix) when given and returns the :class:`matplotlib.figure.Figure` (:func:`plot_top_view` and
:func:`plot_model`, which draws a ``pycolmap.Reconstruction`` with it: the path).
:func:`compose_figures`, :func:`figure_to_array` and :func:`correctness_colors` moved here from
``pipelines/_common.py``.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from . import geometry as geo
from .retrieval import reconstruction_poses

logger = logging.getLogger(__name__)


def _figure(width: float, height: float, dpi: int = 100) -> Figure:
    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | Path | None, dpi: int | None = None) -> Figure:
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi or fig.dpi, bbox_inches="tight", pad_inches=0.05)
        logger.debug("Wrote %s", path)
    return fig


def _as_rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.dtype != np.uint8:
        image = np.clip(image * (255.0 if image.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return image


def match_colors(scores: np.ndarray, cmap: str = "turbo", vmin: float | None = None,
                 vmax: float | None = None) -> np.ndarray:
    """RGBA colours (N, 4) for confidence ``scores`` (N,); range [0, 1] unless vmin / vmax are given."""
    scores = np.asarray(scores, np.float64).ravel()
    lo = 0.0 if vmin is None else vmin
    hi = 1.0 if vmax is None else vmax
    return colormaps[cmap](np.clip((scores - lo) / max(hi - lo, 1e-12), 0, 1))


def correctness_colors(correct: np.ndarray) -> np.ndarray:
    """Green for correct, red for wrong matches (RGBA in [0, 1])."""
    correct = np.asarray(correct, bool)
    colors = np.zeros((len(correct), 4))
    colors[:, 3] = 1.0
    colors[correct, 1] = 0.85
    colors[~correct, 0] = 0.95
    return colors


def plot_matches(image0: np.ndarray, image1: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray,
                 scores: np.ndarray | None = None, path: str | Path | None = None, title: str | None = None,
                 colors: np.ndarray | None = None, max_matches: int | None = 2000, linewidth: float = 0.6,
                 point_size: float = 2.0, cmap: str = "turbo", dpi: int = 100, seed: int = 0) -> Figure:
    r"""Side-by-side images with one line per match, coloured by confidence.

    Args:
        image0, image1: uint8 (or [0, 1] float) gray or RGB images.
        kpts0, kpts1: (N, 2) matched keypoints (hloc frame: pixel centres at integer coordinates).
        scores: (N,) confidences in [0, 1] for the colour map (ignored if ``colors`` is given).
        path: output file; None to only return the figure.
        title: figure title (e.g. method and number of matches).
        colors: (N, 3) or (N, 4) RGB(A) in [0, 1], e.g. green/red for correct/wrong matches.
        max_matches: draw at most this many matches (a seeded random subset), None = all.

    Returns:
        the matplotlib Figure.
    """
    im0, im1 = _as_rgb(image0), _as_rgb(image1)
    kpts0, kpts1 = np.asarray(kpts0, np.float64).reshape(-1, 2), np.asarray(kpts1, np.float64).reshape(-1, 2)
    n = len(kpts0)
    if colors is None:
        colors = match_colors(np.ones(n) if scores is None else scores, cmap)
    colors = np.asarray(colors, np.float64).reshape(n, -1) if n else np.zeros((0, 4))
    if max_matches is not None and n > max_matches:
        keep = np.sort(np.random.default_rng(seed).choice(n, max_matches, replace=False))
        kpts0, kpts1, colors = kpts0[keep], kpts1[keep], colors[keep]
    h = max(im0.shape[0], im1.shape[0])
    gap = max(4, im0.shape[1] // 50)
    canvas = np.full((h, im0.shape[1] + gap + im1.shape[1], 3), 255, np.uint8)
    canvas[:im0.shape[0], :im0.shape[1]] = im0
    canvas[:im1.shape[0], im0.shape[1] + gap:] = im1
    width_in = canvas.shape[1] / dpi
    fig = _figure(max(width_in, 4.0), max(width_in, 4.0) * h / canvas.shape[1] + (0.35 if title else 0.0), dpi)
    ax = fig.add_axes((0, 0, 1, 1 if not title else h / (h + 0.35 * dpi)))
    ax.imshow(canvas, interpolation="nearest")
    ax.set_xlim(-0.5, canvas.shape[1] - 0.5)
    ax.set_ylim(canvas.shape[0] - 0.5, -0.5)
    ax.axis("off")
    if len(kpts0):
        from matplotlib.collections import LineCollection

        shift = im0.shape[1] + gap
        segments = np.stack([kpts0, kpts1 + [shift, 0]], axis=1)
        ax.add_collection(LineCollection(segments, colors=colors, linewidths=linewidth, alpha=0.9))
        ax.scatter(kpts0[:, 0], kpts0[:, 1], s=point_size, c=colors, linewidths=0)
        ax.scatter(kpts1[:, 0] + shift, kpts1[:, 1], s=point_size, c=colors, linewidths=0)
    if title:
        fig.suptitle(title, fontsize=9, y=0.995)
    return _save(fig, path)


def plot_heatmap(image: np.ndarray, heatmap: np.ndarray, path: str | Path | None = None, title: str | None = None,
                 alpha: float = 0.55, cmap: str = "jet", vmin: float | None = 0.0, vmax: float | None = None,
                 colorbar: bool = True, dpi: int = 100) -> Figure:
    r"""An image with a per-pixel map (e.g. matching confidence) blended on top.

    Args:
        image: uint8 gray or RGB image (H, W[, 3]).
        heatmap: (H, W) or any size (drawn stretched over the image extent).
        alpha: opacity of the heatmap.
        vmin, vmax: colour range (default [0, max]).
    """
    im = _as_rgb(image)
    heatmap = np.asarray(heatmap, np.float64)
    h, w = im.shape[:2]
    fig = _figure(max(3.0, w / dpi) + (0.6 if colorbar else 0.0), max(2.0, h / dpi) + (0.3 if title else 0.0), dpi)
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(im, interpolation="nearest", extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    art = ax.imshow(heatmap, cmap=cmap, alpha=alpha, vmin=vmin, vmax=vmax, interpolation="bilinear",
                    extent=(-0.5, w - 0.5, h - 0.5, -0.5))
    ax.axis("off")
    if colorbar:
        fig.colorbar(art, ax=ax, fraction=0.04, pad=0.02)
    if title:
        ax.set_title(title, fontsize=9)
    return _save(fig, path)


def plot_curves(x: Sequence[float] | Mapping[str, Sequence[float]], ys: Mapping[str, Sequence[float]],
                path: str | Path | None = None, xlabel: str = "", ylabel: str = "", title: str | None = None,
                ylim: tuple[float, float] | None = None, logy: bool = False, markers: bool = True,
                size: tuple[float, float] = (4.5, 3.2)) -> Figure:
    r"""Line plot of several labelled series.

    Args:
        x: shared x values, or ``{label: x values}`` per series.
        ys: ``{label: y values}``.
    """
    fig = _figure(*size)
    ax = fig.add_subplot(1, 1, 1)
    for label, y in ys.items():
        xs = x[label] if isinstance(x, Mapping) else x
        ax.plot(xs, y, marker="o" if markers else None, markersize=3, linewidth=1.4, label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if logy:
        ax.set_yscale("log")
    if ylim:
        ax.set_ylim(*ylim)
    ax.grid(True, alpha=0.3)
    if len(ys) > 1 or any(ys):
        ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_mma(thresholds: Sequence[float], mma: Mapping[str, Sequence[float]], path: str | Path | None = None,
             title: str | None = "Mean matching accuracy") -> Figure:
    """MMA vs pixel threshold for several methods (HPatches plot)."""
    return plot_curves(thresholds, mma, path, "threshold [px]", "MMA", title, ylim=(0, 1))


def plot_cumulative_errors(errors: Mapping[str, Sequence[float]], path: str | Path | None = None,
                           max_error: float = 20.0, xlabel: str = "pose error [deg]",
                           title: str | None = "Cumulative error") -> Figure:
    """Fraction of pairs with error <= x, for x in [0, max_error] (the curve whose area is the AUC)."""
    xs = np.linspace(0, max_error, 201)
    curves = {}
    for label, e in errors.items():
        e = np.sort(np.asarray(list(e), np.float64))
        curves[label] = np.searchsorted(e, xs, side="right") / max(len(e), 1)
    return plot_curves(xs, curves, path, xlabel, "fraction of pairs", title, ylim=(0, 1), markers=False)


def read_csv_log(path: str | Path) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV log (header row; empty / non-numeric cells become nan)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = {}
    for key in (rows[0].keys() if rows else []):
        vals = []
        for r in rows:
            try:
                vals.append(float(r[key]))
            except (TypeError, ValueError):
                vals.append(np.nan)
        if not np.all(np.isnan(vals)):
            out[key] = np.asarray(vals)
    return out


def plot_training_curves(log: str | Path | Mapping[str, Sequence[float]], path: str | Path | None = None,
                         x_key: str = "step", keys: Sequence[str] | None = None, logy: bool = True,
                         title: str | None = "Training") -> Figure:
    r"""Training curves from a CSV log (or a dict of columns): one panel per metric.

    Args:
        log: CSV path (e.g. the trainer's log) or ``{column: values}``.
        x_key: the x column (falls back to the row index if absent).
        keys: columns to plot (default: every numeric column containing "loss", then the others).
        logy: log scale for the loss panels.
    """
    cols = read_csv_log(log) if isinstance(log, (str, Path)) else {k: np.asarray(v, np.float64) for k, v in log.items()}
    n = len(next(iter(cols.values()))) if cols else 0
    x = cols.get(x_key, np.arange(n))
    if keys is None:
        others = [k for k in cols if k != x_key and k not in ("epoch", "time", "lr")]
        keys = [k for k in others if "loss" in k] + [k for k in others if "loss" not in k]
    keys = list(keys) or []
    fig = _figure(4.0 * max(1, min(3, len(keys))), 3.0 * max(1, int(np.ceil(len(keys) / 3))))
    for i, key in enumerate(keys):
        ax = fig.add_subplot(max(1, int(np.ceil(len(keys) / 3))), min(3, len(keys)), i + 1)
        y = cols[key]
        ok = np.isfinite(y)
        ax.plot(x[ok], y[ok], linewidth=1.2)
        if logy and "loss" in key and np.all(y[ok] > 0):
            ax.set_yscale("log")
        ax.set_title(key, fontsize=9)
        ax.set_xlabel(x_key, fontsize=8)
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def _centres(poses: Mapping[str, np.ndarray]) -> np.ndarray:
    """(N, 3) centres of 3x4 / 4x4 world-to-camera poses."""
    if not poses:
        return np.zeros((0, 3))
    return np.stack([geo.camera_center(np.asarray(T)) for T in poses.values()])


def up_vector(poses: Mapping[str, np.ndarray], centres: np.ndarray | None = None) -> np.ndarray:
    """World "up": minus the mean camera y axis (image down) when the cameras agree on it (upright
    photos), else the normal of the plane of the camera centres if they spread in a plane (a ring
    of views, some upside down as in the Middlebury temple), oriented like the mean up."""
    R = np.stack([np.asarray(T)[:3, :3] for T in poses.values()])
    m = -R[:, 1, :].mean(0)  # camera y axis (image down) in world coordinates
    agreement = float(np.linalg.norm(m))
    if agreement < 0.8 and centres is not None and len(centres) >= 3:
        _, sv, Vt = np.linalg.svd(centres - centres.mean(0))
        if sv[1] > 0.2 * sv[0] and sv[2] < 0.5 * sv[1]:
            n = Vt[2]
            return n if n @ m >= 0 else -n
    return m / max(agreement, 1e-12)


def plot_top_view(points: np.ndarray, poses: Mapping[str, np.ndarray], path: str | Path,
                  title: str | None = None, extra_cameras: Mapping[str, Mapping[str, np.ndarray]] | None = None,
                  max_points: int = 20000, seed: int = 0) -> Path:
    """A model seen from above: ``points`` (N, 3) in grey and the cameras ``poses`` ({name: 3x4
    world-to-camera}) as centres with viewing directions (blue), projected on the ground plane
    (normal :func:`up_vector`); ``extra_cameras`` = {label: {name: 3x4 world-to-camera}} drawn as
    extra markers (e.g. ground-truth and estimated query poses)."""
    centres = _centres(poses)
    up = up_vector(poses, centres) if poses else np.array([0.0, 0.0, 1.0])
    xyz = np.asarray(points, np.float64).reshape(-1, 3)
    num_points = len(xyz)
    if len(xyz) > max_points:
        xyz = xyz[np.random.default_rng(seed).choice(len(xyz), max_points, replace=False)]
    ref = centres if len(centres) >= 2 else xyz
    flat = ref - np.outer(ref @ up, up) if len(ref) else np.zeros((0, 3))
    if len(flat) >= 2:
        _, _, Vt = np.linalg.svd(flat - flat.mean(0))
        e1 = Vt[0] - (Vt[0] @ up) * up
    else:
        e1 = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)

    def proj(p: np.ndarray) -> np.ndarray:
        return np.stack([p @ e1, p @ e2], -1)

    fig = _figure(6, 6, dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    if len(xyz):
        p = proj(xyz)
        lo, hi = np.percentile(p, 1, axis=0), np.percentile(p, 99, axis=0)
        keep = np.all((p >= lo - 0.2 * (hi - lo)) & (p <= hi + 0.2 * (hi - lo)), axis=1)
        ax.scatter(*p[keep].T, s=0.5 if keep.sum() > 5000 else 2.0, c="0.45", alpha=0.6, linewidths=0,
                   label=f"{num_points} points")
    span = np.ptp(proj(np.concatenate([centres, xyz])), axis=0).max() if len(centres) + len(xyz) else 1.0

    def draw(cams: Mapping[str, np.ndarray], color: str, label: str, marker: str, arrows: bool,
             size: float = 14) -> None:
        if not cams:
            return
        c = proj(_centres(cams))
        ax.scatter(*c.T, s=size, c=color, marker=marker, label=label, zorder=3)
        if arrows:  # viewing directions
            d = proj(np.stack([np.asarray(T)[2, :3] for T in cams.values()]))
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            ax.quiver(*c.T, *d.T, color=color, angles="xy", scale_units="xy", scale=1 / (0.03 * span),
                      width=0.003, zorder=3)

    draw(poses, "tab:blue", f"{len(poses)} cameras", "o", True)
    for k, ((label, cams), color, marker) in enumerate(zip((extra_cameras or {}).items(),
                                                           ("tab:green", "tab:red", "tab:orange", "tab:purple"),
                                                           ("s", "^", "v", "D"))):
        draw(cams, color, label, marker, arrows=k == 0, size=14 if k == 0 else 10)
    ax.set_aspect("equal", adjustable="datalim")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    ax.set_title(title or "model seen from above", fontsize=9)
    ax.grid(True, alpha=0.25)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


def plot_model(reconstruction: Any, path: str | Path, **kwargs: Any) -> Path:
    """:func:`plot_top_view` of a ``pycolmap.Reconstruction``: its 3D points and registered cameras
    (``kwargs`` go to :func:`plot_top_view`). Moved here from ``pipelines/reconstruct.py``."""
    xyz = np.array([p.xyz for p in reconstruction.points3D.values()]).reshape(-1, 3)
    return plot_top_view(xyz, reconstruction_poses(reconstruction), path, **kwargs)


# =============================================================================================
# Composed figures
# =============================================================================================
def figure_to_array(fig: Figure) -> np.ndarray:
    """RGB uint8 pixels of a matplotlib figure (Agg canvas)."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def compose_figures(grid: Sequence[Sequence[Any]], path: Path, gap: int = 8) -> Path:
    """Tile figures (or RGB arrays; None = skipped) row by row into one PNG: cells top-aligned and
    padded to the row's tallest cell, rows padded to the widest row, white gaps of ``gap`` px."""
    rows = []
    for row in grid:
        cells = [figure_to_array(c) if c is not None and not isinstance(c, np.ndarray) else c for c in row]
        cells = [c for c in cells if c is not None]
        if not cells:
            continue
        h = max(c.shape[0] for c in cells)
        padded = []
        for c in cells:
            pad = np.full((h, c.shape[1], 3), 255, np.uint8)
            pad[:c.shape[0]] = c
            padded.append(pad)
            padded.append(np.full((h, gap, 3), 255, np.uint8))
        rows.append(np.concatenate(padded[:-1], axis=1))
    if not rows:
        raise ValueError("nothing to draw")
    width = max(r.shape[1] for r in rows)
    out = []
    for r in rows:
        pad = np.full((r.shape[0], width, 3), 255, np.uint8)
        pad[:, :r.shape[1]] = r
        out.append(pad)
        out.append(np.full((gap, width, 3), 255, np.uint8))
    canvas = np.concatenate(out[:-1], axis=0)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR)):
        raise OSError(f"Could not write {path}")
    return path
