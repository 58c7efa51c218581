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
covisibility clustering and the inlier rule; the submission
``Aachen-v1.x_<matcher>_<retrieval>.txt`` (retrieval count used) is validated (every query once,
unit quaternions, file names only). Failed queries are counted and listed in the log and
``*_report.json``, and written with the best retrieved image's pose only with ``fill_failed``.

Posed scenes (``docs/localization_posed.md``): :func:`posed_to_aachen` writes one in the v1.1
layout (every second view by sorted name a db image, :func:`split_posed_views`; the true query
poses aside in ``ground_truth/``), :func:`score` / :func:`score_submission` score a submission
against them (per-query errors, recall, medians, failures; position thresholds scaled by
:func:`scene_size` / :data:`SCENE_SIZE_REFERENCE_M` for scenes in arbitrary units).

Moved here from ``pipelines/aachen.py``, which keeps the job's ``main`` and ``cli``.
"""

from __future__ import annotations

import json
import logging
import re
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from . import datasets
from . import geometry as geo
from . import io as hio
from . import localization
from .errors import DatasetError, LocalizationError
from .metrics import write_pose_file
from .matching import MatchingSetup, matching_setup
# the scorer lives in .submissions; its names stay importable from here, where the posed-scene
# docs (docs/localization_posed.md) name them
from .submissions import (SCENE_SIZE_REFERENCE_M, recall_table, scaled_thresholds,  # noqa: F401
                          scene_size, score_submission, submission_labels)
#: the scorer's table under its former name: the one recall table (:func:`submissions.recall_table`)
score_table = recall_table

logger = logging.getLogger(__name__)

V11_MODEL = "3D-models/aachen_v_1_1"
V10_NVM = "3D-models/aachen_cvpr2018_db.nvm"
V10_INTRINSICS = "3D-models/database_intrinsics.txt"
QUERY_GLOB = "queries/*_time_queries_with_intrinsics.txt"
#: Where :func:`posed_to_aachen` writes the true query poses (submission format) and the facts of
#: the conversion: outside ``queries/`` and ``3D-models/``, so the aachen job never reads them.
POSED_GROUND_TRUTH = "ground_truth/query_poses.txt"
POSED_CONVERSION = "ground_truth/conversion.json"
POSED_QUERY_FOLDER = "query/day/posed"
#: the stamp of :func:`posed_to_aachen`'s output folders (``overwrite`` replaces only those)
POSED_JOB = "posed_to_aachen"
UNITS = ("metric", "arbitrary")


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
    """(width, height) of an image file; an unreadable one is a :class:`DatasetError` naming it."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            im.load()  # decoded: the header alone would pass a truncated body
            return im.size
    except ImportError:  # pragma: no cover - PIL ships with matplotlib
        from sgformer_hloc.images import read_image

        h, w = read_image(path).shape[:2]
        return w, h
    except (OSError, SyntaxError, ValueError) as err:  # PIL's UnidentifiedImageError is an OSError
        raise DatasetError(f"{path}: not a readable image ({type(err).__name__}: {err})") from None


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
# A posed scene in the Aachen v1.1 layout
# =============================================================================================
def split_posed_views(names: Sequence[str]) -> tuple[list[str], list[str]]:
    """The split rule of :func:`posed_to_aachen`: the views sorted by name, the 1st, 3rd, 5th ...
    (even positions) are database images, the 2nd, 4th ... are queries. On a video sequence every
    query then has db neighbours on both sides."""
    order = sorted(names)
    return order[0::2], order[1::2]


