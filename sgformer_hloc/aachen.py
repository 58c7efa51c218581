"""Aachen Day-Night v1.0 / v1.1: dataset layout, the v1.0 NVM model as a COLMAP model, and the flow
of the aachen job (:func:`localize`: reference model, localization and the submission file).

Dataset layouts (``notes/hloc-interop.md`` section 3.1; :func:`detect_version` tells them apart):

- **v1.1**: ``images_upright/`` (db, query, sequences), ``3D-models/aachen_v_1_1/`` (COLMAP model),
  ``queries/*_time_queries_with_intrinsics.txt``;
- **v1.0**: ``images_upright/``, ``3D-models/aachen_cvpr2018_db.nvm`` and
  ``3D-models/database_intrinsics.txt`` (``name MODEL W H params``), ``queries/...``. The NVM is
  converted to a COLMAP model with pycolmap (``<outputs>/sfm_nvm``, :func:`colmap_from_nvm`).
  Without the intrinsics file every db image gets a SIMPLE_RADIAL camera from the NVM focal
  length, the image size (read from the file) with the principal point at its centre, and
  ``k = -r`` (the first-order inverse of the NVM's radial undistortion), with a warning. A NVM
  holding several models keeps the largest (warning naming the dropped images). NVM 2D
  measurements only give covisibility (the triangulation replaces them), as in hloc's
  ``colmap_from_nvm``.

Then :func:`sgformer_hloc.localization.localize` does the work (one implementation): db pairs from
covisibility (``num_covis`` 20), dense matching (reference pass, conf ``sgformer_aachen``),
known-pose triangulation with CALIBRATED two-view geometries (pycolmap 4.2.1), query pairs from
``query_pairs``, else the first ``pairs-query-netvlad*.txt`` found in the dataset folder (or its
``pairs/``; :func:`find_query_pairs`), else the built-in retrieval; localization with
``estimate_and_refine_absolute_pose`` (``ransac_thresh`` 12 px, seeded) and optional
covisibility clustering; the submission ``Aachen-v1.x_<matcher>_<retrieval>.txt`` is validated
(every query once, unit quaternions, file names only). Failed queries are counted and listed in
the log and ``*_report.json``, and written with the best retrieved image's pose only with
``fill_failed``.

Moved here from ``pipelines/aachen.py``, which keeps the job's ``main`` and ``cli``.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from . import geometry as geo
from . import localization
from .errors import LocalizationError
from .matching import MatchingSetup, matching_setup

logger = logging.getLogger(__name__)

V11_MODEL = "3D-models/aachen_v_1_1"
V10_NVM = "3D-models/aachen_cvpr2018_db.nvm"
V10_INTRINSICS = "3D-models/database_intrinsics.txt"
QUERY_GLOB = "queries/*_time_queries_with_intrinsics.txt"


class AachenLayoutError(LocalizationError):
    """A dataset folder that is not in an Aachen-Day-Night layout."""


# =============================================================================================
# Layout
# =============================================================================================
def _listing(root: Path, depth: int = 2) -> str:
    if not root.is_dir():
        return "(missing)"
    items = []
    for p in sorted(root.iterdir())[:20]:
        items.append(p.name + ("/" if p.is_dir() else ""))
        if p.is_dir() and depth > 1:
            items.extend(f"{p.name}/{q.name}{'/' if q.is_dir() else ''}" for q in sorted(p.iterdir())[:8])
    return ", ".join(items) or "(empty)"


def detect_version(dataset: Path, version: str = "auto") -> str:
    """``"1.1"`` or ``"1.0"`` from the folder's contents; a folder in another layout raises
    :class:`AachenLayoutError` saying what is expected and what is there."""
    dataset = Path(dataset)
    expected = (f"expected {dataset}/images_upright/, {dataset}/{QUERY_GLOB} and either "
                f"{dataset}/{V11_MODEL}/ (v1.1) or {dataset}/{V10_NVM} (v1.0)")
    if not dataset.is_dir():
        raise AachenLayoutError(f"Dataset folder not found: {dataset} ({expected})")
    missing = []
    if not (dataset / "images_upright").is_dir():
        missing.append("images_upright/")
    if not sorted(dataset.glob(QUERY_GLOB)):
        missing.append(QUERY_GLOB)
    has11, has10 = (dataset / V11_MODEL).is_dir(), (dataset / V10_NVM).is_file()
    if version == "1.1" and not has11:
        missing.append(V11_MODEL + "/")
    elif version == "1.0" and not has10:
        missing.append(V10_NVM)
    elif version == "auto" and not (has11 or has10):
        missing.append(f"{V11_MODEL}/ or {V10_NVM}")
    if missing:
        raise AachenLayoutError(f"{dataset} is not an Aachen-Day-Night dataset folder: missing "
                                f"{', '.join(missing)} ({expected}). Found: {_listing(dataset)}")
    if version != "auto":
        return version
    return "1.1" if has11 else "1.0"


def find_query_pairs(dataset: Path) -> Path | None:
    """The retrieval pairs hloc ships (``pairs-query-netvlad<k>.txt``) in the dataset folder or
    its ``pairs/`` subfolders; with several, the largest k (hloc's pipelines use 50)."""
    hits = sorted(dataset.glob("pairs-query-netvlad*.txt")) + sorted(dataset.glob("pairs/**/pairs-query-netvlad*.txt"))

    def k(path: Path) -> int:
        m = re.search(r"netvlad(\d+)", path.name)
        return int(m.group(1)) if m else 0

    return max(hits, key=k) if hits else None


# =============================================================================================
# NVM -> COLMAP
# =============================================================================================
@dataclass
class NvmCamera:
    """One camera line of a NVM file."""

    name: str
    focal: float
    qvec: np.ndarray  # world-to-camera rotation (qw, qx, qy, qz)
    center: np.ndarray
    radial: float


@dataclass
class NvmModel:
    """One model of a NVM file: cameras and points ``(xyz, rgb, [(image, feature, x, y), ...])``."""

    cameras: list[NvmCamera]
    points: list[tuple[np.ndarray, np.ndarray, list[tuple[int, int, float, float]]]]


def read_nvm(path: Path) -> list[NvmModel]:
    """All models of a NVM_V3 file (VisualSfM). Camera lines ``name f qw qx qy qz cx cy cz r 0``;
    point lines ``x y z r g b n (image feature x y)*n`` with image indices local to the model.
    Malformed files raise :class:`AachenLayoutError` naming the line."""
    tokens: list[tuple[int, list[str]]] = []
    for lineno, raw in enumerate(Path(path).read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        parts = raw.split()
        if parts:
            tokens.append((lineno, parts))
    if not tokens or tokens[0][1][0] != "NVM_V3":
        raise AachenLayoutError(f"{path}: not a NVM_V3 file (first line {tokens[0][1][:3] if tokens else 'empty'})")
    i = 1
    if i < len(tokens) and tokens[i][1][0].startswith("FixedK"):
        i += 1
    models: list[NvmModel] = []

    def count(i: int) -> int:
        lineno, parts = tokens[i]
        if len(parts) != 1 or not parts[0].isdigit():
            raise AachenLayoutError(f"{path}:{lineno}: expected a count, got {' '.join(parts)[:80]!r}")
        return int(parts[0])

    while i < len(tokens):
        if len(tokens[i][1]) != 1 or not tokens[i][1][0].isdigit():
            break  # e.g. the PLY section after the models
        n_cams = count(i)
        i += 1
        if n_cams == 0:
            break
        cams = []
        for _ in range(n_cams):
            if i >= len(tokens):
                raise AachenLayoutError(f"{path}: ends inside the camera list")
            lineno, parts = tokens[i]
            try:
                cams.append(NvmCamera(parts[0], float(parts[1]), np.array(parts[2:6], float),
                                      np.array(parts[6:9], float), float(parts[9])))
            except (IndexError, ValueError):
                raise AachenLayoutError(f"{path}:{lineno}: bad camera line (expected 'name f qw qx qy "
                                        f"qz cx cy cz r 0'): {' '.join(parts)[:120]!r}") from None
            i += 1
        n_pts = count(i) if i < len(tokens) else 0
        i += 1
        points = []
        for _ in range(n_pts):
            if i >= len(tokens):
                raise AachenLayoutError(f"{path}: ends inside the point list")
            lineno, parts = tokens[i]
            try:
                xyz, rgb, n = np.array(parts[0:3], float), np.array(parts[3:6], int), int(parts[6])
                meas = [(int(parts[7 + 4 * k]), int(parts[8 + 4 * k]), float(parts[9 + 4 * k]),
                         float(parts[10 + 4 * k])) for k in range(n)]
            except (IndexError, ValueError):
                raise AachenLayoutError(f"{path}:{lineno}: bad point line") from None
            bad = [m[0] for m in meas if not 0 <= m[0] < n_cams]
            if bad:
                raise AachenLayoutError(f"{path}:{lineno}: point observed in image index {bad[0]}, "
                                        f"but the model has {n_cams} cameras")
            points.append((xyz, rgb, meas))
            i += 1
        models.append(NvmModel(cams, points))
    if not models:
        raise AachenLayoutError(f"{path}: no model")
    return models


def read_intrinsics(path: Path) -> dict[str, pycolmap.Camera]:
    """``name MODEL W H params...`` lines (hloc's ``database_intrinsics.txt``)."""
    return localization.read_queries(path).cameras


def _image_size(path: Path) -> tuple[int, int]:
    try:
        from PIL import Image

        with Image.open(path) as im:
            return im.size
    except ImportError:  # pragma: no cover - PIL ships with matplotlib
        from sgformer_hloc.images import read_image

        h, w = read_image(path).shape[:2]
        return w, h


def colmap_from_nvm(nvm: Path, image_dir: Path, output: Path, intrinsics: Path | None = None
                    ) -> pycolmap.Reconstruction:
    """Convert a NVM model to a COLMAP model in ``output`` (binary). Camera ``i`` = image ``i``
    (ids from 1 in NVM order); ``t = -R(q) c``."""
    models = read_nvm(nvm)
    model = max(models, key=lambda m: len(m.cameras))
    if len(models) > 1:
        dropped = [c.name for m in models if m is not model for c in m.cameras]
        logger.warning("%s holds %d models; keeping the largest (%d images), dropping %d images of "
                       "the others: %s", nvm, len(models), len(model.cameras), len(dropped), dropped[:10])
    missing = [c.name for c in model.cameras if not (image_dir / c.name).is_file()]
    if missing:
        raise AachenLayoutError(f"{len(missing)} images of {nvm} are missing in {image_dir}: "
                                f"{missing[:10]}{' ...' if len(missing) > 10 else ''}")
    if intrinsics is not None:
        cams = read_intrinsics(intrinsics)
        absent = [c.name for c in model.cameras if c.name not in cams]
        if absent:
            raise AachenLayoutError(f"{intrinsics} has no intrinsics for {len(absent)} images of "
                                    f"{nvm}: {absent[:10]}")
    else:
        logger.warning("No %s: SIMPLE_RADIAL cameras from the NVM focal lengths, the image sizes "
                       "(principal point at the centre) and k = -r (first-order inverse of the NVM "
                       "radial distortion).", Path(nvm).parent / Path(V10_INTRINSICS).name)
        cams = {}
        for c in model.cameras:
            w, h = _image_size(image_dir / c.name)
            cams[c.name] = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h,
                                           params=np.array([c.focal, w / 2.0, h / 2.0, -c.radial]))
    # 2D observations per image (compact indices; NVM feature ids are not needed)
    obs: list[list[tuple[float, float]]] = [[] for _ in model.cameras]
    tracks = []
    for xyz, rgb, meas in model.points:
        elements = []
        for img, _feat, x, y in meas:
            elements.append((img, len(obs[img])))
            obs[img].append((x, y))
        tracks.append((xyz, rgb, elements))
    rec = pycolmap.Reconstruction()
    for idx, c in enumerate(model.cameras):
        cam = cams[c.name]
        camera = pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height,
                                 params=np.asarray(cam.params), camera_id=idx + 1)
        rec.add_camera_with_trivial_rig(camera)
        kps = np.asarray(obs[idx], np.float64).reshape(-1, 2)
        image = pycolmap.Image(name=c.name, keypoints=kps, camera_id=idx + 1, image_id=idx + 1)
        R = geo.qvec_to_rotmat(c.qvec)
        T = np.concatenate([R, (-R @ c.center)[:, None]], 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(T))
    for xyz, rgb, elements in tracks:
        track = pycolmap.Track([pycolmap.TrackElement(img + 1, k) for img, k in elements])
        rec.add_point3D(xyz, track, np.clip(rgb, 0, 255).astype(np.uint8))
    output.mkdir(parents=True, exist_ok=True)
    rec.write(str(output))
    logger.info("Converted %s: %d images, %d points -> %s", nvm, rec.num_images(), rec.num_points3D(), output)
    return rec


