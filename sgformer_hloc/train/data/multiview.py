"""Real pairs supervised by many-view models: correspondences are the observations of 3D points that
both images see in a bundle-adjusted SfM model, so no two-view teacher error enters them.

1. **Label** (``python -m sgformer_hloc.train.data.multiview --model SFM IMAGES [--model ...] --out
   LABELS``): ``SFM`` is a COLMAP model of the photos in ``IMAGES`` (the ``--outputs`` folder of
   ``pipelines.reconstruct``, or any COLMAP sparse model). Points are kept with a track of at least
   ``--min-track`` images (3: seen and adjusted in more than two views) and a mean reprojection
   error of at most ``--max-error`` px; a pair is kept with at least ``--min-common`` such points and
   an overlap (:func:`sgformer_hloc.colmap.covisibility`) in ``--overlap`` (LoFTR's MegaDepth
   training range 0.1-0.7). Written in the teacher labels' format (:mod:`.teacher`): one ``.npz``
   per pair with the two images' observations (original pixels, hloc frame) and ``manifest.json``
   (``"teacher": "multiview"``, the model's sha256 per scene, every pair's count). A rerun adds
   new models and keeps what is there.
2. **Train** (``{type: multiview, labels: LABELS, img_resize: 320}`` in ``data.train``): read by
   :class:`.teacher.TeacherPairs` as sparse coarse + fine ground truth, under the dataset name
   ``multiview``.

Refused: the reserved evaluation sets (by name, as the teacher does) and the photos of any
validation scene (``--validation``, default ``../shared/data/posed`` and ``runs/validation``: a
scene's images, or the photo folder its ``build.json`` was built from): a scene is either
validation or training, never both.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pycolmap

from ... import colmap, datasets
from ... import geometry as geo
from ... import io as hio
from ...progress import progress
from .teacher import LABEL_FORMAT, check_not_reserved, pair_id

logger = logging.getLogger(__name__)

MIN_TRACK = 3
MAX_ERROR = 1.0
MIN_COMMON = 100
OVERLAP = (0.1, 0.7)
DEFAULT_VALIDATION = ("../shared/data/posed", "runs/validation")


def validation_photo_folders(roots: Sequence[str | Path]) -> set[Path]:
    """The resolved photo folders of the validation scenes under ``roots`` (each scene's ``images/``
    and the source folder recorded in its ``build.json``)."""
    folders: set[Path] = set()
    for root in map(Path, roots):
        if not root.is_dir():
            continue
        scenes = [root] if datasets.is_posed_scene(root) else [d for d in root.iterdir() if d.is_dir()]
        for scene in scenes:
            if (scene / "images").is_dir():
                folders.add((scene / "images").resolve())
            if (scene / "build.json").is_file():
                folders.add(Path(json.loads((scene / "build.json").read_text())["images"]).resolve())
    return folders


def _model_sha256(sfm: Path) -> str:
    h = hashlib.sha256()
    for name in ("cameras.bin", "images.bin", "points3D.bin", "cameras.txt", "images.txt", "points3D.txt"):
        if (sfm / name).is_file():
            h.update((sfm / name).read_bytes())
    return h.hexdigest()


def pair_observations(rec: pycolmap.Reconstruction, id0: int, id1: int, points: set[int]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) hloc-frame pixels of the 3D points in ``points`` seen by both images, row by row."""
    def by_point(image_id: int) -> dict[int, np.ndarray]:
        return {p.point3D_id: np.asarray(p.xy) for p in rec.images[image_id].points2D
                if p.has_point3D() and p.point3D_id in points}

    o0, o1 = by_point(id0), by_point(id1)
    common = sorted(set(o0) & set(o1))
    k0 = np.array([o0[p] for p in common], np.float64).reshape(-1, 2) - geo.HLOC_TO_COLMAP
    k1 = np.array([o1[p] for p in common], np.float64).reshape(-1, 2) - geo.HLOC_TO_COLMAP
    return k0, k1


