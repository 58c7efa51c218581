"""Real multi-view pairs with pseudo ground truth from a pretrained teacher (DISK or ALIKED + LightGlue).

Two steps, so that the slow teacher runs once:

1. **Label** (``python -m sgformer_hloc.train.data.teacher --images DIR [DIR ...] --out LABELS``):
   every pair of images inside each folder (``--window K``: only the K next images in name order,
   for sequences) is matched by the teacher (:mod:`sgformer_hloc.baselines`, through
   :func:`sgformer_hloc.matchers.load`); the correspondences are kept only when a fundamental matrix
   found by RANSAC (MAGSAC++, ``--ransac-px`` at the teacher's resolution) verifies at least
   ``--min-inliers`` of them with an inlier ratio of at least ``--min-ratio``; only the inliers are
   stored. One ``.npz`` per pair (keypoints in original pixels, hloc frame) and ``manifest.json``
   (teacher spec, its weights sha256, settings, every pair's counts, rejected pairs with why).
   Files are written atomically; a rerun skips the pairs already labelled (or rejected), and a
   rerun with more folders or another ``--window`` extends the folder: the window only chooses
   which pairs are tried (a pair's label does not depend on it), so it is recorded per run
   (``manifest["runs"]``), while the teacher and verification settings must match.
2. **Train** (``{type: teacher, labels: LABELS, img_resize: 320}`` in ``data.train``):
   :class:`TeacherPairs` resizes both images (longest side ``img_resize``, sides floored to ``df``,
   zero-padded bottom-right to an ``img_resize`` square with masks, so that the two images of a pair,
   which may differ in size, give coarse grids of one size, as the model pads them) and returns the correspondences in the resized frame as ``corr0`` / ``corr1`` (``MAX_CORR``
   rows, padded with :data:`sgformer_hloc.train.supervision.INVALID_COORD`), which
   :func:`sgformer_hloc.train.supervision.compute_supervision_coarse` turns into sparse coarse and
   fine ground truth.

Reserved evaluation sets (HPatches, EVD, WxBS, Strecha, the Middlebury dino sets, hloc's
sacre_coeur, the ScanNet sample pairs, and this project's real pose sets: middlebury_temple,
maupertuis, megadepth_sample) are refused by name.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import time
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch

from ... import io as hio
from ...images import RESIZE_MAX_HELP, parse_resize_max, read_image
from ..supervision import INVALID_COORD as INVALID
from .collect import reserved_reason
from .common import PairDataset, read_gray, resize_pad
from .constants import EVALUATION_SETS, MAX_CORR
from .homography import list_images
from ...progress import progress

logger = logging.getLogger(__name__)

LABEL_FORMAT = 1


def check_not_reserved(folder: Path) -> None:
    """Raise when ``folder`` is a reserved evaluation set (by name) or one of this project's pose sets."""
    reason = reserved_reason(folder.resolve(), exclude=EVALUATION_SETS)
    if reason:
        raise ValueError(f"{folder}: {reason}: reserved for evaluation, never used for training")


def pair_id(path0: Path, path1: Path) -> str:
    """The label file stem of a pair of (resolved) image paths."""
    return hashlib.sha1(f"{path0}\n{path1}".encode()).hexdigest()[:16]


def make_pairs(names: Sequence[Path], window: int | None) -> list[tuple[Path, Path]]:
    """All pairs of a folder (``window`` None) or each image with its ``window`` successors."""
    n = len(names)
    return [(names[i], names[j]) for i in range(n) for j in range(i + 1, n if window is None else min(n, i + 1 + window))]


def verify(k0: np.ndarray, k1: np.ndarray, threshold: float, seed: int = 0) -> np.ndarray:
    """Inlier mask of a fundamental matrix fitted by MAGSAC++ (all False below 8 matches)."""
    if len(k0) < 8:
        return np.zeros(len(k0), bool)
    cv2.setRNGSeed(seed)
    try:
        F, mask = cv2.findFundamentalMat(k0.astype(np.float64), k1.astype(np.float64), cv2.USAC_MAGSAC, threshold,
                                         0.9999, 10000)
    except cv2.error:  # OpenCV 5's USAC can fail an assertion on some match sets (seen on an LLFF pair): no model
        return np.zeros(len(k0), bool)
    if F is None or mask is None:
        return np.zeros(len(k0), bool)
    return mask.ravel().astype(bool)


