"""Training data: MegaDepth (LoFTR format), homography pairs from image folders, rendered scenes.

Recipe entries of ``data.train`` (each becomes one or more sampling subsets):

- ``{type: homography, images: DIR, size: 256, n_per_subset: 100, viewpoint: {...},
  illumination: {...}, swap: 0.5, pairs_per_image: 1}`` -- see :mod:`.homography`;
- ``{type: megadepth, root: DIR, index_dir: DIR, list_file: FILE, img_resize: 832, df: 8,
  min_overlap: 0.0, max_overlap: 1.0, exclude_scenes: ["0148"]}`` -- one subset per scene_info;
- ``{type: teacher, labels: DIR, img_resize: 320, df: 8, swap: 0.5}`` -- real pairs labelled by a
  pretrained teacher (:mod:`.teacher`; ``python -m sgformer_hloc.train.data.teacher``);
- ``{type: multiview, labels: DIR, img_resize: 320}`` -- real pairs whose correspondences are the
  shared 3D points of a many-view model (:mod:`.multiview`; ``python -m
  sgformer_hloc.train.data.multiview``), read like teacher labels under the name ``multiview``;
- ``{type: rendered, dir: DIR (default <output_dir>/rendered), textures: DIR, num_scenes: 2, num_images: 24, image_size: [320, 240],
  img_resize: 320, seed: 0, ...}`` -- town-square worlds of :mod:`sgformer_hloc.synthetic` textured
  with the images of ``textures``, rendered once into ``dir`` in MegaDepth format (exact depth),
  then read like MegaDepth.

Every entry accepts ``n_per_subset`` (samples per subset per epoch; default
``data.n_samples_per_subset``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .common import BalancedSampler, MixedDataset, PairDataset, collate_pairs, resize_pad
from .homography import HomographyPairs
from .megadepth import EXCLUDED_SCENES, MegaDepthPairs, build_megadepth, load_scene_info

logger = logging.getLogger(__name__)

__all__ = ["BalancedSampler", "MixedDataset", "PairDataset", "collate_pairs", "resize_pad",
           "HomographyPairs", "MegaDepthPairs", "build_megadepth", "load_scene_info", "EXCLUDED_SCENES",
           "build_subsets", "build_train_set", "render_scenes"]

_RENDER_DEFAULTS = {"num_scenes": 2, "num_images": 24, "image_size": [320, 240], "seed": 0,
                    "texel_size": 0.05, "pairs_per_bin": 100, "max_texture_size": 512,
                    "bins": [[0.1, 0.3], [0.3, 0.5], [0.5, 0.7]],
                    # v3's richer scenes: more boxes (occluders), more points of interest (wider
                    # baselines between clusters), a share of night renders (street lamps)
                    "num_boxes": 5, "num_clusters": 4, "night_fraction": 0.0}


def render_scenes(out_dir: str | Path, textures: str | Path | None = None, **kwargs: Any) -> Path:
    """Render town-square scenes (textures from a folder, or procedural) in MegaDepth format into
    ``out_dir`` (data root) with scene_info files in ``out_dir/index``; skipped if already there.
    Returns the index folder. Options: ``_RENDER_DEFAULTS``."""
    from ... import synthetic as syn

    unknown = set(kwargs) - set(_RENDER_DEFAULTS)
    if unknown:
        raise ValueError(f"Unknown rendered-scene options: {sorted(unknown)}")
    o = {**_RENDER_DEFAULTS, **kwargs}
    out_dir = Path(out_dir)
    index_dir = out_dir / "index"
    done = index_dir / "DONE"
    if done.is_file():
        return index_dir
    tex = syn.load_textures(textures, max_size=o["max_texture_size"]) if textures else None
    rng = np.random.default_rng(o["seed"])
    for s in range(o["num_scenes"]):
        scene = f"r{o['seed']:03d}{s:03d}"
        world = syn.town_square(int(rng.integers(2**31)), textures=tex, texel_size=o["texel_size"],
                                num_boxes=o["num_boxes"])
        cams = syn.scattered_cameras(rng, world, o["num_images"], tuple(o["image_size"]),
                                     num_clusters=o["num_clusters"], prefix=f"{scene}_")
        # the default (night_fraction 0) draws exactly what earlier versions drew
        lights = [syn.Lighting.night(rng, world.lamps) if o["night_fraction"] and rng.random() < o["night_fraction"]
                  else syn.Lighting.day(rng, 0.6) for _ in cams]
        syn.write_megadepth_scene(out_dir, scene, world, cams, index_dir, lights,
                                  [tuple(b) for b in o["bins"]], o["pairs_per_bin"],
                                  seed=int(rng.integers(2**31)))
    done.write_text("ok\n")
    logger.info("Rendered %d scenes into %s", o["num_scenes"], out_dir)
    return index_dir


def build_subsets(entry: Mapping[str, Any]) -> list[PairDataset]:
    """The sampling subsets of one ``data.train`` entry (see module docstring)."""
    entry = dict(entry)
    kind = entry.pop("type")
    entry.pop("n_per_subset", None)
    if kind == "homography":
        images = entry.pop("images")
        return [HomographyPairs(images, **entry)]
    if kind == "megadepth":
        return list(build_megadepth(entry.pop("root"), entry.pop("index_dir"), **entry))
    if kind == "teacher":
        from .teacher import TeacherPairs

        return [TeacherPairs(entry.pop("labels"), **entry)]
    if kind == "multiview":
        from .teacher import TeacherPairs

        entry.setdefault("dataset_name", "multiview")
        return [TeacherPairs(entry.pop("labels"), **entry)]
    if kind == "rendered":
        render_keys = {k: entry.pop(k) for k in list(entry) if k in _RENDER_DEFAULTS}
        out_dir = entry.pop("dir")
        index_dir = render_scenes(out_dir, entry.pop("textures", None), **render_keys)
        entry.setdefault("img_resize", max(render_keys.get("image_size", _RENDER_DEFAULTS["image_size"])))
        entry.setdefault("dataset_name", "rendered")
        return list(build_megadepth(out_dir, index_dir, **entry))
    raise ValueError(f"Unknown dataset type {kind!r} (homography | megadepth | rendered | teacher | multiview)")


def build_train_set(entries: Sequence[Mapping[str, Any]], default_n: int | None, min_pairs: int = 1,
                    ) -> tuple[MixedDataset, list[int | None]]:
    """All subsets of all entries with at least ``min_pairs`` pairs, and the per-subset sample
    counts for :class:`BalancedSampler`."""
    subsets, counts = [], []
    for entry in entries:
        parts = build_subsets(entry)
        subsets += parts
        counts += [entry.get("n_per_subset", default_n)] * len(parts)
    if not subsets:
        raise ValueError("data.train is empty")
    keep = [k for k, s in enumerate(subsets) if len(s) >= max(min_pairs, 1)]
    if len(keep) < len(subsets):
        logger.info("Dropped %d subsets with fewer than %d pairs", len(subsets) - len(keep), min_pairs)
    if not keep:
        raise ValueError(f"No training subset has >= {min_pairs} pairs")
    return MixedDataset([subsets[k] for k in keep]), [counts[k] for k in keep]
