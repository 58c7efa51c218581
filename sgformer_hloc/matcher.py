"""The matcher interface: the base classes and helpers that every matcher plugs into.

:mod:`sgformer_hloc.matchers` (the registry, :func:`~sgformer_hloc.matchers.load`; SIFT, SGFormer,
LoFTR) and :mod:`sgformer_hloc.baselines` (the pretrained sparse baselines) both build on this
module and neither needs the other's internals, so the two import no circle:
``matchers -> baselines -> matcher`` and ``matchers -> matcher``. Callers keep using the names
through :mod:`sgformer_hloc.matchers`, which re-exports them.

The contract (see :mod:`sgformer_hloc.matchers`): ``match(image0, image1)`` takes numpy uint8
images (gray or RGB) and returns float32 ``keypoints0`` (N, 2), ``keypoints1`` (N, 2) and
``scores`` (N,), keypoints in original-image pixels in the **hloc frame** (pixel centres at integer
coordinates). Images are resized by the matcher (:func:`prepare_image`, never upscaled) and its
keypoints brought back with one rule, :func:`rescale_keypoints`.
"""

from __future__ import annotations

import numpy as np

from .images import as_image_array, resize_to, resized_size, size_problem, to_gray


class MatcherError(RuntimeError):
    """A matcher spec that cannot be loaded (unknown name, missing or unusable weights)."""


def rescale_keypoints(kpts: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Resized-image hloc-frame keypoints -> original image (``(k + 0.5) * s - 0.5``), float32."""
    return ((np.asarray(kpts, np.float64) + 0.5) * scale - 0.5).astype(np.float32)


def prepare_image(image: np.ndarray, resize_max: int | None, dfactor: int = 1,
                  gray: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The image as uint8 (:func:`sgformer_hloc.images.as_image_array`: what is accepted; converted
    to gray when ``gray``) resized to ``resize_max`` (never upscaled, sides floored to ``dfactor``)
    and the scale (w_orig / w_new, h_orig / h_new). Too small an image is a :class:`MatcherError`."""
    try:
        img = as_image_array(image)
    except ValueError as err:
        raise MatcherError(str(err)) from None
    if gray:
        img = to_gray(img)
    h, w = img.shape[:2]
    size = resized_size(w, h, resize_max, dfactor)
    problem = size_problem(w, h, size, resize_max)
    if problem:
        raise MatcherError(f"image {problem}")
    return resize_to(img, size), np.array([w / size[0], h / size[1]])


class Matcher:
    """Base class: ``match(image0, image1) -> {"keypoints0", "keypoints1", "scores"}``."""

    name: str = "matcher"

    def __init__(self, spec: str, resize_max: int | None = None, match_threshold: float | None = None,
                 weights_sha256: str | None = None):
        self.spec = spec
        self.resize_max = resize_max
        self.match_threshold = match_threshold
        self.weights_sha256 = weights_sha256

    def match(self, image0: np.ndarray, image1: np.ndarray) -> dict[str, np.ndarray]:
        raise NotImplementedError

    __call__ = match

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(spec={self.spec!r}, resize_max={self.resize_max}, "
                f"match_threshold={self.match_threshold})")

    @staticmethod
    def _empty() -> dict[str, np.ndarray]:
        return {"keypoints0": np.zeros((0, 2), np.float32), "keypoints1": np.zeros((0, 2), np.float32),
                "scores": np.zeros((0,), np.float32)}


class TorchMatcher(Matcher):
    """A matcher running a torch network on ``.device`` (default: CUDA if available, else CPU)."""

    def __init__(self, spec: str, resize_max: int | None, match_threshold: float | None,
                 weights_sha256: str | None, device: str | None):
        import torch

        super().__init__(spec, resize_max, match_threshold, weights_sha256)
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))


__all__ = ["Matcher", "MatcherError", "TorchMatcher", "prepare_image", "rescale_keypoints"]
