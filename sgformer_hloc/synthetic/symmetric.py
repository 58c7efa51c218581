"""A partly symmetric object for SfM tests: a building with two identical porches 180 deg apart,
seen by a ring of views, written as images plus the true cameras as a COLMAP model."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .files import write_image
from .reconstruction import build_reconstruction
from .rendering import render
from .textures import procedural_texture
from .world import Camera, Plane, World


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
