"""Structure from motion of a photo folder on pycolmap 4.2.1, the library side of the reconstruct
job (``pipelines/reconstruct.py`` keeps its options and the order of the steps; hloc's split of
``reconstruction.py`` under thin scripts). One module per concern, each importing only those
above it in this list and the library below the package:

- :mod:`.options`: the COLMAP option sets (verification, incremental, global, image reader) and
  the dense-match overrides, merged group by group;
- :mod:`.database`: the photos of a folder, their pairs, and the database of verified matches
  (dense or sparse-baseline matches imported, or pycolmap's SIFT);
- :mod:`.initial_pair`: why no model started (COLMAP's initial-pair test, re-run, in words);
- :mod:`.mapping`: incremental mapping with retries from other initial pairs, or global SfM;
- :mod:`.calibration`: the rotation-consensus pair filter and its calibration rounds, cached in
  ``calibration.json``;
- :mod:`.checks`: the model check and the fold check's report;
- :mod:`.reference`: reference cameras, the similarity alignment and the camera errors;
- :mod:`.summary`: ``summary.json`` / ``summary.md`` / ``model_top.png`` and the reuse of a run.

Below it: :mod:`sgformer_hloc.colmap` (the pycolmap database and I/O layer, shared with the
localization's triangulation) and :mod:`sgformer_hloc.viewgraph` (relative rotations, their
consensus and the fold check on a database's verified pairs). Errors:
:class:`sgformer_hloc.errors.ReconstructionError`.
"""
