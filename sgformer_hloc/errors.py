"""The input errors of the jobs' flows, in one home that every layer can raise from and the command
line can catch (:data:`sgformer_hloc.jobs.CLI_ERRORS` turns them into one line on stderr).

- :class:`DatasetError`: a dataset folder in the wrong layout (HPatches, MegaDepth, Aachen, ...);
  the message names what is missing;
- :class:`LocalizationError`, a :class:`DatasetError`: bad localization inputs (query lists,
  pairs, models, the matcher set-up);
- :class:`ReconstructionError`, a :class:`LocalizationError`: bad SfM inputs, or no model (the
  reconstruct job, :mod:`sgformer_hloc.sfm`);
- :class:`SubmissionError`: a submission file that breaks the format rules.

The modules below the jobs keep their own errors (:class:`sgformer_hloc.images.ImageError`,
:class:`sgformer_hloc.matchers.MatcherError`, :class:`sgformer_hloc.io.PairsFileError`, ...).
"""

from __future__ import annotations


class DatasetError(ValueError):
    """A dataset folder in the wrong layout (the message names what is missing)."""


class LocalizationError(DatasetError):
    """Bad localization inputs (query lists, pairs, models); the message names the files."""


class ReconstructionError(LocalizationError):
    """Bad SfM inputs, or no model could be reconstructed (:mod:`sgformer_hloc.sfm`)."""


class SubmissionError(ValueError):
    """A submission file that breaks the format rules (the message lists every problem)."""
