"""hloc-style dense-matching configurations for SGFormer.

Use like hloc's ``match_dense.confs``::

    from sgformer_hloc import confs            # this module is subscriptable
    conf = confs["sgformer_aachen"]             # a fresh deep copy each time
    sgformer_hloc.dense.main(conf, pairs, images, export_dir=outputs)

Each conf has hloc's keys: ``output``, ``model`` (``name`` plus the model options), ``preprocessing``
(``grayscale``, ``resize_max``, ``dfactor``), ``max_error`` and ``cell_size`` (see
``notes/hloc-interop.md`` section 1.5). ``dfactor`` is 16, the network's padding multiple.
Model options: ``weights`` = "demo" (shipped checkpoint), a checkpoint path, or None (random
initialisation, for tests); ``preset`` None takes the preset stored in the checkpoint;
``match_threshold`` the coarse confidence threshold; ``max_num_matches`` keeps the top-k matches;
``rotation_search`` 4 also matches each pair with one image turned by 90, 180 and 270 deg and keeps
the turn with the most matches (photos without an up direction, e.g. aerial; about 1.9x the time).

Differences from hloc's LoFTR confs: ``sgformer_superpoint`` writes to its own ``output`` name
(hloc's ``loftr_superpoint`` reuses ``matches-loftr_aachen``, which would mix two runs in one file).
The same confs ship as files for hloc users in ``third_party_configs/hloc_sgformer_confs.{py,json}``.
"""

from __future__ import annotations

import copy
import sys
import types
from collections.abc import Iterator
from typing import Any

MODEL_DEFAULTS: dict[str, Any] = {
    "name": "sgformer",
    "weights": "demo",
    "preset": None,
    "match_threshold": 0.2,
    "max_num_matches": None,
    "rotation_search": 1,  # 4: also match image 1 turned by 90/180/270 deg (aerial photos; about 1.9x the time)
}
PREPROCESSING_DEFAULTS: dict[str, Any] = {"grayscale": True, "resize_max": 1024, "dfactor": 16}


def _conf(output: str, max_error: int, cell_size: int) -> dict[str, Any]:
    return {
        "output": output,
        "model": dict(MODEL_DEFAULTS),
        "preprocessing": dict(PREPROCESSING_DEFAULTS),
        "max_error": max_error,  # max distance (px) of a match to its assigned keypoint
        "cell_size": cell_size,  # quantization cell (px): at most one keypoint per cell
    }


confs: dict[str, dict[str, Any]] = {
    # Best quality, many keypoints: small scenes.
    "sgformer": _conf("matches-sgformer", max_error=1, cell_size=1),
    # Limits the keypoints per image (8 px cells, 2 px sub-bins): large scenes such as Aachen.
    "sgformer_aachen": _conf("matches-sgformer_aachen", max_error=2, cell_size=8),
    # Dense matches assigned to given (e.g. SuperPoint) keypoints via features_ref.
    "sgformer_superpoint": _conf("matches-sgformer_superpoint", max_error=4, cell_size=4),
}


def get(name: str) -> dict[str, Any]:
    """A deep copy of the named conf (KeyError lists the known names)."""
    if name not in confs:
        raise KeyError(f"Unknown sgformer conf {name!r}; known: {sorted(confs)}")
    return copy.deepcopy(confs[name])


class _ConfsModule(types.ModuleType):
    """Makes ``sgformer_hloc.confs["name"]``, ``in``, ``len`` and iteration work on the module."""

    def __getitem__(self, name: str) -> dict[str, Any]:
        return get(name)

    def __contains__(self, name: object) -> bool:
        return name in confs

    def __iter__(self) -> Iterator[str]:
        return iter(confs)

    def __len__(self) -> int:
        return len(confs)

    def keys(self):  # noqa: ANN201 - dict-like
        return confs.keys()


sys.modules[__name__].__class__ = _ConfsModule