def label(models: Sequence[tuple[str | Path, str | Path]], out: str | Path, min_track: int = MIN_TRACK,
          max_error: float = MAX_ERROR, min_common: int = MIN_COMMON, overlap: Sequence[float] = OVERLAP,
          validation: Sequence[str | Path] = DEFAULT_VALIDATION) -> dict[str, Any]:
    """Label the pairs of every ``(sfm, images)`` model into ``out``; returns the manifest."""
    out = Path(out)
    settings = {"teacher": "multiview", "min_track": min_track, "max_error": max_error, "min_common": min_common,
                "overlap": list(overlap), "format": LABEL_FORMAT}
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.is_file() else {}
    if manifest and manifest.get("settings") != settings:
        raise ValueError(f"{out} holds labels made with other settings ({manifest.get('settings')}); use another --out")
    held_out = validation_photo_folders(validation)
    checked = []
    for sfm, images in models:
        sfm, images = Path(sfm), Path(images)
        if not images.is_dir():
            raise FileNotFoundError(f"Image folder not found: {images}")
        check_not_reserved(images)
        if images.resolve() in held_out:
            raise ValueError(f"{images}: the photos of a validation scene; a scene is either validation or "
                             "training, never both")
        checked.append((sfm, images))
    out.mkdir(parents=True, exist_ok=True)
    manifest.update(settings=settings)
    manifest.setdefault("pairs", {})
    manifest.setdefault("rejected", {})
    manifest.setdefault("models", {})
    for sfm, images in checked:
        rec = pycolmap.Reconstruction(str(sfm))
        seen = colmap.track_points(rec, min_track, max_error)
        ids, ov, common, _ = colmap.covisibility(rec, seen=seen)
        points = set().union(*seen.values())
        keep = np.argwhere(np.triu((common >= min_common) & (ov >= overlap[0]) & (ov <= overlap[1]), 1))
        added = 0
        for a, b in progress([tuple(map(int, k)) for k in keep], desc=f"multiview {sfm.name}", unit="pair"):
            p0, p1 = ((images / rec.images[ids[i]].name).resolve() for i in (a, b))
            pid = pair_id(p0, p1)
            if pid in manifest["pairs"]:
                continue
            k0, k1 = pair_observations(rec, ids[a], ids[b], points)
            with hio.atomic_path(out / f"{pid}.npz") as tmp, open(tmp, "wb") as f:
                np.savez(f, keypoints0=k0.astype(np.float32), keypoints1=k1.astype(np.float32),
                         scores=np.ones(len(k0), np.float32))
            manifest["pairs"][pid] = {"image0": str(p0), "image1": str(p1), "matches": len(k0), "inliers": len(k0),
                                      "overlap": float(ov[a, b]), "model": str(sfm)}
            added += 1
        manifest["models"][str(sfm)] = {"images": str(images), "sha256": _model_sha256(sfm),
                                        "registered": len(ids), "pairs": int(len(keep))}
        hio.write_json_atomic(manifest_path, manifest)
        logger.info("%s: %d registered images, %d pairs kept (%d new)", sfm, len(ids), len(keep), added)
    hio.write_json_atomic(manifest_path, manifest)
    return manifest


def cli(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m sgformer_hloc.train.data.multiview",
                                     description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--model", nargs=2, action="append", required=True, metavar=("SFM", "IMAGES"),
                        help="a COLMAP model and the photo folder it was made from (repeat for more scenes)")
    parser.add_argument("--out", type=Path, required=True, help="labels folder (manifest.json + one .npz per pair)")
    parser.add_argument("--min-track", type=int, default=MIN_TRACK, help="images that must see a kept 3D point")
    parser.add_argument("--max-error", type=float, default=MAX_ERROR, help="mean reprojection error of a kept point (px)")
    parser.add_argument("--min-common", type=int, default=MIN_COMMON, help="kept points a pair must share")
    parser.add_argument("--overlap", type=float, nargs=2, default=OVERLAP, metavar=("LO", "HI"),
                        help="covisibility range of a kept pair")
    parser.add_argument("--validation", nargs="*", default=list(DEFAULT_VALIDATION),
                        help="posed validation scenes whose photos are refused")
    parser.add_argument("--quiet", action="store_true", help="warnings only")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return label(args.model, args.out, args.min_track, args.max_error, args.min_common, args.overlap, args.validation)


if __name__ == "__main__":
    cli()
