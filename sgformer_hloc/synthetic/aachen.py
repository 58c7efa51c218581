"""Aachen Day-Night v1.1 format: db images and their COLMAP model, day and night queries with
intrinsics, ground-truth poses and covisibility retrieval pairs of a :class:`TownScene`."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .files import write_image
from .overlap import covisibility
from .reconstruction import build_reconstruction
from .rendering import render
from .scenes import TownScene, town_square_scene
from .world import Lighting

logger = logging.getLogger(__package__)  # the package's logger, shared by its modules (as before the split)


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
    from ..metrics import write_pose_file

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
