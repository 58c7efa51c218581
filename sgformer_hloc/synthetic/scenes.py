"""Generated scenes: the town-square world, camera layouts (rings, queries near db views,
MegaDepth-like scattered tourists) and the town-square localization preset (:class:`TownScene`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .. import geometry as geo
from .textures import procedural_texture
from .world import Camera, Plane, World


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