def label(images: Sequence[str | Path], out: str | Path, teacher: str = "disk_lg", window: int | None = None,
          resize_max: int = 1024, ransac_px: float = 1.0, min_inliers: int = 60, min_ratio: float = 0.3,
          max_pairs_per_folder: int | None = None, max_keypoints: int | None = None) -> dict[str, Any]:
    """Label every pair of every folder in ``images`` with ``teacher``; returns the manifest.

    ``max_keypoints`` (default: the teacher's own, 2048) bounds the teacher's keypoints per image:
    LightGlue's attention grows with its square, so 1024 at ``resize_max`` 640 labels a pair about
    four times faster on a CPU than 2048 at 1024, still with far more correspondences than a
    320 px training image has coarse cells."""
    from ... import matchers

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    folders = [Path(f) for f in images]
    for f in folders:
        if not f.is_dir():
            raise FileNotFoundError(f"Image folder not found: {f}")
        check_not_reserved(f)
    manifest_path = out / "manifest.json"
    settings = {"teacher": teacher, "resize_max": resize_max, "ransac_px": ransac_px, "min_inliers": min_inliers,
                "min_ratio": min_ratio, "format": LABEL_FORMAT}
    if max_keypoints is not None:  # only when set, so that label folders made before it still match
        settings["max_keypoints"] = int(max_keypoints)
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    if manifest:  # folders written before the window left the settings carry it there
        old = dict(manifest.get("settings") or {})
        if "window" in old:
            manifest.setdefault("runs", []).insert(0, {"folders": None, "window": old.pop("window")})
        if old != settings:
            raise ValueError(f"{out} holds labels made with other settings ({old}); use another --out")
    matcher = matchers.load(teacher, resize_max=resize_max,
                            **({} if max_keypoints is None else {"max_keypoints": int(max_keypoints)}))
    manifest.update(settings=settings, teacher_weights_sha256=matcher.weights_sha256)
    manifest.setdefault("runs", []).append({"folders": [str(f.resolve()) for f in folders], "window": window})
    manifest.setdefault("pairs", {})
    manifest.setdefault("rejected", {})
    todo = []
    for f in folders:
        pairs = make_pairs(list_images(f), window)[:max_pairs_per_folder]
        todo += [(p0.resolve(), p1.resolve()) for p0, p1 in pairs]
    todo = [p for p in todo if pair_id(*p) not in manifest["pairs"] and pair_id(*p) not in manifest["rejected"]]
    logger.info("%d pairs to label with %s (%d labelled, %d rejected before)", len(todo), teacher,
                len(manifest["pairs"]), len(manifest["rejected"]))

    def save_manifest() -> None:
        hio.write_json_atomic(manifest_path, manifest)

    last = time.monotonic()
    for p0, p1 in progress(todo, desc=f"labelling ({teacher})", unit="pair"):
        pid = pair_id(p0, p1)
        try:
            im0, im1 = read_image(p0, grayscale=False), read_image(p1, grayscale=False)
        except Exception as err:  # unreadable file: say so, keep going
            manifest["rejected"][pid] = {"image0": str(p0), "image1": str(p1), "why": f"unreadable: {err}"}
            continue
        res = matcher.match(im0, im1)
        scale = max(max(im0.shape[:2]), max(im1.shape[:2])) / resize_max
        inl = verify(res["keypoints0"], res["keypoints1"], ransac_px * max(scale, 1.0))
        n, k = len(inl), int(inl.sum())
        entry = {"image0": str(p0), "image1": str(p1), "matches": n, "inliers": k}
        if k < min_inliers or k < min_ratio * max(n, 1):
            manifest["rejected"][pid] = {**entry, "why": f"{k} of {n} matches verified"}
        else:
            arrays = {"keypoints0": res["keypoints0"][inl], "keypoints1": res["keypoints1"][inl],
                      "scores": res["scores"][inl]}
            with hio.atomic_path(out / f"{pid}.npz") as tmp, open(tmp, "wb") as f:
                np.savez(f, **arrays)
            manifest["pairs"][pid] = entry
        if time.monotonic() - last > 30:
            save_manifest()
            last = time.monotonic()
    save_manifest()
    logger.info("%d labelled pairs, %d rejected, in %s", len(manifest["pairs"]), len(manifest["rejected"]), out)
    return manifest


