"""Procedural textures: band-limited and fractal noise, palettes, random shapes ("dead leaves"),
facade and paving patterns, and loading photo folders as textures."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

logger = logging.getLogger(__package__)  # the package's logger, shared by its modules (as before the split)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".bmp", ".tif", ".tiff")


def _rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def smooth_noise(rng: np.random.Generator, height: int, width: int, cell: float) -> np.ndarray:
    """Band-limited Gaussian noise (float32, about unit std) with features of ``cell`` pixels."""
    cell = max(float(cell), 1.0)
    gh, gw = int(np.ceil(height / cell)) + 3, int(np.ceil(width / cell)) + 3
    small = rng.standard_normal((gh, gw)).astype(np.float32)
    if cell <= 1.0:
        return small[:height, :width]
    big = cv2.resize(small, (int(round(gw * cell)), int(round(gh * cell))), interpolation=cv2.INTER_CUBIC)
    oy, ox = int(cell), int(cell)  # skip the first cell, where cubic interpolation has border effects
    return big[oy:oy + height, ox:ox + width] / 0.6


def multiscale_noise(rng: np.random.Generator, height: int, width: int, min_cell: float = 2.0,
                     max_cell: float | None = None, persistence: float = 0.65) -> np.ndarray:
    """Fractal noise (float32, unit std): octaves of white noise from features of ``max_cell`` down
    to ``min_cell`` pixels, each octave's amplitude ``persistence`` times the previous one's.

    Built coarse to fine with ``cv2.pyrUp`` (one full-size resize at the end), so it is cheap.
    """
    max_cell = max(float(max_cell or max(height, width) / 4), float(min_cell))
    n_octaves = int(np.floor(np.log2(max_cell / min_cell))) + 1
    coarse = min_cell * 2 ** (n_octaves - 1)
    img = rng.standard_normal((int(np.ceil(height / coarse)) + 2, int(np.ceil(width / coarse)) + 2)).astype(np.float32)
    amp = 1.0
    for _ in range(n_octaves - 1):
        img = cv2.pyrUp(img) * 2.0  # pyrUp halves the amplitude of the finest octave; keep it
        amp *= persistence
        img += amp * rng.standard_normal(img.shape).astype(np.float32)
    cell = max(float(min_cell), 1.0)
    big = cv2.resize(img, (int(round(img.shape[1] * cell)), int(round(img.shape[0] * cell))),
                     interpolation=cv2.INTER_CUBIC if cell > 1 else cv2.INTER_NEAREST)
    out = big[:height, :width]
    return (out - out.mean()) / max(float(out.std()), 1e-6)


def _palette(rng: np.random.Generator, n: int, saturation: float = 0.45, natural: bool = False) -> np.ndarray:
    """``n`` RGB colours in [0, 1] around a random hue (mostly earth tones if ``natural``), with a
    few contrasting ones."""
    base_hue = rng.uniform(5, 35) if natural and rng.random() < 0.7 else rng.uniform(0, 180)
    contrast = rng.random(n) < 0.3
    contrast[0] = False  # the first colour (walls, ground) stays on the base hue
    hues = (base_hue + rng.normal(0, 12, n) + contrast * rng.uniform(40, 140, n)) % 180
    hsv = np.stack([hues, 255 * np.clip(rng.normal(saturation, 0.2, n), 0.05, 1.0),
                    255 * rng.uniform(0.25, 0.95, n)], axis=1).astype(np.uint8)[None]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0].astype(np.float32) / 255.0


def _col(c: np.ndarray, rng: np.random.Generator, jitter: float = 0.06) -> tuple[int, int, int]:
    c = np.clip(np.asarray(c) + rng.normal(0, jitter, 3), 0, 1) * 255
    return int(c[0]), int(c[1]), int(c[2])


def _draw_shapes(img: np.ndarray, rng: np.random.Generator, pal: np.ndarray, count: int,
                 min_size: float, max_size: float, power: float | None = None) -> None:
    """Draw ``count`` random shapes (edges, blobs, stripes, polygons, checkers) in place.

    Sizes are log-uniform in [min_size, max_size], or power-law distributed (density ~ size^-power)
    if ``power`` is given: with ``power = 3`` and enough shapes this is the "dead leaves" model,
    whose occlusions give image statistics close to natural images'.
    """
    h, w = img.shape[:2]
    u = rng.random(count)
    if power is None:
        sizes = np.exp(np.log(min_size) + u * (np.log(max_size) - np.log(min_size)))
    else:
        a, b = min_size ** (1 - power), max_size ** (1 - power)
        sizes = (a + u * (b - a)) ** (1 / (1 - power))
    for size in np.sort(sizes)[::-1]:  # large first, so that small shapes stay visible
        size = float(size)
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        colour = _col(pal[rng.integers(len(pal))], rng)
        kind = rng.integers(7)
        thick = -1 if rng.random() < 0.7 else int(max(1, size / 12))
        if kind == 0:  # rectangle
            a = (int(cx - size / 2), int(cy - size * rng.uniform(0.2, 0.8)))
            b = (int(cx + size / 2), int(cy + size * rng.uniform(0.2, 0.8)))
            cv2.rectangle(img, a, b, colour, thick, cv2.LINE_AA)
        elif kind == 1:  # ellipse / blob
            axes = (int(max(1, size / 2)), int(max(1, size / 2 * rng.uniform(0.3, 1.0))))
            cv2.ellipse(img, (int(cx), int(cy)), axes, rng.uniform(0, 180), 0, 360, colour, thick, cv2.LINE_AA)
        elif kind == 2:  # polygon
            n = int(rng.integers(3, 7))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            rad = size / 2 * rng.uniform(0.4, 1.0, n)
            pts = np.stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)], 1).astype(np.int32)
            cv2.fillPoly(img, [pts], colour, cv2.LINE_AA)
        elif kind == 3:  # line
            ang = rng.uniform(0, np.pi)
            d = np.array([np.cos(ang), np.sin(ang)]) * size
            cv2.line(img, (int(cx - d[0]), int(cy - d[1])), (int(cx + d[0]), int(cy + d[1])), colour,
                     int(rng.integers(1, max(2, int(size / 15) + 2))), cv2.LINE_AA)
        elif kind == 4:  # stripes (repeated pattern)
            n = int(rng.integers(3, 9))
            step = max(2.0, size / n)
            for k in range(n):
                x = int(cx - size / 2 + k * step)
                cv2.rectangle(img, (x, int(cy - size / 2)), (x + int(step / 2), int(cy + size / 2)), colour, -1)
        elif kind == 5:  # checker patch (repeated pattern)
            n = int(rng.integers(2, 6))
            step = max(2, int(size / n))
            other = _col(pal[rng.integers(len(pal))], rng)
            for i in range(n):
                for j in range(n):
                    cv2.rectangle(img, (int(cx) + i * step, int(cy) + j * step),
                                  (int(cx) + (i + 1) * step - 1, int(cy) + (j + 1) * step - 1),
                                  colour if (i + j) % 2 else other, -1)
        else:  # ring / dot cluster
            for _ in range(int(rng.integers(1, 6))):
                r = int(max(1, size / 6 * rng.uniform(0.3, 1.0)))
                c = (int(cx + rng.normal(0, size / 3)), int(cy + rng.normal(0, size / 3)))
                cv2.circle(img, c, r, colour, -1 if rng.random() < 0.6 else max(1, r // 3), cv2.LINE_AA)


def _windows(img: np.ndarray, rng: np.random.Generator, pal: np.ndarray, texel: float) -> None:
    """Facade pattern: floors of jittered windows with frames, a cornice per floor, shop signs."""
    h, w = img.shape[:2]
    floor_h = max(8, int(rng.uniform(2.8, 3.6) / texel))
    win_w, win_h = max(3, int(rng.uniform(0.8, 1.5) / texel)), max(4, int(rng.uniform(1.2, 1.9) / texel))
    spacing = max(win_w + 2, int(rng.uniform(2.2, 3.5) / texel))
    glass, frame, cornice = pal[rng.integers(len(pal))] * 0.35, pal[-1], pal[rng.integers(len(pal))]
    n_floors = h // floor_h
    for f in range(n_floors):
        top = h - (f + 1) * floor_h  # texture row 0 is the top of the facade
        cv2.rectangle(img, (0, top), (w, top + max(1, floor_h // 14)), _col(cornice, rng), -1)
        if f == 0 and rng.random() < 0.8:  # ground floor: shop fronts and signs
            x = int(rng.uniform(0, spacing))
            while x < w:
                sw = int(rng.uniform(1.5, 4.0) / texel)
                cv2.rectangle(img, (x, top + floor_h // 3), (x + sw, h), _col(glass, rng, 0.1), -1)
                cv2.rectangle(img, (x, top + floor_h // 8), (x + sw, top + floor_h // 3 - 1),
                              _col(pal[rng.integers(len(pal))], rng, 0.2), -1)
                _draw_shapes(img[top + floor_h // 8: top + floor_h // 3, x: x + sw], rng, pal,
                             int(rng.integers(2, 8)), 2, max(3, floor_h / 6))
                x += sw + int(rng.uniform(0.5, 3.0) / texel)
            continue
        x0 = int(rng.uniform(0.3, 1.0) * spacing)
        for x in range(x0, w - win_w, spacing):
            if rng.random() < 0.08:
                continue
            jx, jy = int(rng.normal(0, 0.6)), int(rng.normal(0, 0.6))
            y = top + (floor_h - win_h) // 2 + jy
            cv2.rectangle(img, (x + jx - 2, y - 2), (x + jx + win_w + 1, y + win_h + 1), _col(frame, rng), -1)
            cv2.rectangle(img, (x + jx, y), (x + jx + win_w, y + win_h), _col(glass, rng, 0.08), -1)
            if rng.random() < 0.6:  # mullions
                cv2.line(img, (x + jx + win_w // 2, y), (x + jx + win_w // 2, y + win_h), _col(frame, rng), 1)
                cv2.line(img, (x + jx, y + win_h // 3), (x + jx + win_w, y + win_h // 3), _col(frame, rng), 1)
            if rng.random() < 0.3:  # shutters / curtains
                cv2.rectangle(img, (x + jx, y), (x + jx + win_w, y + int(win_h * rng.uniform(0.2, 0.8))),
                              _col(pal[rng.integers(len(pal))], rng), -1)


def _paving(rng: np.random.Generator, h: int, w: int, pal: np.ndarray, texel: float,
            stone_w: tuple[float, float] = (0.3, 0.7), stone_h: tuple[float, float] = (0.2, 0.5),
            joint: float = 0.45, variation: tuple[float, float] = (0.75, 1.2)) -> np.ndarray:
    """Running-bond blocks (paving stones, ashlar walls) of ``stone_w`` x ``stone_h`` metres with
    per-block colour and brightness and dark joints (float RGB)."""
    sw, sh = max(4.0, rng.uniform(*stone_w) / texel), max(3.0, rng.uniform(*stone_h) / texel)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    row = np.floor(yy / sh)
    xs = xx + (row % 2) * sw * 0.5
    col = np.floor(xs / sw)
    stone_id = (row.astype(np.int64) * 7919 + col.astype(np.int64) * 104729) % 1009
    lut = rng.uniform(*variation, 1009).astype(np.float32)
    colours = pal[rng.integers(0, len(pal), 1009) * (rng.random(1009) < 0.15)]
    out = colours[stone_id] * lut[stone_id][..., None]
    joint_mask = ((yy % sh) < 1.0) | ((xs % sw) < 1.0)
    out[joint_mask] *= joint
    return out


def procedural_texture(rng: np.random.Generator | int | None, height: int, width: int,
                       style: str = "mixed", texel_size: float = 0.04) -> np.ndarray:
    """Generate a procedural RGB texture (uint8, (height, width, 3)).

    Layers: multi-scale noise (colour and luminance), a style pattern (``"facade"``: floors of
    windows, cornices, shop fronts; ``"ground"``: paving stones; ``"mixed"``: none), random shapes
    (edges, blobs, polygons, stripes, checkers) at log-uniform sizes, stains and per-texel grain.
    ``texel_size`` (metres per texel) sizes the architectural patterns.
    """
    rng = _rng(rng)
    pal = _palette(rng, 7, saturation={"facade": 0.3, "ground": 0.2}.get(style, 0.45), natural=style != "mixed")
    lum = multiscale_noise(rng, height, width, min_cell=2, max_cell=max(height, width) / 3)
    if style == "ground":
        base = _paving(rng, height, width, pal, texel_size)
    elif style == "facade":  # ashlar / plaster blocks
        base = _paving(rng, height, width, pal[:1], texel_size, (0.5, 1.2), (0.25, 0.5), rng.uniform(0.6, 0.85),
                       (0.85, 1.12))
    else:
        base = np.broadcast_to(pal[0], (height, width, 3)).copy()
    chroma = np.stack([smooth_noise(rng, height, width, max(height, width) / 6) for _ in range(3)], -1)
    base = base * (0.75 + 0.25 * np.tanh(lum))[..., None] + 0.025 * chroma
    img = (np.clip(base, 0, 1) * 255).astype(np.uint8)
    area = height * width
    if style == "facade":
        _windows(img, rng, pal, texel_size)
    if style == "mixed":  # dead leaves covering the canvas, then sparse details on top
        _draw_shapes(img, rng, pal, int(area / 60) + 8, min_size=3, max_size=max(6.0, min(height, width) / 3),
                     power=3.0)
        _draw_shapes(img, rng, pal, int(area / 3000) + 4, min_size=3, max_size=max(6.0, min(height, width) / 6))
    else:  # posters, signs, graffiti, stains: up to ~2 m
        max_size = max(6.0, min(min(height, width) / 4, 2.0 / texel_size))
        _draw_shapes(img, rng, pal, int(area / (2500 if style == "facade" else 6000)) + 8, min_size=3,
                     max_size=max_size, power=2.0)
    stains = np.clip(multiscale_noise(rng, height, width, min_cell=8, max_cell=max(height, width) / 5), 0, None)
    out = img.astype(np.float32) * (1 - 0.18 * np.tanh(stains))[..., None]
    out += rng.normal(0, 6, (height, width, 1)).astype(np.float32)  # per-texel grain
    return np.clip(out, 0, 255).astype(np.uint8)


def load_textures(folder: str | Path, max_size: int = 1024) -> list[np.ndarray]:
    """Read every image of ``folder`` (sorted, recursive) as an RGB texture, longest side <= ``max_size``."""
    textures = []
    for path in sorted(p for p in Path(folder).rglob("*") if p.suffix.lower() in IMAGE_EXTENSIONS):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            logger.warning("Skipping unreadable texture %s", path)
            continue
        s = max_size / max(image.shape[:2])
        if s < 1:
            image = cv2.resize(image, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        textures.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    if not textures:
        raise FileNotFoundError(f"No readable images in texture folder {folder}")
    return textures
