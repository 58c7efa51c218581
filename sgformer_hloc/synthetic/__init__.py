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

Modules (the format writers import from the scene and rendering modules, never the reverse)::

    textures        procedural textures, texture folders
    world           Plane, World, Camera, Lighting
    rendering       render, render_views, apply_photometric (the exact renderer)
    scenes          town_square, camera layouts, TownScene / town_square_scene
    overlap         covisibility, overlap_matrix
    files           write_image, write_depth_h5
    reconstruction  build_reconstruction (COLMAP models of renders)
    hpatches, megadepth, posed, aachen, symmetric   one writer module per on-disk format

Every name is re-exported here: ``from sgformer_hloc import synthetic; synthetic.render(...)``.
"""

from __future__ import annotations

import logging

from .textures import IMAGE_EXTENSIONS, load_textures, multiscale_noise, procedural_texture, smooth_noise
from .world import Camera, Lighting, Plane, World
from .rendering import Render, apply_photometric, render, render_views
from .scenes import TownScene, query_cameras_near, ring_cameras, scattered_cameras, town_square, town_square_scene
from .overlap import covisibility, overlap_matrix
from .files import write_depth_h5, write_image
from .reconstruction import build_reconstruction
from .hpatches import random_homography, read_hpatches_sequence, write_hpatches_dataset, write_hpatches_sequence
from .megadepth import (MEGADEPTH_DEPTH_DIR, MEGADEPTH_IMAGE_DIR, MEGADEPTH_SPARSE_DIR, write_megadepth_dataset,
                        write_megadepth_raw_scene, write_megadepth_scene, write_scene_info)
from .posed import write_posed_scene
from .aachen import write_aachen_dataset
from .symmetric import write_symmetric_object

# Private helpers: not API, re-exported only so that code written against the former single-file
# module (``synthetic._rng``, ...) keeps working.
from .textures import _col, _draw_shapes, _palette, _paving, _rng, _windows  # noqa: F401
from .rendering import (_COLMAP_TO_INDEX, _INDEX_TO_COLMAP, _clip_near, _depth_of_plane,  # noqa: F401
                        _plane_to_camera, _rasterize, _sample_mipmapped, _shade, _sky)
from .scenes import _rotate_yaw_pitch, _texture_for  # noqa: F401
from .hpatches import _warp_source  # noqa: F401
from .symmetric import _box  # noqa: F401

logger = logging.getLogger(__name__)  # the same logger object the submodules log to

__all__ = [
    "IMAGE_EXTENSIONS", "MEGADEPTH_DEPTH_DIR", "MEGADEPTH_IMAGE_DIR", "MEGADEPTH_SPARSE_DIR",
    "Camera", "Lighting", "Plane", "Render", "TownScene", "World",
    "apply_photometric", "build_reconstruction", "covisibility", "load_textures", "multiscale_noise",
    "overlap_matrix", "procedural_texture", "query_cameras_near", "random_homography",
    "read_hpatches_sequence", "render", "render_views", "ring_cameras", "scattered_cameras", "smooth_noise",
    "town_square", "town_square_scene", "write_aachen_dataset", "write_depth_h5", "write_hpatches_dataset",
    "write_hpatches_sequence", "write_image", "write_megadepth_dataset", "write_megadepth_raw_scene",
    "write_megadepth_scene", "write_posed_scene", "write_scene_info", "write_symmetric_object",
]