class TeacherPairs(PairDataset):
    """Teacher-labelled real pairs (see module docstring); the two images may be swapped (``swap``)."""

    def __init__(self, labels: str | Path, img_resize: int = 320, df: int = 8, pad_to: int | None = None,
                 swap: float = 0.5, min_corr: int = 30, dataset_name: str = "teacher"):
        self.root = Path(labels)
        manifest = json.loads((self.root / "manifest.json").read_text())
        self.pairs = [(pid, e) for pid, e in sorted(manifest["pairs"].items()) if e["inliers"] >= min_corr]
        # both images padded to one square: the network pads a pair to a common size
        self.img_resize, self.df, self.swap = img_resize, df, swap
        self.pad_to = img_resize if pad_to is None else pad_to
        self.dataset_name = dataset_name
        self.teacher = manifest["settings"]["teacher"]

    def __len__(self) -> int:
        return len(self.pairs)

    def get(self, index: int, seed: int) -> dict[str, Any]:
        pid, entry = self.pairs[index]
        rng = np.random.default_rng(seed)
        with np.load(self.root / f"{pid}.npz") as z:
            k0, k1 = z["keypoints0"].astype(np.float64), z["keypoints1"].astype(np.float64)
        names = [entry["image0"], entry["image1"]]
        if rng.random() < self.swap:
            names, (k0, k1) = names[::-1], (k1, k0)
        out: dict[str, Any] = {"dataset_name": self.dataset_name, "pair_names": tuple(names),
                               "views_fixed": True}  # no pixel augmentation: stem maps cacheable
        for i, (name, k) in enumerate(zip(names, (k0, k1))):
            image, mask, scale = resize_pad(read_gray(name), self.img_resize, self.df, self.pad_to)
            out[f"image{i}"], out[f"mask{i}"], out[f"scale{i}"] = image, mask, scale
            out[f"_k{i}"] = (k + 0.5) / scale.numpy().astype(np.float64) - 0.5  # hloc frame, resized
        keep = rng.permutation(len(k0))[:MAX_CORR]
        for i in (0, 1):
            corr = torch.full((MAX_CORR, 2), INVALID, dtype=torch.float32)
            corr[:len(keep)] = torch.from_numpy(out.pop(f"_k{i}")[keep]).float()
            out[f"corr{i}"] = corr
        return out


def cli(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m sgformer_hloc.train.data.teacher",
                                     description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--images", nargs="+", required=True, help="image folders (pairs are formed inside each)")
    parser.add_argument("--out", type=Path, required=True, help="labels folder (manifest.json + one .npz per pair)")
    parser.add_argument("--teacher", default="disk_lg", help="matcher spec of the teacher (disk_lg or aliked_lg)")
    parser.add_argument("--window", type=int, default=None, help="pair each image with its K next ones only "
                        "(sequences); default: all pairs of a folder")
    parser.add_argument("--resize-max", type=parse_resize_max, default=1024,
                        help=f"given to the teacher: {RESIZE_MAX_HELP} (default: 1024)")
    parser.add_argument("--ransac-px", type=float, default=1.0, help="epipolar threshold at the teacher's resolution")
    parser.add_argument("--min-inliers", type=int, default=60, help="pairs with fewer verified matches are rejected")
    parser.add_argument("--min-ratio", type=float, default=0.3, help="minimum inlier ratio of a kept pair")
    parser.add_argument("--max-pairs-per-folder", type=int, default=None, help="cap per folder (default: none)")
    parser.add_argument("--max-keypoints", type=int, default=None,
                        help="teacher keypoints per image (default: the teacher's own, 2048)")
    parser.add_argument("--quiet", action="store_true", help="warnings only")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return label(args.images, args.out, args.teacher, args.window, args.resize_max, args.ransac_px,
                 args.min_inliers, args.min_ratio, args.max_pairs_per_folder, args.max_keypoints)


if __name__ == "__main__":
    cli()
