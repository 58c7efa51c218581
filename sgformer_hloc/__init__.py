"""sgformer-hloc: SGFormer dense matching for hloc, with localization and evaluation pipelines."""

__version__ = "0.1.0"

# pycolmap's wheel exports its bundled zlib-ng globally: any zlib user loaded *after* it (Python's
# zlib, Pillow and so matplotlib's PNG writer, OpenCV's PNG encoder) mixes the two and aborts in
# free(). Loading them first binds them to their own zlib, so every module of this package is safe
# whatever is imported next; a user who imports pycolmap before this package is warned.
import os as _os  # noqa: E402
import sys as _sys  # noqa: E402

# torch's CPU allocator puts buffers of >= 2 MB on transparent huge pages when THP_MEM_ALLOC_ENABLE
# is set before its first allocation (read once, at ``import torch``). The 1/2-resolution TSA stage
# allocates ~1.3 GB of temporaries per block at 640x480 (outdoor): 4 kB pages cost ~300,000 page
# faults per block, a third of its time. Only when torch is not imported yet (hloc imports it
# first: export the variable there); 0 in the environment turns it off (README, Speed).
if "torch" not in _sys.modules:
    _os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

_PYCOLMAP_FIRST = "pycolmap" in _sys.modules and "PIL._imaging" not in _sys.modules
import zlib as _zlib  # noqa: E402,F401
import cv2 as _cv2  # noqa: E402,F401
import PIL.Image as _PIL_Image  # noqa: E402,F401

if _PYCOLMAP_FIRST:
    import logging as _logging

    _logging.getLogger(__name__).warning(
        "pycolmap was imported before sgformer_hloc (and Pillow): PNG writes may abort (pycolmap's "
        "bundled zlib). Import sgformer_hloc first.")

from . import confs  # noqa: E402  (subscriptable: sgformer_hloc.confs["sgformer_aachen"])
from .model import CheckpointError, build_model, load_checkpoint, match_pair, save_checkpoint  # noqa: E402

__all__ = ["__version__", "confs", "build_model", "match_pair", "load_checkpoint", "save_checkpoint",
           "CheckpointError"]
