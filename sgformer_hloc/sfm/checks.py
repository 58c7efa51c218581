"""Whether a mapping result is a model: the model check (registered images, points seen in three
or more views) and the fold check's report (:func:`sgformer_hloc.viewgraph.fold_check`)."""

from __future__ import annotations

import logging

import pycolmap

from .. import viewgraph

logger = logging.getLogger(__name__)

# The model check (``pipelines/reconstruct.py``, step 4c). Six images of random noise matched by
# SGFormer: all 15 pairs passed verification (about 10 % of their ~350 matches each: RANSAC always
# finds some epipolar geometry in random matches), and the mapping registered 2 of the 6 with 37-49
# points, every one seen in exactly those two images. Nothing in two views tells such a model from a real
# one; a third view does: random matches do not chain through a third image.
#: registered images a model needs (a two-view model is a relative pose that any two images give);
#: an input of two images can only give two, and is held to that
MIN_REG_IMAGES = 3
#: 3D points seen in three or more images that a model needs: a third image registers on at
#: least COLMAP's abs_pose_min_num_inliers (30) 2D-3D inliers, each a point then seen in three
#: images, so a real model of >= 3 images has at least this many (the rendered 8-view facade with
#: SIFT: 505; the temple with SIFT: 1209), a model of unrelated images none
MIN_MULTIVIEW_POINTS = 30


def model_check(rec: pycolmap.Reconstruction, num_images: int) -> dict:
    """Whether ``rec`` is a real model (``pipelines/reconstruct.py``, step 4c): >=
    :data:`MIN_REG_IMAGES` registered images (all of them for an input of two) and >=
    :data:`MIN_MULTIVIEW_POINTS` points seen in three or more images (not asked of a two-view
    model). Returns ``{"passed", "failed":
    [test names], "reason": one line with the numbers, "num_reg_images", "min_reg_images",
    "num_points_3plus_views", "min_points_3plus_views"}``."""
    reg = rec.num_reg_images()
    multi = int(sum(1 for p in rec.points3D.values() if p.track.length() >= 3))
    need_reg = min(MIN_REG_IMAGES, num_images)
    need_multi = MIN_MULTIVIEW_POINTS if need_reg >= 3 else 0
    failed, why = [], []
    if reg < need_reg:
        failed.append("registered images")
        why.append(f"{reg} of {num_images} images registered (needs >= {need_reg}: any two images give a "
                   "relative pose and two-view points, unrelated ones too)")
    if multi < need_multi:
        failed.append("points seen in >= 3 images")
        why.append(f"{multi} of {rec.num_points3D()} points seen in >= 3 images (needs >= {need_multi}: random "
                   "matches do not chain through a third view)")
    return {"passed": not failed, "failed": failed, "reason": "; ".join(why), "num_reg_images": reg,
            "min_reg_images": need_reg, "num_points_3plus_views": multi, "min_points_3plus_views": need_multi}


def fold_check(rec: pycolmap.Reconstruction, verified: viewgraph.Verified, seed: int = 0) -> dict:
    """:func:`sgformer_hloc.viewgraph.fold_check` of ``rec``, its suspected folds logged as a warning
    (no reference needed: the model is not silently wrong)."""
    folds = viewgraph.fold_check(rec, verified, seed=seed)
    if folds["suspected"]:
        logger.warning("Fold check: %d registered image(s) disagree with most of their verified "
                       "pairs' rotations (suspected folds): %s", len(folds["suspected"]),
                       folds["suspected"][:20])
    return folds