# =============================================================================================
# The aachen flow
# =============================================================================================
def localize(dataset: str | Path, outputs: str | Path, version: str = "auto", matcher: str = "sgformer",
             weights: str | Path | None = "demo", preset: str | None = None, num_covis: int = 20,
             query_pairs: str | Path | None = None, num_loc: int | None = None,
             retrieval_method: str = "vlad", num_retrieved: int = 50, ransac_thresh: float = 12.0,
             covisibility_clustering: bool = False, fill_failed: bool = False,
             ground_truth: str | Path | None = None,
             thresholds: str | Sequence[tuple[float, float]] = "aachen", seed: int = 0,
             overwrite: bool = False, setup: MatchingSetup | None = None, **kwargs) -> dict:
    """The aachen job: the reference model of the dataset's version (v1.0: converted from the NVM,
    reused while the NVM and intrinsics files are unchanged), the query pairs, then
    :func:`sgformer_hloc.localization.localize` (``kwargs`` go to it); returns its report plus
    ``version``."""
    dataset, outputs = Path(dataset), Path(outputs)
    version = detect_version(dataset, version)
    image_dir = dataset / "images_upright"
    outputs.mkdir(parents=True, exist_ok=True)
    if version == "1.1":
        reference = dataset / V11_MODEL
    else:
        reference = outputs / "sfm_nvm"
        intrinsics = dataset / V10_INTRINSICS
        nvm_files = [dataset / V10_NVM] + ([intrinsics] if intrinsics.is_file() else [])
        stamp = "\n".join(f"{p.name} {p.stat().st_size} {p.stat().st_mtime_ns}" for p in nvm_files)
        marker = reference / "nvm.stamp"
        if overwrite or not marker.is_file() or marker.read_text() != stamp:
            colmap_from_nvm(dataset / V10_NVM, image_dir, reference,
                            intrinsics if intrinsics.is_file() else None)
            marker.write_text(stamp)
        else:
            logger.info("Reusing the converted NVM model %s.", reference)
    if query_pairs is None:
        query_pairs = find_query_pairs(dataset)
        if query_pairs is not None:
            logger.info("Query pairs: %s (found in the dataset folder).", query_pairs)
    if query_pairs is not None:
        m = re.search(r"pairs-query-(.+)\.txt$", Path(query_pairs).name)
        tag = m.group(1) if m else Path(query_pairs).stem
        tag += f"-top{num_loc}" if num_loc else ""
    else:
        tag = f"{retrieval_method}{num_retrieved}"
    setup = setup or matching_setup(matcher, "sgformer_aachen", weights, preset)
    label = re.sub(r"[^A-Za-z0-9@.+_-]+", "_", setup.label)
    results_name = f"Aachen-v{version}_{label}_{tag}"
    report = localization.localize(reference, image_dir, str(dataset / QUERY_GLOB), outputs, query_pairs,
                                   num_covis=num_covis, num_loc=num_loc, retrieval_method=retrieval_method,
                                   num_retrieved=num_retrieved, ransac_thresh=ransac_thresh,
                                   covisibility_clustering=covisibility_clustering, fill_failed=fill_failed,
                                   ground_truth=ground_truth, thresholds=thresholds, seed=seed,
                                   results_name=results_name, overwrite=overwrite, setup=setup, **kwargs)
    report["version"] = version
    return report
