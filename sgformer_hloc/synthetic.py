"""Exact synthetic worlds and writers of the real dataset formats (HPatches, MegaDepth, Aachen, COLMAP).

A world is a set of textured rectangles (ground, facades, boxes). A pinhole camera sees each plane
through a homography, so a view is rendered *exactly*: every plane's texture is warped into the
view with ``cv2.warpPerspective`` (trilinear mip-mapping against aliasing) and a z-buffer keeps the
nearest plane per pixel, its depth computed analytically from the ray-plane intersection. Images,
depth maps, intrinsics and poses therefore agree to interpolation accuracy, which makes the renders
ground truth for matching, pose and localization tests.

Conventions (see :mod:`sgformer_hloc.geometry`): ``K`` in the COLMAP frame (pixel ``(c, r)`` centred
at ``(c + 0.5, r + 0.5)``), poses world-to-camera, world z axis up, image sizes ``(width, height)``.
Everything is deterministic given the seed.

Main entry points::

    world = town_square(seed=0)                           # ground + facades + boxes + street lamps
    view = render(world, camera, lighting)                # .image uint8 RGB, .depth float32, .plane_ids
    write_hpatches_dataset(root, num_illumination=2, num_viewpoint=2)
    write_megadepth_dataset(root, num_images=24)          # LoFTR layout + scene_info + test list
    write_megadepth_raw_scene(root, "9000", world, cams)  # images + depth h5 + COLMAP sparse model
    write_aachen_dataset(root, num_db=30, num_day=20, num_night=20)
    write_symmetric_object(root, num_views=24)              # SfM ring around a partly symmetric object
"""

from __future__ import annotations

import logging
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import h5py
import numpy as np

from . import datasets
from . import geometry as geo

logger = logging.getLogger(__name__)

_INDEX_TO_COLMAP = geo.pixel_shift_homography(0.5, 0.5)  # pixel index -> continuous (corner) frame
_COLMAP_TO_INDEX = geo.pixel_shift_homography(-0.5, -0.5)
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".bmp", ".tif", ".tiff")


def _rng(seed: int | np.random.Generator | None) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


# =============================================================================================
# Textures
# =============================================================================================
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


# =============================================================================================
# World, cameras, lighting
# =============================================================================================
@dataclass
class Plane:
    """A textured rectangle. Texel ``(a, b)`` (column, row) is centred at the world point
    ``origin + (a + 0.5) * axis_u + (b + 0.5) * axis_v``; the rectangle spans the whole texture."""

    origin: np.ndarray
    axis_u: np.ndarray  # world displacement of one texel along the texture columns
    axis_v: np.ndarray  # ... along the texture rows
    texture: np.ndarray  # (Ht, Wt, 3) uint8 RGB
    name: str = ""
    _pyramid: list | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_rectangle(cls, origin: Sequence[float], u_dir: Sequence[float], v_dir: Sequence[float],
                       width: float, height: float, texture: np.ndarray, name: str = "") -> "Plane":
        """Rectangle of ``width`` x ``height`` metres with corner ``origin``, spanned by ``u_dir`` (texture
        columns) and ``v_dir`` (texture rows, usually downwards)."""
        u = np.asarray(u_dir, np.float64) / np.linalg.norm(u_dir)
        v = np.asarray(v_dir, np.float64) / np.linalg.norm(v_dir)
        ht, wt = texture.shape[:2]
        return cls(np.asarray(origin, np.float64), u * width / wt, v * height / ht, texture, name)

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.axis_u, self.axis_v)
        return n / np.linalg.norm(n)

    @property
    def corners(self) -> np.ndarray:
        """(4, 3) world corners, in order (0,0), (W,0), (W,H), (0,H) of the texture."""
        ht, wt = self.texture.shape[:2]
        u, v = self.axis_u * wt, self.axis_v * ht
        return np.stack([self.origin, self.origin + u, self.origin + u + v, self.origin + v])

    def texel_to_world(self, ab: np.ndarray) -> np.ndarray:
        """Texel coordinates (N, 2) (pixel-centre-at-integer frame of the texture) -> world (N, 3)."""
        ab = np.asarray(ab, np.float64).reshape(-1, 2) + 0.5
        return self.origin + ab[:, :1] * self.axis_u + ab[:, 1:] * self.axis_v

    def pyramid(self) -> list[np.ndarray]:
        """Mip-map levels (``cv2.pyrDown``: level-l texel i is centred at level-0 texel ``2**l * i``)."""
        if self._pyramid is None:
            levels = [self.texture.astype(np.float32) / 255.0]
            while min(levels[-1].shape[:2]) >= 16:
                levels.append(cv2.pyrDown(levels[-1]))
            self._pyramid = levels
        return self._pyramid


@dataclass
class World:
    """Planes plus optional light sources (street lamps for night renders)."""

    planes: list[Plane]
    lamps: list[np.ndarray] = field(default_factory=list)
    name: str = "world"

    def add_box(self, center_xy: Sequence[float], size: Sequence[float], height: float, yaw_deg: float,
                textures: Sequence[np.ndarray], name: str = "box") -> None:
        """Add a box standing on the ground (4 sides + top) rotated by ``yaw_deg`` about z."""
        c, (sx, sy) = np.asarray(center_xy, np.float64), size
        a = np.deg2rad(yaw_deg)
        ex, ey = np.array([np.cos(a), np.sin(a), 0.0]), np.array([-np.sin(a), np.cos(a), 0.0])
        base = np.array([c[0], c[1], 0.0])
        foot = [base - ex * sx / 2 - ey * sy / 2, base + ex * sx / 2 - ey * sy / 2,
                base + ex * sx / 2 + ey * sy / 2, base - ex * sx / 2 + ey * sy / 2]
        up = np.array([0.0, 0.0, height])
        for i in range(4):
            p, q = foot[i], foot[(i + 1) % 4]
            self.planes.append(Plane.from_rectangle(p + up, q - p, -up, np.linalg.norm(q - p), height,
                                                    textures[i % len(textures)], f"{name}_side{i}"))
        self.planes.append(Plane.from_rectangle(foot[0] + up, ex, ey, sx, sy, textures[4 % len(textures)],
                                                f"{name}_top"))


