"""The COLMAP option sets of the reconstruct job: verification, incremental and global mapping,
the image reader, and the dense-match overrides (two-view tracks kept; module docstring of
``pipelines/reconstruct.py``, step 4). Plain dicts of pycolmap option fields, merged group by
group, so that a user's ``--mapper`` override of one field keeps the others."""

from __future__ import annotations

from collections.abc import Mapping

SMALL_SET = 10  # images; below it, mapping keeps two-view tracks (see incremental_mapping)
MAPPERS = ("incremental", "global")
#: mapping options of dense matches (``pipelines/reconstruct.py``, step 4): per-pair keypoints, few
#: long tracks
DENSE_MAPPER = {"triangulation": {"ignore_two_view_tracks": False}}
#: the same for the global mapper: its retriangulation keeps two-view tracks too (its track
#: establishment and global positioning use the tracks of >= 3 views either way)
DENSE_GLOBAL_MAPPER = {"mapper": {"retriangulation": {"ignore_two_view_tracks": False}}}


def merged_options(base: Mapping | None, update: Mapping | None) -> dict:
    """``base`` updated by ``update``, nested option groups merged (at any depth), not replaced."""
    out = {k: merged_options(v, None) if isinstance(v, Mapping) else v for k, v in (base or {}).items()}
    for k, v in (update or {}).items():
        out[k] = (merged_options(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict)
                  else merged_options(v, None) if isinstance(v, Mapping) else v)
    return out


def verification_options(seed: int) -> dict:
    return {"ransac": {"max_num_trials": 20000, "min_inlier_ratio": 0.1, "random_seed": int(seed)}}


def mapper_options(seed: int, num_threads: int = 1, extra: Mapping | None = None) -> dict:
    opts = {"num_threads": int(num_threads), "random_seed": int(seed),
            "mapper": {"num_threads": int(num_threads), "random_seed": int(seed)},
            "triangulation": {"random_seed": int(seed)}}
    return merged_options(opts, extra)


def reader_options(camera_model: str, camera_params: str | None) -> dict:
    opts = {"camera_model": camera_model}
    if camera_params:
        opts["camera_params"] = camera_params
    return opts


def incremental_options(num_images: int, seed: int = 0, num_threads: int = 1,
                        options: Mapping | None = None) -> dict:
    """The options of the first incremental mapping attempt (``pycolmap.IncrementalPipelineOptions``
    fields set on top of pycolmap's defaults; the retries add an initial pair and relaxations)."""
    base = merged_options({"min_model_size": min(10, max(2, num_images // 2)),
                           "triangulation": {"ignore_two_view_tracks": num_images >= SMALL_SET}}, options)
    return mapper_options(seed, num_threads, base)


def global_options(num_images: int, seed: int = 0, num_threads: int = 1, options: Mapping | None = None) -> dict:
    """The options of global mapping (``pycolmap.GlobalPipelineOptions`` fields set on top of
    pycolmap's defaults): the thread count and the seed (the pipeline hands them on to rotation
    averaging, global positioning, bundle adjustment and retriangulation; one thread and a seed:
    the same model for the same input), CPU solvers (global positioning and bundle adjustment
    default to the GPU where pycolmap has CUDA: other numbers on other machines), and, as in
    incremental mapping, two-view tracks kept in the retriangulation of small sets. ``options``
    (``main``'s ``mapper``) win."""
    base = {"num_threads": int(num_threads), "random_seed": int(seed), "min_model_size": min(3, num_images),
            "mapper": {"num_threads": int(num_threads), "random_seed": int(seed),
                       "global_positioning": {"use_gpu": False},
                       "bundle_adjustment": {"ceres": {"use_gpu": False}},
                       "retriangulation": {"ignore_two_view_tracks": num_images >= SMALL_SET}}}
    return merged_options(base, options)