def posed_to_aachen(scene: str | Path, out: str | Path, units: str = "arbitrary",
                    link: bool = False, overwrite: bool = False) -> dict:
    """Write a posed scene (:func:`sgformer_hloc.datasets.read_posed_cameras`: ``images/``,
    ``cameras.txt``) as an Aachen v1.1-layout dataset in ``out``:

    - ``images_upright/db/<name>`` (database views, :func:`split_posed_views`) and
      ``images_upright/query/day/posed/<name>`` (queries), copied (``link``: symbolic links);
    - ``3D-models/aachen_v_1_1/``: a COLMAP model of the db views with their true poses and no 3D
      points, text (``*.txt``), or binary (``*.bin``) when a db name holds whitespace (the text
      format cuts a name at its first space) (one PINHOLE camera per image, principal point
      in COLMAP's pixel frame: the posed format's OpenCV cx, cy + 0.5);
    - ``queries/day_time_queries_with_intrinsics.txt`` (``name PINHOLE W H fx fy cx cy``);
    - ``ground_truth/query_poses.txt``: the true query poses (``basename qw qx qy qz tx ty tz``,
      world-to-camera), and ``ground_truth/conversion.json`` (split, ``units``, source). The aachen
      job never reads ``ground_truth/``; the score_localization job (and ``--ground-truth``) do.

    ``units``: ``metric`` when the poses are in metres (hololens_room), ``arbitrary`` otherwise
    (fox, any SfM scene: the scorer then scales the position thresholds by the scene's size).
    Views whose image file is missing are skipped (logged). Returns the conversion facts."""
    scene, out = Path(scene), Path(out)
    if units not in UNITS:
        raise DatasetError(f"units must be one of {UNITS}, not {units!r}")
    if not datasets.is_posed_scene(scene):
        raise DatasetError(f"{scene} is not a posed scene (needs {datasets.POSED_IMAGES}/, "
                           f"{datasets.POSED_CAMERAS} and {datasets.POSED_PAIRS})")
    cams = datasets.read_posed_cameras(scene / datasets.POSED_CAMERAS)
    image_dir = scene / datasets.POSED_IMAGES
    missing = sorted(n for n in cams if not (image_dir / n).is_file())
    if missing:
        logger.warning("%d views of %s have no image and are skipped: %s", len(missing), scene, missing[:5])
    names = [n for n in cams if n not in set(missing)]
    base = {}
    for n in names:
        if base.setdefault(Path(n).name, n) != n:
            raise DatasetError(f"{scene}: {base[Path(n).name]} and {n} share a file name (the "
                               "submission names queries by file name)")
    db, queries = split_posed_views(names)
    if len(db) < 2 or not queries:
        raise DatasetError(f"{scene}: {len(names)} views with images; the split needs at least 3")
    hio.check_output_folder(out, {"--scene": scene})
    hio.prepare_output_folder(out, POSED_JOB, overwrite, remove=False)
    sizes = {n: _image_size(image_dir / n) for n in names}  # every image read before anything is written
    hio.prepare_output_folder(out, POSED_JOB, overwrite)
    try:
        return _write_posed_dataset(scene, out, cams, db, queries, sizes, missing, units, link)
    except BaseException:  # an interrupted conversion leaves nothing that blocks the next one
        shutil.rmtree(out, ignore_errors=True)
        raise


def _write_posed_dataset(scene: Path, out: Path, cams: Mapping, db: list[str], queries: list[str],
                         sizes: Mapping[str, tuple[int, int]], missing: list[str], units: str,
                         link: bool) -> dict:
    """The files of :func:`posed_to_aachen` (its checks done), the stamp first."""
    hio.write_stamp(out, POSED_JOB)
    image_dir = scene / datasets.POSED_IMAGES
    images_out = out / "images_upright"
    rel = {n: f"db/{n}" for n in db} | {n: f"{POSED_QUERY_FOLDER}/{n}" for n in queries}
    for n in db + queries:
        dst = images_out / rel[n]
        dst.parent.mkdir(parents=True, exist_ok=True)
        if link:
            dst.symlink_to((image_dir / n).resolve())
        else:
            shutil.copy2(image_dir / n, dst)

    def pinhole(n: str) -> pycolmap.Camera:
        K = cams[n][0]
        w, h = sizes[n]
        return pycolmap.Camera(model="PINHOLE", width=w, height=h,
                               params=np.array([K[0, 0], K[1, 1], K[0, 2] + geo.HLOC_TO_COLMAP,
                                                K[1, 2] + geo.HLOC_TO_COLMAP]))

    rec = pycolmap.Reconstruction()
    for idx, n in enumerate(db, 1):
        cam = pinhole(n)
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height,
                                                        params=np.asarray(cam.params), camera_id=idx))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=rel[n], camera_id=idx, image_id=idx),
                                         pycolmap.Rigid3d(cams[n][1][:3]))
    model_dir = out / V11_MODEL
    model_dir.mkdir(parents=True, exist_ok=True)
    if any(any(c.isspace() for c in n) for n in db):  # COLMAP's text model cuts names at a space
        rec.write_binary(str(model_dir))
    else:
        rec.write_text(str(model_dir))
    lines = []
    for n in queries:
        cam = pinhole(n)
        lines.append(" ".join([hio.quote_name(rel[n]), "PINHOLE", str(cam.width), str(cam.height)]
                              + [f"{v:.10g}" for v in cam.params]))
    qfile = out / "queries" / "day_time_queries_with_intrinsics.txt"
    qfile.parent.mkdir(parents=True, exist_ok=True)
    hio.write_text_atomic(qfile, "\n".join(lines) + "\n")
    gt = write_pose_file(out / POSED_GROUND_TRUTH, {Path(n).name: cams[n][1] for n in queries})
    source = scene / "SOURCE.txt"
    facts = {"scene": str(scene), "scene_name": scene.name, "units": units,
             "split": "views sorted by name: even positions (1st, 3rd, ...) db, odd positions queries",
             "num_db": len(db), "num_queries": len(queries), "skipped_without_image": missing,
             "db": [rel[n] for n in db], "queries": [rel[n] for n in queries],
             "ground_truth": str(gt), "query_list": str(qfile), "model": str(model_dir),
             "source": source.read_text(encoding="utf-8") if source.is_file() else None}
    hio.write_json_atomic(out / POSED_CONVERSION, facts)
    logger.info("Posed scene %s -> %s: %d db images (model without points), %d day queries, true "
                "query poses in %s (units: %s).", scene, out, len(db), len(queries), gt, units)
    return {**facts, "root": out, "images": images_out, "queries_file": qfile}