@dataclass
class Camera:
    """Pinhole camera: intrinsics ``K`` (COLMAP frame), world-to-camera pose, image size."""

    K: np.ndarray
    T_w2c: np.ndarray
    width: int
    height: int
    name: str = ""

    @property
    def center(self) -> np.ndarray:
        return geo.camera_center(self.T_w2c)

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height

    def project(self, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> hloc-frame pixels (N, 2) and depths (N,)."""
        uv, z = geo.project(geo.transform_points(self.T_w2c, points_world), self.K)
        return uv - geo.HLOC_TO_COLMAP, z

    def unproject(self, kpts_hloc: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """hloc-frame pixels (N, 2) with z-depths (N,) -> world points (N, 3)."""
        pts = geo.unproject(np.asarray(kpts_hloc) + geo.HLOC_TO_COLMAP, depth, self.K)
        return geo.transform_points(geo.invert_pose(self.T_w2c), pts)

    def scaled(self, s: float) -> "Camera":
        """The same camera with an image ``s`` times larger (exact in the COLMAP frame)."""
        return Camera(geo.scale_intrinsics(self.K, s), self.T_w2c, int(round(self.width * s)),
                      int(round(self.height * s)), self.name)

    @classmethod
    def looking_at(cls, center: Sequence[float], target: Sequence[float], width: int, height: int,
                   fov_deg: float = 60.0, roll_deg: float = 0.0, name: str = "") -> "Camera":
        """Camera at ``center`` looking at ``target`` with a horizontal field of view ``fov_deg``."""
        f = geo.focal_from_fov(width, fov_deg)
        T = geo.look_at(center, target)
        if roll_deg:
            T = geo.pose_matrix(geo.rotation_about_axis([0, 0, 1], roll_deg), np.zeros(3)) @ T
        return cls(geo.intrinsics_matrix(f, f, width / 2, height / 2), T, width, height, name)


@dataclass
class Lighting:
    """Scene lighting (ambient, sun, lamps; per-pixel diffuse shading) and camera response.

    Image formation: ``rgb = texture * shade``, then ``* brightness * colour_gain`` (and an optional
    smooth spatial gain field), ``** gamma`` (> 1 darkens), Gaussian blur, additive sensor noise.
    """

    ambient: float = 1.0
    sun_direction: np.ndarray | None = None  # world vector towards the sun
    sun_strength: float = 0.0
    sun_colour: tuple[float, float, float] = (1.0, 0.97, 0.9)
    lamps: list[np.ndarray] = field(default_factory=list)
    lamp_strength: float = 0.0
    lamp_radius: float = 4.0
    lamp_colour: tuple[float, float, float] = (1.0, 0.78, 0.5)
    sky_colour: tuple[float, float, float] = (0.62, 0.72, 0.85)
    gamma: float = 1.0
    brightness: float = 1.0
    colour_gain: tuple[float, float, float] = (1.0, 1.0, 1.0)
    spatial_gain: float = 0.0
    noise_std: float = 0.0  # in 0..255 units
    blur_sigma: float = 0.0
    seed: int = 0

    @classmethod
    def neutral(cls) -> "Lighting":
        return cls()

    @classmethod
    def day(cls, rng: np.random.Generator | int | None = None, variation: float = 1.0) -> "Lighting":
        """Daylight: sun at a random azimuth/elevation, mild exposure and colour changes."""
        rng = _rng(rng)
        az, el = rng.uniform(0, 2 * np.pi), np.deg2rad(rng.uniform(20, 60))
        return cls(ambient=rng.uniform(0.6, 0.75), sun_strength=rng.uniform(0.3, 0.5),
                   sun_direction=np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)]),
                   gamma=float(np.exp(rng.normal(0, 0.12 * variation))),
                   brightness=float(np.exp(rng.normal(0, 0.1 * variation))),
                   colour_gain=tuple(np.exp(rng.normal(0, 0.04 * variation, 3))),
                   noise_std=rng.uniform(0.5, 2.0), blur_sigma=rng.uniform(0, 0.4) * variation,
                   seed=int(rng.integers(2**31)))

    @classmethod
    def night(cls, rng: np.random.Generator | int | None = None, lamps: Sequence[np.ndarray] = ()) -> "Lighting":
        """Night: weak ambient light, orange street lamps, strong darkening gamma, colour shift, sensor
        noise and slight blur."""
        rng = _rng(rng)
        return cls(ambient=rng.uniform(0.1, 0.18), lamps=list(lamps), lamp_strength=rng.uniform(1.0, 1.5),
                   lamp_radius=rng.uniform(3.5, 5.0), sky_colour=(0.03, 0.04, 0.08),
                   gamma=rng.uniform(1.6, 2.1), brightness=rng.uniform(0.8, 1.0),
                   colour_gain=(1.0, rng.uniform(0.78, 0.9), rng.uniform(0.5, 0.65)),
                   noise_std=rng.uniform(3.0, 7.0), blur_sigma=rng.uniform(0.4, 1.0),
                   seed=int(rng.integers(2**31)))

    @classmethod
    def illumination_change(cls, rng: np.random.Generator | int | None = None, strength: float = 1.0) -> "Lighting":
        """Photometric change of a fixed view (HPatches ``i_`` style): exposure, gamma, colour cast,
        a smooth spatial gain field (local light), noise, blur."""
        rng = _rng(rng)
        return cls(gamma=float(np.exp(rng.normal(0, 0.35 * strength))),
                   brightness=float(np.exp(rng.uniform(-0.9, 0.4) * strength)),
                   colour_gain=tuple(np.exp(rng.normal(0, 0.15 * strength, 3))),
                   spatial_gain=rng.uniform(0.1, 0.5) * strength, noise_std=rng.uniform(1, 4),
                   blur_sigma=rng.uniform(0, 0.8), seed=int(rng.integers(2**31)))


def apply_photometric(image: np.ndarray | None, lighting: Lighting, linear: np.ndarray | None = None) -> np.ndarray:
    """Camera response of :class:`Lighting` (gain, spatial gain, gamma, blur, noise) -> uint8.

    Pass a uint8 ``image`` or a float ``linear`` image in [0, 1] (already shaded).
    """
    img = linear if linear is not None else image.astype(np.float32) / 255.0
    rng = np.random.default_rng(lighting.seed)
    img = img * (lighting.brightness * np.asarray(lighting.colour_gain, np.float32))
    h, w = img.shape[:2]
    if lighting.spatial_gain > 0:
        field_ = multiscale_noise(rng, h, w, min_cell=max(h, w) / 8, max_cell=max(h, w) / 1.5)
        img = img * np.exp(lighting.spatial_gain * np.tanh(field_))[..., None]
    img = np.clip(img, 0, 1) ** lighting.gamma
    if lighting.blur_sigma > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), lighting.blur_sigma)
    img = img * 255.0
    if lighting.noise_std > 0:
        img = img + rng.normal(0, lighting.noise_std, img.shape).astype(np.float32)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


# =============================================================================================
# Rendering
# =============================================================================================
@dataclass
class Render:
    image: np.ndarray  # (H, W, 3) uint8 RGB
    depth: np.ndarray  # (H, W) float32 camera z, 0 where no surface
    plane_ids: np.ndarray  # (H, W) int32 index into world.planes, -1 = background


def _clip_near(points_cam: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (N, 3) against the plane z = near."""
    out = []
    for i in range(len(points_cam)):
        a, b = points_cam[i], points_cam[(i + 1) % len(points_cam)]
        if a[2] >= near:
            out.append(a)
        if (a[2] >= near) != (b[2] >= near):
            out.append(a + (near - a[2]) / (b[2] - a[2]) * (b - a))
    return np.array(out).reshape(-1, 3)


def _plane_to_camera(plane: Plane, K: np.ndarray, T_w2c: np.ndarray) -> np.ndarray:
    """Homography G: image pixel index -> level-0 texel index of the plane (the inverse of the
    texture-to-image homography ``K [R u | R v | R o + t]`` conjugated by the half-pixel shifts)."""
    R, t = T_w2c[:3, :3], T_w2c[:3, 3]
    M = np.stack([R @ plane.axis_u, R @ plane.axis_v, R @ plane.origin + t], axis=1)
    H_tex_to_img = _COLMAP_TO_INDEX @ K @ M @ _INDEX_TO_COLMAP
    return np.linalg.inv(H_tex_to_img)


def _rasterize(world: World, K: np.ndarray, T_w2c: np.ndarray, width: int, height: int,
               with_colour: bool, near: float = 0.05) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """Z-buffer the planes of ``world``: colour (float RGB, optional), depth (inf = none), plane ids."""
    zbuf = np.full((height, width), np.inf, np.float64)
    ids = np.full((height, width), -1, np.int32)
    colour = np.zeros((height, width, 3), np.float32) if with_colour else None
    for index, plane in enumerate(world.planes):
        corners = _clip_near(geo.transform_points(T_w2c, plane.corners), near)
        if len(corners) < 3:
            continue
        uv = geo.project(corners, K)[0] - 0.5
        x0, y0 = max(0, int(np.floor(uv[:, 0].min())) - 1), max(0, int(np.floor(uv[:, 1].min())) - 1)
        x1, y1 = min(width, int(np.ceil(uv[:, 0].max())) + 2), min(height, int(np.ceil(uv[:, 1].max())) + 2)
        if x0 >= x1 or y0 >= y1:
            continue
        G = _plane_to_camera(plane, K, T_w2c)
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float64)
        g = G[:, 0, None, None] * xs + G[:, 1, None, None] * ys + G[:, 2, None, None]
        ht, wt = plane.texture.shape[:2]
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = g[0] / g[2], g[1] / g[2]  # texel index coordinates
            z = _depth_of_plane(plane, K, T_w2c, xs, ys)
        valid = (z > near) & (a >= -0.5) & (a < wt - 0.5) & (b >= -0.5) & (b < ht - 0.5)
        closer = valid & (z < zbuf[y0:y1, x0:x1])
        if not closer.any():
            continue
        zbuf[y0:y1, x0:x1][closer] = z[closer]
        ids[y0:y1, x0:x1][closer] = index
        if with_colour:
            colour[y0:y1, x0:x1][closer] = _sample_mipmapped(
                plane.pyramid(), G @ geo.pixel_shift_homography(x0, y0), (x1 - x0, y1 - y0), closer)
    return colour, zbuf, ids


