"""Constants shared by the training-data modules, in the lowest layer of :mod:`sgformer_hloc.train.data`.

It imports nothing, so every module of the package (and the dependency-light collector,
:mod:`.collect`) can take them without importing another's dependencies or an import circle:
``collect``, ``homography``, ``common`` and ``teacher`` all import this module and it imports none of
them. The names stay importable where they were defined before (``homography.IMAGE_EXTENSIONS``,
``teacher.MAX_CORR``).
"""

#: image files that :func:`.homography.list_images` (and so the teacher labelling) reads; the
#: collector's outputs must have one of these suffixes
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".bmp", ".tif", ".tiff", ".webp")

#: rows of ``corr0`` / ``corr1`` per teacher / multiview sample (a random subset when a pair has
#: more; padded with ``supervision.INVALID_COORD``); :func:`.common.collate_pairs` fills them for
#: the other kinds of pair
MAX_CORR = 2048

#: this project's real pose sets (benchmarks/accuracy.py), refused by the training-data tools beside
#: collect's RESERVED_NAMES (``teacher.EVALUATION_SETS`` names the same tuple)
EVALUATION_SETS = ("middlebury_temple", "maupertuis", "megadepth_sample")

__all__ = ["IMAGE_EXTENSIONS", "MAX_CORR", "EVALUATION_SETS"]