def read_conversion(dataset: str | Path) -> dict | None:
    """The ``ground_truth/conversion.json`` that :func:`posed_to_aachen` wrote, or None."""
    path = Path(dataset) / POSED_CONVERSION
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None


# =============================================================================================
# Scoring a submission of an Aachen-layout dataset (the scorer itself: .submissions)
# =============================================================================================
def score(submission: str | Path, dataset: str | Path | None = None, ground_truth: str | Path | None = None,
          queries: str | Path | Sequence[str | Path] | None = None, units: str = "auto",
          thresholds: str | Sequence[tuple[float, float]] = "aachen", size: float | None = None,
          report: str | Path | None = None) -> dict:
    """Score a submission of an Aachen-layout ``dataset`` against its true query poses
    (:func:`score_submission`). Defaults from ``dataset``: the true poses
    ``ground_truth/query_poses.txt`` (:func:`posed_to_aachen`; else the rendered world's
    ``queries/ground_truth_poses.txt``), the query lists, the units of ``conversion.json``
    (``auto``; metric without one) and, for arbitrary units, the scene size of the db cameras of
    the v1.1 model (:func:`scene_size`)."""
    dataset = Path(dataset) if dataset is not None else None
    if ground_truth is None:
        if dataset is None:
            raise LocalizationError("Scoring needs --ground-truth or --dataset")
        ground_truth = next((dataset / p for p in (POSED_GROUND_TRUTH, "queries/ground_truth_poses.txt")
                             if (dataset / p).is_file()), None)
        if ground_truth is None:
            raise LocalizationError(f"{dataset} has no true query poses ({POSED_GROUND_TRUTH} or "
                                    "queries/ground_truth_poses.txt); pass --ground-truth")
    if queries is None and dataset is not None and sorted(dataset.glob(QUERY_GLOB)):
        queries = str(dataset / QUERY_GLOB)
    q = localization.read_queries(queries) if queries is not None else None
    if units == "auto":
        facts = read_conversion(dataset) if dataset is not None else None
        units = facts["units"] if facts else "metric"
    if size is None and dataset is not None and (dataset / V11_MODEL).is_dir():
        size = scene_size(localization.load_model(dataset / V11_MODEL))
    if units == "arbitrary" and size is None:
        raise LocalizationError(f"Arbitrary units need the scene size: --dataset with a {V11_MODEL}/ "
                                "model, or --scene-size")
    out = score_submission(submission, ground_truth, q, thresholds, units, size, report)
    out["ground_truth"] = str(ground_truth)
    return out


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
    setup = setup or matching_setup(matcher, "sgformer_aachen", weights, preset)
    label = re.sub(r"[^A-Za-z0-9@.+_-]+", "_", setup.label)
    # {retrieval}: the retrieval with the counts used (localization.retrieval_tag), e.g. vlad25
    # when --num-retrieved 50 meets 25 db images; the report's settings give both counts
    results_name = f"Aachen-v{version}_{label}_{{retrieval}}"
    report = localization.localize(reference, image_dir, str(dataset / QUERY_GLOB), outputs, query_pairs,
                                   num_covis=num_covis, num_loc=num_loc, retrieval_method=retrieval_method,
                                   num_retrieved=num_retrieved, ransac_thresh=ransac_thresh,
                                   covisibility_clustering=covisibility_clustering, fill_failed=fill_failed,
                                   ground_truth=ground_truth, thresholds=thresholds, seed=seed,
                                   results_name=results_name, overwrite=overwrite, setup=setup, **kwargs)
    report["version"] = version
    return report