def _depth_of_plane(plane: Plane, K: np.ndarray, T_w2c: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Camera z of the ray-plane intersection for pixel indices (xs, ys): ``z = (n . p) / (n . K^-1 x)``."""
    R, t = T_w2c[:3, :3], T_w2c[:3, 3]
    n_c = R @ plane.normal
    d = n_c @ (R @ plane.origin + t)
    Kinv = np.linalg.inv(K)
    ray_dot = (n_c @ Kinv[:, 0]) * (xs + 0.5) + (n_c @ Kinv[:, 1]) * (ys + 0.5) + n_c @ Kinv[:, 2]
    return d / ray_dot


def _sample_mipmapped(pyramid: list[np.ndarray], G: np.ndarray, size: tuple[int, int], mask: np.ndarray,
                      border: int = cv2.BORDER_REPLICATE) -> np.ndarray:
    """Trilinear (mip-mapped) lookup of a texture through the homography G (destination pixel ->
    level-0 texel, pixel-centre-at-integer frames) at the pixels of ``mask`` (H, W) -> (M, 3).

    The mip level is log2 of the footprint, texels per pixel = sqrt(|det J|) with
    ``|det J| = |det G| / g3^3`` for the projective map ``p -> G p``.
    """
    ys, xs = np.nonzero(mask)
    g3 = G[2, 0] * xs + G[2, 1] * ys + G[2, 2]
    footprint = np.sqrt(np.abs(np.linalg.det(G)) / np.abs(g3) ** 3)
    level = np.clip(np.log2(np.maximum(footprint, 1.0)), 0, len(pyramid) - 1)
    lo = np.floor(level).astype(np.int64)
    frac = (level - lo).astype(np.float32)[:, None]
    out = np.zeros((int(mask.sum()), 3), np.float32)
    for lv in range(int(lo.min()), min(int(lo.max()) + 2, len(pyramid))):
        weight = np.where(lo == lv, 1 - frac[:, 0], 0) + np.where(lo + 1 == lv, frac[:, 0], 0)
        if not weight.any():
            continue
        G_l = np.diag([0.5**lv, 0.5**lv, 1.0]) @ G
        warped = cv2.warpPerspective(pyramid[lv], G_l, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                     borderMode=border)
        out += warped[mask] * weight[:, None].astype(np.float32)
    return out


def _shade(world: World, camera: Camera, depth: np.ndarray, ids: np.ndarray, lighting: Lighting) -> np.ndarray:
    """Per-pixel RGB irradiance (H, W, 3) from ambient, sun and lamps (Lambertian, on the side of
    each plane that faces the camera)."""
    h, w = depth.shape
    shade = np.full((h, w, 3), lighting.ambient, np.float32)
    fg = ids >= 0
    if not fg.any():
        return shade
    normals = np.stack([p.normal for p in world.planes])
    origins = np.stack([p.origin for p in world.planes])
    normals *= np.where(np.sum(normals * (camera.center - origins), 1, keepdims=True) < 0, -1.0, 1.0)
    per_plane = np.full((len(normals), 3), lighting.ambient, np.float32)
    if lighting.sun_strength > 0 and lighting.sun_direction is not None:
        sun = np.asarray(lighting.sun_direction, np.float64)
        cos = np.clip(normals @ (sun / np.linalg.norm(sun)), 0, None)
        per_plane += ((lighting.sun_strength * cos)[:, None] * np.asarray(lighting.sun_colour)).astype(np.float32)
    shade[fg] = per_plane[ids[fg]]
    if lighting.lamps and lighting.lamp_strength > 0:
        ys, xs = np.nonzero(fg)
        pts = camera.unproject(np.stack([xs, ys], 1).astype(np.float64), depth[ys, xs]).astype(np.float32)
        n = normals.astype(np.float32)[ids[ys, xs]]
        acc = np.zeros(len(pts), np.float32)
        inv_r2 = np.float32(1.0 / lighting.lamp_radius**2)
        for lamp in lighting.lamps:
            d = np.asarray(lamp, np.float32) - pts
            dist2 = np.einsum("ij,ij->i", d, d)
            cos = np.clip(np.einsum("ij,ij->i", n, d) / np.sqrt(dist2 + 1e-12), 0, None)
            acc += (0.25 + 0.75 * cos) / (1 + dist2 * inv_r2)
        shade[ys, xs] += (lighting.lamp_strength * acc)[:, None] * np.asarray(lighting.lamp_colour, np.float32)
    return shade


def render(world: World, camera: Camera, lighting: Lighting | None = None, supersample: int = 2,
           near: float = 0.05) -> Render:
    """Render ``world`` seen by ``camera``.

    Args:
        world: the planes (and lamps) to draw.
        camera: intrinsics (COLMAP frame), world-to-camera pose and image size.
        lighting: shading and camera response; ``None`` = neutral (texture colours, no noise).
        supersample: colour is rendered at this factor and area-downsampled (anti-aliased edges).
            Exact: in the COLMAP frame, the mean of an s x s block of sub-pixel centres is the pixel
            centre. Depth and plane ids are computed at the output resolution (no mixing).
        near: near clipping distance (metres).

    Returns:
        :class:`Render` with the uint8 RGB image, the float32 depth (camera z, 0 = background) and
        the plane index of every pixel.
    """
    lighting = lighting or Lighting.neutral()
    w, h = camera.width, camera.height
    if supersample > 1:
        big = camera.scaled(supersample)
        colour, _, big_ids = _rasterize(world, big.K, big.T_w2c, big.width, big.height, True, near)
        colour[big_ids < 0] = _sky(big.height, big.width, lighting)[big_ids < 0]
        colour = cv2.resize(colour, (w, h), interpolation=cv2.INTER_AREA)
        _, zbuf, ids = _rasterize(world, camera.K, camera.T_w2c, w, h, False, near)
    else:
        colour, zbuf, ids = _rasterize(world, camera.K, camera.T_w2c, w, h, True, near)
        colour[ids < 0] = _sky(h, w, lighting)[ids < 0]
    depth = np.where(np.isfinite(zbuf), zbuf, 0.0).astype(np.float32)
    shade = _shade(world, camera, depth, ids, lighting)
    colour = np.where((ids >= 0)[..., None], colour * shade, colour)
    return Render(apply_photometric(None, lighting, linear=colour), depth, ids)


def _sky(h: int, w: int, lighting: Lighting) -> np.ndarray:
    rows = np.linspace(1.1, 0.8, h, dtype=np.float32)[:, None, None]
    return np.broadcast_to(rows * np.asarray(lighting.sky_colour, np.float32), (h, w, 3))


# =============================================================================================
# Worlds and camera layouts
# =============================================================================================
def _texture_for(rng: np.random.Generator, width_m: float, height_m: float, style: str, texel: float,
                 textures: Sequence[np.ndarray] | None, max_size: int) -> np.ndarray:
    if textures:
        return textures[int(rng.integers(len(textures)))]
    wt = int(np.clip(round(width_m / texel), 8, max_size))
    ht = int(np.clip(round(height_m / texel), 8, max_size))
    return procedural_texture(rng, ht, wt, style, texel_size=min(width_m / wt, height_m / ht))


def town_square(seed: int = 0, half_size: float = 20.0, num_boxes: int = 5, texel_size: float = 0.04,
                textures: Sequence[np.ndarray] | None = None, max_texture_size: int = 2048) -> World:
    """A town square: paved ground, four sides of facade segments (varied heights and setbacks,
    joined by short side walls), a few boxes (kiosks, planters), street lamps along the facades.

    The square spans ``[-half_size, half_size]^2`` (metres), z up. ``textures`` (e.g. from
    :func:`load_textures`) replace the procedural ones. ``texel_size`` (metres) sets the texture
    resolution (capped at ``max_texture_size``); larger is faster.
    """
    rng = np.random.default_rng(seed)
    D = half_size
    planes: list[Plane] = []
    margin = 6.0
    g = 2 * (D + margin)
    planes.append(Plane.from_rectangle([-D - margin, D + margin, 0], [1, 0, 0], [0, -1, 0], g, g,
                                       _texture_for(rng, g, g, "ground", texel_size, textures, max_texture_size),
                                       "ground"))
    lamps = []
    up = np.array([0.0, 0.0, 1.0])
    for side in range(4):
        ang = side * np.pi / 2
        inward = -np.array([np.cos(ang), np.sin(ang), 0.0])  # facade normal pointing into the square
        along = np.cross(up, inward)  # texture columns run left-to-right for a viewer facing the facade
        n_seg = int(rng.integers(2, 5))
        cuts = np.sort(rng.uniform(-D + 4, D - 4, n_seg - 1))
        bounds = np.concatenate([[-D - 3], cuts, [D + 3]])
        prev = None
        for k in range(n_seg):
            setback = rng.uniform(-1.5, 1.5)
            height = rng.uniform(8.0, 16.0)
            a, b = bounds[k], bounds[k + 1]
            foot = -inward * (D + setback) + along * a
            tex = _texture_for(rng, b - a, height, "facade", texel_size, textures, max_texture_size)
            planes.append(Plane.from_rectangle(foot + up * height, along, -up, b - a, height, tex,
                                               f"facade{side}_{k}"))
            if prev is not None and abs(prev[0] - setback) > 0.05:  # side wall of the forward segment
                front_set, front_h = (setback, height) if setback < prev[0] else prev
                depth = abs(prev[0] - setback)
                p = -inward * (D + front_set) + along * a
                tex = _texture_for(rng, depth, front_h, "facade", texel_size, textures, max_texture_size)
                planes.append(Plane.from_rectangle(p + up * front_h, -inward, -up, depth, front_h, tex,
                                                   f"facade{side}_{k}_join"))
            prev = (setback, height)
            for x in np.arange(a + 3, b - 1, rng.uniform(7, 10)):
                lamps.append(-inward * (D + setback - 0.6) + along * x + up * 4.0)
    world = World(planes, lamps, name=f"town_square_{seed}")
    centres: list[np.ndarray] = []
    for i in range(num_boxes):
        for _ in range(100):
            r, phi = rng.uniform(0.5 * D + 2, 0.8 * D), rng.uniform(0, 2 * np.pi)
            centre = np.array([r * np.cos(phi), r * np.sin(phi)])
            if all(np.linalg.norm(centre - c) > 5 for c in centres):
                break
        centres.append(centre)
        sx, sy, hz = rng.uniform(1.0, 3.0), rng.uniform(1.0, 3.0), rng.uniform(1.0, 3.5)
        texs = [_texture_for(rng, max(sx, sy), hz, "mixed", texel_size, textures, max_texture_size)
                for _ in range(5)]
        world.add_box(centre, (sx, sy), hz, rng.uniform(0, 90), texs, f"box{i}")
    return world


def _rotate_yaw_pitch(T_w2c: np.ndarray, yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """Turn a camera about the world up axis (through its centre), then tilt it about its x axis."""
    C = geo.camera_center(T_w2c)
    R = T_w2c[:3, :3] @ geo.rotation_about_axis([0, 0, 1], yaw_deg).T
    R = geo.rotation_about_axis([1, 0, 0], pitch_deg) @ R
    return geo.pose_matrix(R, -R @ C)


def ring_cameras(rng: np.random.Generator, num: int, radius: float, image_size: tuple[int, int],
                 fov_range: tuple[float, float] = (50.0, 65.0), height_range: tuple[float, float] = (1.4, 1.9),
                 prefix: str = "", arc_deg: float = 360.0) -> list[Camera]:
    """Cameras on a ring (or an arc of ``arc_deg`` degrees) around the origin, evenly spread, looking
    outwards (at the facades) and slightly up."""
    w, h = image_size
    cams = []
    arc = np.deg2rad(arc_deg)
    for i in range(num):
        phi = arc * (i + 0.5) / num + rng.normal(0, 0.15 * arc / num)
        r = radius * rng.uniform(0.9, 1.1)
        C = np.array([r * np.cos(phi), r * np.sin(phi), rng.uniform(*height_range)])
        heading = phi + np.deg2rad(rng.normal(0, 4))
        target = C + np.array([np.cos(heading), np.sin(heading), np.tan(np.deg2rad(rng.uniform(2, 9)))])
        cams.append(Camera.looking_at(C, target, w, h, rng.uniform(*fov_range), rng.normal(0, 1.0),
                                      name=f"{prefix}{i:04d}"))
    return cams


def query_cameras_near(rng: np.random.Generator, db: Sequence[Camera], num: int, image_size: tuple[int, int],
                       angle_range: tuple[float, float] = (10.0, 30.0), fov: float = 58.0,
                       prefix: str = "") -> list[Camera]:
    """Queries near db views: each starts at a db camera (its *nearest* db view by camera centre),
    steps 0.3-1.5 m forwards/backwards and turns so that its rotation to that db view lies in
    ``angle_range`` degrees (checked exactly)."""
    w, h = image_size
    centres = np.stack([c.center for c in db])
    out = []
    while len(out) < num:
        anchor = db[int(rng.integers(len(db)))]
        fwd = anchor.T_w2c[2, :3] * np.array([1, 1, 0])
        fwd /= np.linalg.norm(fwd)
        side = np.cross([0, 0, 1], fwd)
        C = anchor.center + fwd * rng.uniform(0.3, 1.5) * rng.choice([-1, 1]) \
            + side * rng.uniform(-0.15, 0.15) + np.array([0, 0, rng.uniform(-0.15, 0.15)])
        nearest = db[int(np.argmin(np.linalg.norm(centres - C, axis=1)))]
        yaw = rng.uniform(angle_range[0] + 0.5, angle_range[1] - 3.0) * rng.choice([-1, 1])
        T = _rotate_yaw_pitch(nearest.T_w2c, yaw, rng.normal(0, 2.0))
        T = geo.pose_matrix(T[:3, :3], -T[:3, :3] @ C)
        angle = geo.rotation_error(T[:3, :3], nearest.T_w2c[:3, :3])
        if not angle_range[0] <= angle <= angle_range[1]:
            continue
        f = geo.focal_from_fov(w, fov)
        out.append(Camera(geo.intrinsics_matrix(f, f, w / 2, h / 2), T, w, h, f"{prefix}{len(out):04d}"))
    return out


def scattered_cameras(rng: np.random.Generator, world: World, num: int, image_size: tuple[int, int],
                      half_size: float = 20.0, num_clusters: int = 4, portrait_fraction: float = 0.15,
                      prefix: str = "") -> list[Camera]:
    """MegaDepth-like cameras: tourists inside the square photographing a few points of interest on
    the facades (clusters give a spread of overlaps), varied focal lengths, heights, rolls and
    orientations (some portrait)."""
    D = half_size
    facades = [p for p in world.planes if p.name.startswith("facade") and "join" not in p.name]
    pois = []
    for _ in range(num_clusters):
        p = facades[int(rng.integers(len(facades)))]
        pois.append(p.texel_to_world([[rng.uniform(0.2, 0.8) * p.texture.shape[1],
                                       rng.uniform(0.3, 0.8) * p.texture.shape[0]]])[0])
    cams = []
    for i in range(num):
        poi = pois[int(rng.integers(len(pois)))]
        for _ in range(100):
            C = np.array([*rng.uniform(-0.45 * D, 0.45 * D, 2), rng.uniform(1.4, 2.2)])
            if rng.random() < 0.15:
                C[2] = rng.uniform(3.0, 6.0)  # from stairs / a window
            if np.linalg.norm(C[:2] - poi[:2]) > 6.0:
                break
        target = poi + rng.normal(0, 2.0, 3) * np.array([1, 1, 0.5])
        w, h = image_size if rng.random() >= portrait_fraction else image_size[::-1]
        cams.append(Camera.looking_at(C, target, w, h, rng.uniform(40, 70), rng.normal(0, 2.0),
                                      name=f"{prefix}{i:05d}"))
    return cams


# =============================================================================================
# Covisibility
# =============================================================================================
def covisibility(cam0: Camera, depth0: np.ndarray, cam1: Camera, depth1: np.ndarray, stride: int = 4,
                 tolerance: float = 0.05) -> tuple[float, np.ndarray]:
    """Fraction of the surface seen by view 0 (depth > 0, sampled every ``stride`` px) that view 1
    sees too (inside the image, depth-consistent within ``tolerance`` relative), and the "central
    match" (x0, y0, x1, y1) of that shared region (hloc frame; zeros if none)."""
    ys, xs = np.mgrid[stride // 2:cam0.height:stride, stride // 2:cam0.width:stride]
    kpts0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    kpts0 = kpts0[depth0[kpts0[:, 1].astype(int), kpts0[:, 0].astype(int)] > 0]
    if len(kpts0) == 0:
        return 0.0, np.zeros(4)
    T = geo.relative_pose(cam0.T_w2c, cam1.T_w2c)
    kpts1, valid = geo.warp_points_depth(kpts0, depth0, cam0.K, cam1.K, T, depth1, consistency=tolerance)
    if not valid.any():
        return 0.0, np.zeros(4)
    k0, k1 = kpts0[valid], kpts1[valid]
    c = int(np.argmin(np.linalg.norm(k0 - np.median(k0, 0), axis=1)))
    return float(valid.mean()), np.concatenate([k0[c], k1[c]])


def overlap_matrix(cameras: Sequence[Camera], depths: Sequence[np.ndarray], stride: int = 4
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise overlap ``min(covis(i->j), covis(j->i))`` (n, n) and central matches (n, n, 4)."""
    n = len(cameras)
    frac, central = np.zeros((n, n)), np.zeros((n, n, 4))
    for i in range(n):
        for j in range(n):
            if i != j:
                frac[i, j], central[i, j] = covisibility(cameras[i], depths[i], cameras[j], depths[j], stride)
    return np.minimum(frac, frac.T), central


# =============================================================================================
# Image / depth writers
# =============================================================================================
def write_image(path: str | Path, image: np.ndarray, quality: int = 95) -> None:
    """Write an RGB (or gray) uint8 image; JPEG quality ``quality``; creates parent folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_JPEG_QUALITY, quality]):
        raise OSError(f"Could not write {path}")


def write_depth_h5(path: str | Path, depth: np.ndarray) -> None:
    """MegaDepth depth file: h5 dataset ``depth`` (float32, 0 = invalid)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        f.create_dataset("depth", data=np.asarray(depth, np.float32))


# =============================================================================================
# HPatches
# =============================================================================================
def random_homography(rng: np.random.Generator, width: int, height: int, difficulty: float) -> np.ndarray:
    """A viewpoint-like homography of an image of ``(width, height)`` (hloc frame), harder with
    ``difficulty`` in [0, 1]: rotation up to 30 deg, scale up to x/÷ 1.7, perspective corner shifts
    up to 18 % of the size, a small translation. Keeps most of the image in view."""
    c = np.array([(width - 1) / 2, (height - 1) / 2])
    corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], np.float64)
    for _ in range(100):
        ang = np.deg2rad(rng.uniform(-30, 30) * difficulty)
        s = np.exp(rng.uniform(-1, 1) * np.log(1.7) * difficulty)
        Rs = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        dst = (corners - c) @ Rs.T + c
        dst += rng.uniform(-1, 1, (4, 2)) * 0.18 * difficulty * min(width, height)
        dst += rng.uniform(-1, 1, 2) * 0.08 * difficulty * np.array([width, height])
        H = cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32)).astype(np.float64)
        # keep it orientation-preserving, convex, and with >= 45 % of image k covered by image 1
        if cv2.isContourConvex(dst.astype(np.float32)) and np.linalg.det(H[:2, :2]) > 0:
            back = geo.warp_points_homography(np.array([[x, y] for x in np.linspace(0, width - 1, 9)
                                                        for y in np.linspace(0, height - 1, 9)]), np.linalg.inv(H))
            inside = (back[:, 0] >= 0) & (back[:, 0] <= width - 1) & (back[:, 1] >= 0) & (back[:, 1] <= height - 1)
            if inside.mean() >= 0.45:
                return H / H[2, 2]
    raise RuntimeError("Could not sample a valid homography")


def _warp_source(source_pyramid: list[np.ndarray], P: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Sample a source image through P (output pixel -> source pixel), mip-mapped, reflected border."""
    w, h = size
    mask = np.ones((h, w), bool)
    return _sample_mipmapped(source_pyramid, P, size, mask, cv2.BORDER_REFLECT_101).reshape(h, w, 3)


def write_hpatches_sequence(folder: str | Path, kind: str, rng: np.random.Generator | int | None = 0,
                            image_size: tuple[int, int] = (320, 240), source: np.ndarray | None = None,
                            num_images: int = 6, viewpoint_noise: float = 1.0) -> Path:
    """Write one HPatches sequence: ``1.ppm .. 6.ppm`` and ``H_1_2 .. H_1_6``.

    Args:
        folder: the sequence folder (its name should start with ``i_`` or ``v_``).
        kind: ``"i"`` (illumination: same view, ``H = I``, lighting changes) or ``"v"`` (viewpoint:
            random homographies of increasing difficulty, mild sensor noise only).
        source: an RGB image to use as the scene (it is resampled; at least ``image_size`` is best);
            default: a procedural texture.
        image_size: (width, height) of every image.

    ``H_1_k`` (plain text, ``np.loadtxt``) maps image-1 pixels to image-k pixels in the pixel-centre-
    at-integer frame of ``cv2.warpPerspective``: ``warpPerspective(img1, H_1_k, size)`` reproduces
    image k wherever image 1 sees the scene (up to interpolation and the photometric changes).
    """
    if kind not in ("i", "v"):
        raise ValueError(f"kind must be 'i' or 'v', got {kind!r}")
    rng = _rng(rng)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    w, h = image_size
    if source is None:
        source = procedural_texture(rng, 2 * h, 2 * w, "mixed")
    pyramid = [source.astype(np.float32) / 255.0]
    while min(pyramid[-1].shape[:2]) >= 16:
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    sh, sw = source.shape[:2]
    # image 1 = the centre of the source, which it covers whole ("i") or half of ("v", leaving margins
    # for the other views); sigma = source pixels per image pixel (mip-mapped if > 1)
    sigma = min(sw / w, sh / h) * (0.5 if kind == "v" else 1.0)
    P1 = geo.pixel_shift_homography((sw - 1) / 2, (sh - 1) / 2) @ np.diag([sigma, sigma, 1.0]) \
        @ geo.pixel_shift_homography(-(w - 1) / 2, -(h - 1) / 2)
    base = _warp_source(pyramid, P1, (w, h))
    noise = Lighting(noise_std=viewpoint_noise, seed=int(rng.integers(2**31)))
    cv2.imwrite(str(folder / "1.ppm"), cv2.cvtColor(apply_photometric(None, noise, linear=base), cv2.COLOR_RGB2BGR))
    for k in range(2, num_images + 1):
        if kind == "i":
            H = np.eye(3)
            light = Lighting.illumination_change(rng, strength=0.5 + 0.5 * (k - 1) / (num_images - 1))
            image = apply_photometric(None, light, linear=base)
        else:
            H = random_homography(rng, w, h, difficulty=(k - 1) / (num_images - 1))
            noise = Lighting(noise_std=viewpoint_noise, seed=int(rng.integers(2**31)))
            image = apply_photometric(None, noise, linear=_warp_source(pyramid, P1 @ np.linalg.inv(H), (w, h)))
        cv2.imwrite(str(folder / f"{k}.ppm"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        np.savetxt(folder / f"H_1_{k}", H, fmt="%.12g")
    return folder


def write_hpatches_dataset(root: str | Path, num_illumination: int = 2, num_viewpoint: int = 2,
                           image_size: tuple[int, int] = (320, 240), seed: int = 0,
                           textures: Sequence[np.ndarray] | None = None) -> list[Path]:
    """Write ``i_synthNNN`` and ``v_synthNNN`` sequences under ``root`` (HPatches-sequences-release layout).

    ``textures`` (e.g. :func:`load_textures` of a photo folder) are used as scenes in turn instead
    of procedural textures. Returns the sequence folders.
    """
    rng = np.random.default_rng(seed)
    folders = []
    for kind, count in (("i", num_illumination), ("v", num_viewpoint)):
        for n in range(count):
            src = textures[(len(folders)) % len(textures)] if textures else None
            folders.append(write_hpatches_sequence(Path(root) / f"{kind}_synth{n:03d}", kind,
                                                   np.random.default_rng(rng.integers(2**63)), image_size, src))
    logger.info("Wrote %d HPatches-format sequences to %s", len(folders), root)
    return folders


def read_hpatches_sequence(folder: str | Path) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Read an HPatches sequence: RGB images ``[1.ppm, ...]`` and ``[I, H_1_2, ...]``."""
    folder = Path(folder)
    images, Hs = [], [np.eye(3)]
    for k in range(1, 100):
        path = folder / f"{k}.ppm"
        if not path.exists():
            break
        images.append(cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))
        if k > 1:
            Hs.append(np.loadtxt(folder / f"H_1_{k}"))
    return images, Hs


# =============================================================================================
# COLMAP models from renders
# =============================================================================================
def build_reconstruction(cameras: Sequence[Camera], names: Sequence[str], depths: Sequence[np.ndarray],
                         images: Sequence[np.ndarray] | None = None, camera_model: str = "PINHOLE",
                         point_stride: int = 16, min_track_length: int = 2, consistency: float = 0.02,
                         seed: int = 0):
    """A pycolmap.Reconstruction of rendered views: cameras, poses, and 3D points = surface points
    sampled on a jittered ``point_stride`` grid of every view and kept if seen (inside the image,
    depth-consistent) by >= ``min_track_length`` views, with their exact 2D observations.

    ``camera_model`` is ``"PINHOLE"`` (fx, fy, cx, cy) or ``"SIMPLE_RADIAL"`` (f, cx, cy, k = 0, needs
    fx == fy). Image ids and camera ids are 1..n in the order given.
    """
    import pycolmap

    rng = np.random.default_rng(seed)
    n = len(cameras)
    keypoint_blocks: list[list[np.ndarray]] = [[] for _ in range(n)]  # COLMAP-frame observations
    counts = np.zeros(n, np.int64)
    xyz, rgb, obs = [], [], []  # obs: arrays of (point index, image index, keypoint index)
    num_points = 0
    for i, cam in enumerate(cameras):
        ys, xs = np.mgrid[point_stride // 2:cam.height:point_stride, point_stride // 2:cam.width:point_stride]
        k = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        k += rng.uniform(-point_stride / 3, point_stride / 3, k.shape)
        k = np.clip(np.round(k), 0, [cam.width - 1, cam.height - 1])
        z = depths[i][k[:, 1].astype(int), k[:, 0].astype(int)]
        k, z = k[z > 0], z[z > 0]
        views = [(i, k + geo.HLOC_TO_COLMAP, np.ones(len(k), bool))]
        for j, other in enumerate(cameras):
            if j != i:
                uv, valid = geo.warp_points_depth(k, depths[i], cam.K, other.K,
                                                  geo.relative_pose(cam.T_w2c, other.T_w2c), depths[j], consistency)
                views.append((j, uv + geo.HLOC_TO_COLMAP, valid))
        keep = sum(v.astype(int) for _, _, v in views) >= min_track_length
        if not keep.any():
            continue
        new_index = num_points + np.cumsum(keep) - 1
        for j, uv, valid in views:
            sel = np.nonzero(valid & keep)[0]
            keypoint_blocks[j].append(uv[sel])
            obs.append(np.stack([new_index[sel], np.full(len(sel), j), counts[j] + np.arange(len(sel))], 1))
            counts[j] += len(sel)
        xyz.append(cam.unproject(k[keep], z[keep]))
        rgb.append(images[i][k[keep][:, 1].astype(int), k[keep][:, 0].astype(int)] if images is not None
                   else np.full((int(keep.sum()), 3), 128))
        num_points += int(keep.sum())
    rec = pycolmap.Reconstruction()
    for i, (cam, name) in enumerate(zip(cameras, names)):
        K = cam.K
        if camera_model == "SIMPLE_RADIAL":
            if abs(K[0, 0] - K[1, 1]) > 1e-9:
                raise ValueError("SIMPLE_RADIAL needs fx == fy")
            params = np.array([K[0, 0], K[0, 2], K[1, 2], 0.0])
        elif camera_model == "PINHOLE":
            params = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        else:
            raise ValueError(f"Unsupported camera model {camera_model}")
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=camera_model, width=cam.width, height=cam.height,
                                                        params=params, camera_id=i + 1))
        kps = np.concatenate(keypoint_blocks[i]) if keypoint_blocks[i] else np.zeros((0, 2))
        image = pycolmap.Image(name=name, keypoints=kps.astype(np.float64), camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam.T_w2c[:3, :4]))
    if num_points:
        xyz, rgb, obs = np.concatenate(xyz), np.concatenate(rgb).astype(np.uint8), np.concatenate(obs)
        obs = obs[np.argsort(obs[:, 0], kind="stable")]
        starts = np.searchsorted(obs[:, 0], np.arange(num_points + 1))
        for p in range(num_points):
            elements = [pycolmap.TrackElement(int(j) + 1, int(row)) for _, j, row in obs[starts[p]:starts[p + 1]]]
            rec.add_point3D(xyz[p], pycolmap.Track(elements), rgb[p])
    logger.info("Reconstruction: %d images, %d points, mean track %.2f", rec.num_images(), rec.num_points3D(),
                rec.compute_mean_track_length() if rec.num_points3D() else 0.0)
    return rec


# =============================================================================================
# MegaDepth
# =============================================================================================
MEGADEPTH_IMAGE_DIR = "Undistorted_SfM/{scene}/images"
MEGADEPTH_DEPTH_DIR = "phoenix/S6/zl548/MegaDepth_v1/{scene}/dense0/depths"
MEGADEPTH_SPARSE_DIR = "Undistorted_SfM/{scene}/sparse"


def render_views(world: World, cameras: Sequence[Camera], lightings: Sequence[Lighting | None] | None = None,
                 supersample: int = 2) -> list[Render]:
    """Render every camera (with its lighting, default neutral)."""
    lightings = lightings or [None] * len(cameras)
    return [render(world, c, l, supersample) for c, l in zip(cameras, lightings)]


def write_megadepth_raw_scene(root: str | Path, scene: str, world: World, cameras: Sequence[Camera],
                              lightings: Sequence[Lighting | None] | None = None, supersample: int = 2,
                              point_stride: int = 16, renders: Sequence[Render] | None = None) -> dict:
    """Write a scene as MegaDepth's raw material, for tools that build scene_info indices:
    images ``Undistorted_SfM/<scene>/images/<name>.jpg``, a COLMAP sparse model
    ``Undistorted_SfM/<scene>/sparse/{cameras,images,points3D}.bin`` (PINHOLE, image names = file
    names) and depth maps ``phoenix/S6/zl548/MegaDepth_v1/<scene>/dense0/depths/<stem>.h5``.

    Returns a dict with the folders, the image names and the renders.
    """
    root = Path(root)
    renders = list(renders) if renders is not None else render_views(world, cameras, lightings, supersample)
    names = [f"{c.name or f'{scene}_{i:05d}'}.jpg" for i, c in enumerate(cameras)]
    image_dir = root / MEGADEPTH_IMAGE_DIR.format(scene=scene)
    depth_dir = root / MEGADEPTH_DEPTH_DIR.format(scene=scene)
    for name, r in zip(names, renders):
        write_image(image_dir / name, r.image)
        write_depth_h5(depth_dir / (Path(name).stem + ".h5"), r.depth)
    sparse = root / MEGADEPTH_SPARSE_DIR.format(scene=scene)
    sparse.mkdir(parents=True, exist_ok=True)
    rec = build_reconstruction(cameras, names, [r.depth for r in renders], [r.image for r in renders],
                               "PINHOLE", point_stride)
    rec.write(str(sparse))
    return {"image_dir": image_dir, "depth_dir": depth_dir, "sparse_dir": sparse, "names": names, "renders": renders}


def write_scene_info(path: str | Path, image_paths: Sequence[str], depth_paths: Sequence[str],
                     intrinsics: Sequence[np.ndarray], poses: Sequence[np.ndarray],
                     pair_infos: Sequence[tuple], keep_unused: bool = False) -> Path:
    """Write a LoFTR scene_info file: a *pickled dict* (not a zip), which ``np.load(path,
    allow_pickle=True)`` returns as a plain dict, like the released MegaDepth indices.

    Keys: ``image_paths``, ``depth_paths`` (object arrays of str, relative to the data root),
    ``intrinsics`` (object array of 3x3 float64), ``poses`` (object array of 4x4 world-to-camera
    float64), ``pair_infos`` (list of ``(int64 array([i0, i1]), float64 overlap, float64 (4,))``).
    As in the released files, entries of images used by no pair are ``None`` unless ``keep_unused``.
    """
    n = len(image_paths)
    used = set(int(i) for p in pair_infos for i in p[0]) if not keep_unused else set(range(n))
    arrays = {k: np.empty(n, dtype=object) for k in ("image_paths", "depth_paths", "intrinsics", "poses")}
    for i in range(n):
        if i in used:
            arrays["image_paths"][i] = str(image_paths[i])
            arrays["depth_paths"][i] = str(depth_paths[i])
            arrays["intrinsics"][i] = np.asarray(intrinsics[i], np.float64)
            arrays["poses"][i] = np.asarray(poses[i], np.float64)
    info = {**arrays, "pair_infos": [(np.asarray(p[0], np.int64), np.float64(p[1]), np.asarray(p[2], np.float64))
                                     for p in pair_infos]}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        pickle.dump(info, f, protocol=4)
    return path


def write_megadepth_scene(root: str | Path, scene: str, world: World, cameras: Sequence[Camera],
                          index_dir: str | Path, lightings: Sequence[Lighting | None] | None = None,
                          bins: Sequence[tuple[float, float]] = ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7)),
                          pairs_per_bin: int = 300, supersample: int = 2, write_sparse: bool = False,
                          seed: int = 0) -> dict:
    """Render a scene into LoFTR's MegaDepth layout and write one scene_info per overlap bin.

    Writes images and depth under ``root`` (see :func:`write_megadepth_raw_scene`; the sparse model
    only with ``write_sparse``) and ``index_dir/<scene>_<lo>_<hi>.npz`` with up to
    ``pairs_per_bin`` pairs whose overlap (:func:`overlap_matrix`) lies in ``[lo, hi)``.

    Returns a dict: ``npz_paths`` (list), ``overlaps`` (n, n), ``names``, ``renders``.
    """
    root, index_dir = Path(root), Path(index_dir)
    rng = np.random.default_rng(seed)
    renders = render_views(world, cameras, lightings, supersample)
    names = [f"{c.name or f'{scene}_{i:05d}'}.jpg" for i, c in enumerate(cameras)]
    if write_sparse:
        write_megadepth_raw_scene(root, scene, world, cameras, renders=renders)
    else:
        for name, r in zip(names, renders):
            write_image(root / MEGADEPTH_IMAGE_DIR.format(scene=scene) / name, r.image)
            write_depth_h5(root / MEGADEPTH_DEPTH_DIR.format(scene=scene) / (Path(name).stem + ".h5"), r.depth)
    overlaps, central = overlap_matrix(cameras, [r.depth for r in renders])
    image_paths = [f"{MEGADEPTH_IMAGE_DIR.format(scene=scene)}/{n}" for n in names]
    depth_paths = [f"{MEGADEPTH_DEPTH_DIR.format(scene=scene)}/{Path(n).stem}.h5" for n in names]
    npz_paths = []
    iu, ju = np.triu_indices(len(cameras), 1)
    for lo, hi in bins:
        sel = np.nonzero((overlaps[iu, ju] >= lo) & (overlaps[iu, ju] < hi))[0]
        if len(sel) == 0:
            logger.warning("Scene %s: no pair with overlap in [%.1f, %.1f)", scene, lo, hi)
            continue
        sel = rng.permutation(sel)[:pairs_per_bin]
        pairs = [(np.array([iu[s], ju[s]]), overlaps[iu[s], ju[s]], central[iu[s], ju[s]]) for s in sel]
        npz_paths.append(write_scene_info(index_dir / f"{scene}_{lo:.1f}_{hi:.1f}.npz", image_paths, depth_paths,
                                          [c.K for c in cameras], [c.T_w2c for c in cameras], pairs))
        logger.info("Scene %s bin [%.1f, %.1f): %d pairs", scene, lo, hi, len(pairs))
    return {"npz_paths": npz_paths, "overlaps": overlaps, "names": names, "renders": renders}


def write_megadepth_dataset(root: str | Path, num_scenes: int = 1, num_images: int = 24,
                            image_size: tuple[int, int] = (320, 240), seed: int = 0,
                            index_dir: str | Path | None = None, list_name: str = "megadepth_test_1500.txt",
                            pairs_per_bin: int = 300, texel_size: float = 0.05, supersample: int = 2,
                            bins: Sequence[tuple[float, float]] = ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7)),
                            write_sparse: bool = False) -> dict:
    """Write town-square scenes ``9000, 9001, ...`` in LoFTR's MegaDepth layout.

    ``root`` is the data root (``Undistorted_SfM/``, ``phoenix/...``); the scene_info files and the
    list file (one npz stem per line, as ``megadepth_test_1500.txt``) go to ``index_dir`` (default
    ``root/megadepth_test_1500_scene_info``). Returns ``root``, ``index_dir``, ``list_path``,
    ``npz_paths`` and per-scene ``worlds`` and ``cameras``.
    """
    root = Path(root)
    index_dir = Path(index_dir) if index_dir is not None else root / "megadepth_test_1500_scene_info"
    rng = np.random.default_rng(seed)
    npz_paths, worlds, cameras = [], [], []
    for s in range(num_scenes):
        scene = f"{9000 + s:04d}"
        world = town_square(int(rng.integers(2**31)), texel_size=texel_size)
        cams = scattered_cameras(rng, world, num_images, image_size, prefix=f"{scene}_")
        lights = [Lighting.day(rng, 0.6) for _ in cams]
        out = write_megadepth_scene(root, scene, world, cams, index_dir, lights, bins, pairs_per_bin,
                                    supersample, write_sparse, seed=int(rng.integers(2**31)))
        npz_paths += out["npz_paths"]
        worlds.append(world)
        cameras.append(cams)
    list_path = index_dir / list_name
    list_path.parent.mkdir(parents=True, exist_ok=True)
    list_path.write_text("\n".join(p.stem for p in npz_paths))  # no trailing newline, as the original
    return {"root": root, "index_dir": index_dir, "list_path": list_path, "npz_paths": npz_paths,
            "worlds": worlds, "cameras": cameras}


# =============================================================================================
# Posed scenes (the real relative-pose validation format)
# =============================================================================================
def write_posed_scene(folder: str | Path, num_images: int = 12, image_size: tuple[int, int] = (320, 240),
                      overlap_range: tuple[float, float] = (0.1, 0.7), max_pairs: int = 40, seed: int = 0,
                      texel_size: float = 0.05) -> dict:
    """A town square seen by scattered cameras, in the posed-scene format
    (:func:`sgformer_hloc.datasets.write_posed_scene`): images, exact intrinsics (OpenCV frame) and
    world-to-camera poses, and up to ``max_pairs`` pairs with overlap (:func:`overlap_matrix`) in
    ``overlap_range``. Returns ``folder``, ``cameras`` (Camera list), ``names``, ``pairs``, ``world``."""
    folder = Path(folder)
    rng = np.random.default_rng(seed)
    world = town_square(int(rng.integers(2**31)), texel_size=texel_size)
    cams = scattered_cameras(rng, world, num_images, image_size, prefix="view_")
    renders = render_views(world, cams, [Lighting.day(rng, 0.4) for _ in cams])
    names = [f"{c.name}.jpg" for c in cams]
    for name, r in zip(names, renders):
        write_image(folder / datasets.POSED_IMAGES / name, r.image)
    overlaps, _ = overlap_matrix(cams, [r.depth for r in renders])
    iu, ju = np.triu_indices(num_images, 1)
    sel = [k for k in rng.permutation(len(iu)) if overlap_range[0] <= overlaps[iu[k], ju[k]] <= overlap_range[1]]
    pairs = [(names[iu[k]], names[ju[k]]) for k in sel[:max_pairs]]
    # Camera.K is in COLMAP's pixel frame (centre of the top-left pixel at 0.5); the format's is OpenCV's
    opencv = np.diag([1.0, 1.0, 1.0]) - np.array([[0, 0, geo.HLOC_TO_COLMAP], [0, 0, geo.HLOC_TO_COLMAP], [0, 0, 0]])
    datasets.write_posed_scene(folder, {n: (opencv @ c.K, c.T_w2c) for n, c in zip(names, cams)}, pairs,
                               source=f"generated by sgformer_hloc.synthetic.write_posed_scene (seed {seed}): exact poses")
    return {"folder": folder, "cameras": cams, "names": names, "pairs": pairs, "world": world}


# =============================================================================================
# Aachen Day-Night v1.1
# =============================================================================================
@dataclass
class TownScene:
    world: World
    db: list[Camera]
    day: list[Camera]
    night: list[Camera]


def town_square_scene(seed: int = 0, num_db: int = 30, num_day: int = 20, num_night: int = 20,
                      image_size: tuple[int, int] = (640, 480), texel_size: float = 0.04,
                      query_size: tuple[int, int] | None = None, half_size: float = 20.0,
                      db_arc_deg: float = 360.0) -> TownScene:
    """The "town square" localization preset: a :func:`town_square` world, ``num_db`` database views
    on a ring (or an arc of ``db_arc_deg``, for small test scenes) looking at the facades, day and
    night queries near them (each 10-30 deg from its nearest db view by camera centre; see
    :func:`query_cameras_near`)."""
    rng = np.random.default_rng(seed)
    world = town_square(int(rng.integers(2**31)), half_size=half_size, texel_size=texel_size)
    db = ring_cameras(rng, num_db, 0.3 * half_size, image_size, arc_deg=db_arc_deg)
    q = query_size or image_size
    day = query_cameras_near(rng, db, num_day, q, prefix="day_")
    night = query_cameras_near(rng, db, num_night, q, prefix="night_")
    return TownScene(world, db, day, night)


def write_aachen_dataset(root: str | Path, num_db: int = 30, num_day: int = 20, num_night: int = 20,
                         image_size: tuple[int, int] = (640, 480), seed: int = 0, texel_size: float = 0.04,
                         point_stride: int = 16, num_retrieval: int = 10, supersample: int = 2,
                         db_arc_deg: float = 360.0, scene: TownScene | None = None) -> dict:
    """Write a town-square scene in the Aachen Day-Night v1.1 layout under ``root``::

        images_upright/db/NNNN.jpg
        images_upright/query/day/synth_phone/day_NNNN.jpg
        images_upright/query/night/synth_phone/night_NNNN.jpg
        3D-models/aachen_v_1_1/{cameras,images,points3D}.bin   (pycolmap; db images, SIMPLE_RADIAL,
                                                              points seen by >= 2 db views)
        queries/day_time_queries_with_intrinsics.txt         ("name SIMPLE_RADIAL W H f cx cy 0",
        queries/night_time_queries_with_intrinsics.txt        names relative to images_upright)
        queries/ground_truth_poses.txt                       (submission format: "basename qw qx qy qz
                                                              tx ty tz", world-to-camera)
        pairs-query-covisibility{k}.txt                      (query -> top-k db by true overlap: an
                                                              offline stand-in for NetVLAD retrieval)

    Returns a dict with these paths, ``gt_poses`` (name -> 4x4, names relative to images_upright)
    and the :class:`TownScene`.
    """
    from .metrics import write_pose_file

    root = Path(root)
    scene = scene or town_square_scene(seed, num_db, num_day, num_night, image_size, texel_size,
                                       db_arc_deg=db_arc_deg)
    rng = np.random.default_rng(seed + 1)
    images_dir = root / "images_upright"
    db_names = [f"db/{i:04d}.jpg" for i in range(len(scene.db))]
    db_renders = [render(scene.world, c, Lighting.day(rng, 0.3), supersample) for c in scene.db]
    for name, r in zip(db_names, db_renders):
        write_image(images_dir / name, r.image)
    model_dir = root / "3D-models" / "aachen_v_1_1"
    model_dir.mkdir(parents=True, exist_ok=True)
    rec = build_reconstruction(scene.db, db_names, [r.depth for r in db_renders], [r.image for r in db_renders],
                               "SIMPLE_RADIAL", point_stride)
    rec.write(str(model_dir))
    (root / "queries").mkdir(parents=True, exist_ok=True)
    gt, query_lists, retrieval = {}, {}, []
    for time, cams in (("day", scene.day), ("night", scene.night)):
        lines = []
        for c in cams:
            name = f"query/{time}/synth_phone/{c.name}.jpg"
            light = Lighting.day(rng) if time == "day" else Lighting.night(rng, scene.world.lamps)
            r = render(scene.world, c, light, supersample)
            write_image(images_dir / name, r.image)
            lines.append(f"{name} SIMPLE_RADIAL {c.width} {c.height} {c.K[0, 0]:.6f} {c.K[0, 2]:.6f} "
                         f"{c.K[1, 2]:.6f} 0")
            gt[name] = c.T_w2c
            if num_retrieval:
                overlaps = [covisibility(c, r.depth, d, dr.depth, stride=8)[0] for d, dr in zip(scene.db, db_renders)]
                for j in np.argsort(overlaps)[::-1][:num_retrieval]:
                    retrieval.append(f"{name} {db_names[j]}")
        path = root / "queries" / f"{time}_time_queries_with_intrinsics.txt"
        path.write_text("\n".join(lines) + "\n")
        query_lists[time] = path
    gt_path = write_pose_file(root / "queries" / "ground_truth_poses.txt", {Path(n).name: T for n, T in gt.items()})
    out = {"root": root, "images": images_dir, "model": model_dir, "queries": query_lists,
           "ground_truth": gt_path, "gt_poses": gt, "scene": scene, "db_names": db_names}
    if num_retrieval:
        out["retrieval_pairs"] = root / f"pairs-query-covisibility{num_retrieval}.txt"
        out["retrieval_pairs"].write_text("\n".join(retrieval) + "\n")
    logger.info("Aachen-format scene: %d db, %d day, %d night queries, %d points -> %s", len(scene.db),
                len(scene.day), len(scene.night), rec.num_points3D(), root)
    return out


def _box(planes: list[Plane], centre: Sequence[float], size: Sequence[float], textures: dict[str, np.ndarray],
         name: str) -> None:
    """The four walls and the roof of a box standing on the ground (faces ``+y -y +x -x top``)."""
    (cx, cy), (sx, sy, sz) = centre, size
    x0, x1, y0, y1 = cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2
    planes += [Plane.from_rectangle([x1, y1, sz], [-1, 0, 0], [0, 0, -1], sx, sz, textures["+y"], name + "+y"),
               Plane.from_rectangle([x0, y0, sz], [1, 0, 0], [0, 0, -1], sx, sz, textures["-y"], name + "-y"),
               Plane.from_rectangle([x1, y0, sz], [0, 1, 0], [0, 0, -1], sy, sz, textures["+x"], name + "+x"),
               Plane.from_rectangle([x0, y1, sz], [0, -1, 0], [0, 0, -1], sy, sz, textures["-x"], name + "-x"),
               Plane.from_rectangle([x0, y1, sz], [1, 0, 0], [0, -1, 0], sx, sy, textures["top"], name + "top")]


def write_symmetric_object(root: str | Path, num_views: int = 24, image_size: tuple[int, int] = (480, 360),
                           seed: int = 0, radius: float = 9.0) -> dict:
    """A ring of views around a building whose front and back porches are copies of each other
    (same shape and textures, 180 deg apart; everything else, the main block and the ground, is
    unique): the doppelgangers that fold SfM on symmetric objects (the Middlebury temple's case).
    Writes ``root/images/NNNN.jpg`` and the true cameras as a COLMAP model ``root/reference``."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    tex = lambda: procedural_texture(rng, 160, 160, "facade")  # noqa: E731
    faces = ("+y", "-y", "+x", "-x", "top")
    unique = lambda: {f: tex() for f in faces}  # noqa: E731
    shared = {k: tex() for k in ("spare", "front", "left", "right", "top")}  # the porches' copies
    planes: list[Plane] = []
    _box(planes, (0, 0), (4, 3, 3), unique(), "main")
    front = {**unique(), "+y": shared["front"], "+x": shared["left"], "-x": shared["right"], "top": shared["top"]}
    _box(planes, (0, 2.0), (1.6, 1.0, 1.8), front, "porch_front")
    # the back porch is the front one turned by 180 deg: its -y face is the front's +y, -x is +x
    back = {**unique(), "-y": shared["front"], "-x": shared["left"], "+x": shared["right"], "top": shared["top"]}
    _box(planes, (0, -2.0), (1.6, 1.0, 1.8), back, "porch_back")
    planes.append(Plane.from_rectangle([-14, 14, 0], [1, 0, 0], [0, -1, 0], 28, 28,
                                       procedural_texture(rng, 700, 700, "ground"), "ground"))
    world = World(planes)
    cams = []
    for i in range(num_views):
        phi = 2 * np.pi * i / num_views + rng.normal(0, 0.03)
        centre = np.array([radius * np.cos(phi), radius * np.sin(phi), 3.0 + rng.normal(0, 0.1)])
        cams.append(Camera.looking_at(centre, np.array([0, 0, 1.3]) + rng.normal(0, 0.1, 3), *image_size, 50.0,
                                      rng.normal(0, 1), name=f"{i:04d}"))
    names = []
    for cam in cams:
        write_image(root / "images" / f"{cam.name}.jpg", render(world, cam, None, 1).image)
        names.append(f"{cam.name}.jpg")
    rec = build_reconstruction(cams, names, [np.zeros((c.height, c.width)) for c in cams], None, "SIMPLE_RADIAL")
    (root / "reference").mkdir(parents=True, exist_ok=True)
    rec.write(str(root / "reference"))
    return {"images": root / "images", "reference": root / "reference", "cameras": cams, "names": names}
