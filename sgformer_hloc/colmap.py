"""pycolmap 4.2.1 glue: databases from hloc files, geometric verification, triangulation, 2D-3D.

The functions mirror hloc's ``triangulation`` / ``reconstruction`` / ``localize_sfm`` steps
(``notes/hloc-interop.md`` sections 3.5-3.6 and 5-6) with two fixes:

- known-pose verification writes **CALIBRATED** two-view geometries (with E and the relative pose):
  pycolmap 4.2.1 skips geometries whose config is UNDEFINED, which is what hloc writes, and then
  triangulation finds 0 points. :func:`fix_undefined_two_view_geometries` repairs a database that
  hloc wrote;
- the epipolar check uses the COLMAP frame (keypoints + 0.5) like every other COLMAP input (hloc
  passes hloc-frame keypoints to ``cam_from_img``, half a pixel off).

Keypoints in hloc files have pixel centres at integer coordinates; the database gets ``+ 0.5``.
Pairs are given as a pairs-file path (parsed by :func:`sgformer_hloc.io.parse_pairs`, so names with
spaces work when quoted) or as a list of name tuples.
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Iterable, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np
import pycolmap

from . import io as hio

logger = logging.getLogger(__name__)

Pair = tuple[str, str]
CALIBRATED = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
UNDEFINED = pycolmap.TwoViewGeometryConfiguration.UNDEFINED


def _pairs(pairs: str | Path | Iterable[Pair]) -> list[Pair]:
    if isinstance(pairs, (str, Path)):
        pairs = hio.parse_pairs(pairs)
    return hio.unique_pairs(pairs)


@contextmanager
def open_database(path: str | Path) -> Iterator[pycolmap.Database]:
    """``pycolmap.Database.open`` as a context manager that always closes."""
    db = pycolmap.Database.open(str(path))
    try:
        yield db
    finally:
        db.close()


@contextmanager
def quiet_colmap(verbose: bool = False) -> Iterator[None]:
    """Silence COLMAP's stderr logging unless ``verbose``."""
    old = pycolmap.logging.alsologtostderr
    if not verbose:
        pycolmap.logging.alsologtostderr = False
    try:
        yield
    finally:
        pycolmap.logging.alsologtostderr = old


def create_empty_db(database_path: str | Path) -> Path:
    """A new empty database (an existing file is replaced)."""
    database_path = Path(database_path)
    if database_path.exists():
        logger.warning("The database %s already exists, deleting it.", database_path)
        database_path.unlink()
    database_path.parent.mkdir(parents=True, exist_ok=True)
    with open_database(database_path):
        pass
    return database_path


def create_db_from_model(reconstruction: pycolmap.Reconstruction | str | Path,
                         database_path: str | Path) -> dict[str, int]:
    """A database holding the model's cameras, rigs, frames and images (same ids); {name: id}."""
    rec = reconstruction if isinstance(reconstruction, pycolmap.Reconstruction) \
        else pycolmap.Reconstruction(str(reconstruction))
    create_empty_db(database_path)
    with open_database(database_path) as db:
        for camera in rec.cameras.values():
            db.write_camera(camera, use_camera_id=True)
        for rig in rec.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in rec.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in rec.images.values():
            db.write_image(image, use_image_id=True)
    return {image.name: image_id for image_id, image in rec.images.items()}


def import_images(database_path: str | Path, image_dir: str | Path,
                  camera_mode: pycolmap.CameraMode | str = "AUTO",
                  image_list: Sequence[str] | None = None,
                  options: dict | pycolmap.ImageReaderOptions | None = None) -> dict[str, int]:
    """``pycolmap.import_images`` (COLMAP reads pixels ignoring EXIF orientation, as
    :func:`sgformer_hloc.images.read_image` does); returns {name: image_id}."""
    if isinstance(camera_mode, str):
        camera_mode = getattr(pycolmap.CameraMode, camera_mode.upper())
    if isinstance(options, dict):
        options = pycolmap.ImageReaderOptions(options)
    with quiet_colmap():
        pycolmap.import_images(str(database_path), str(image_dir), camera_mode,
                               image_names=list(image_list or []),
                               options=options or pycolmap.ImageReaderOptions())
    return get_image_ids(database_path)


def auto_camera_mode(image_dir: str | Path, names: Sequence[str]) -> tuple[str, str]:
    """The camera sharing that ``camera_mode="auto"`` means for these images: ``per_folder`` when
    every folder holds images of one size without an EXIF focal length, else COLMAP's ``auto``.

    COLMAP's own AUTO gives such images one camera each, with the focal prior 1.2 x the longest
    side refined per image; on a folder from one camera (a dataset export, video frames) that
    leaves each focal length weakly constrained (Middlebury temple, 16 views without EXIF: per-image
    focal lengths from 295 to 8000 px after mapping, rotation errors up to 12 deg; one shared camera:
    at most 2.1 deg). Returns the mode and the reason, for the log."""
    from PIL import Image

    folders: dict[str, set[tuple[int, int]]] = {}
    for name in names:
        try:
            with Image.open(Path(image_dir, name)) as im:
                exif = im.getexif().get_ifd(0x8769)  # the Exif sub-IFD
                size = im.size
        except OSError:
            return "auto", f"{name} could not be read"
        if exif.get(37386) or exif.get(41989):  # FocalLength, FocalLengthIn35mmFilm
            return "auto", f"{name} has an EXIF focal length"
        folders.setdefault(str(Path(name).parent), set()).add(size)
    mixed = [f for f, sizes in folders.items() if len(sizes) > 1]
    if mixed:
        return "auto", f"folder {mixed[0]!r} mixes image sizes"
    return "per_folder", "no EXIF focal length, one image size per folder: one camera per folder"


def get_image_ids(database_path: str | Path) -> dict[str, int]:
    """{image name: image_id} of a database."""
    with open_database(database_path) as db:
        return {image.name: image.image_id for image in db.read_all_images()}


def import_features(image_ids: dict[str, int], database_path: str | Path,
                    features_path: str | Path) -> None:
    """Write hloc keypoints (+0.5 to the COLMAP frame) of every listed image; a missing image is
    one error listing all of them."""
    with hio.open_h5(features_path, "r") as fd:
        missing = [n for n in image_ids if n not in fd or "keypoints" not in fd[n]]
        if missing:
            raise KeyError(f"{len(missing)} images have no keypoints in {features_path}: "
                           f"{missing[:10]}{' ...' if len(missing) > 10 else ''}")
        with open_database(database_path) as db:
            for name, image_id in image_ids.items():
                kpts = fd[name]["keypoints"][()].reshape(-1, 2).astype(np.float32) + 0.5
                if db.exists_keypoints(image_id):
                    db.update_keypoints(image_id, kpts)
                else:
                    db.write_keypoints(image_id, kpts)


def read_matches(matches_path: str | Path, pairs: Sequence[Pair], min_match_score: float | None = None
                 ) -> dict[Pair, np.ndarray]:
    """{pair: (M, 2) index matches} for the pairs (one open of the file)."""
    out = {}
    with hio.open_h5(matches_path, "r") as fd:
        for name0, name1 in pairs:
            key, reverse = hio.find_pair(fd, name0, name1)
            m0 = fd[key]["matches0"][()]
            s0 = fd[key]["matching_scores0"][()]
            idx = np.where(m0 != -1)[0]
            m = np.stack([idx, m0[idx]], -1)
            if min_match_score is not None:
                m = m[s0[idx] > min_match_score]
            out[(name0, name1)] = np.flip(m, -1) if reverse else m
    return out


def import_matches(image_ids: dict[str, int], database_path: str | Path,
                   pairs: str | Path | Iterable[Pair], matches_path: str | Path,
                   min_match_score: float | None = None,
                   skip_geometric_verification: bool = False) -> list[Pair]:
    """Write the matches of each pair (deduplicated); with ``skip_geometric_verification`` also a
    CALIBRATED two-view geometry holding all matches (hloc writes UNDEFINED, which 4.2.1 skips)."""
    pairs = [p for p in _pairs(pairs)]
    missing = sorted({n for p in pairs for n in p} - set(image_ids))
    if missing:
        raise KeyError(f"{len(missing)} images of the pairs are not in the database: {missing[:10]}")
    matches = read_matches(matches_path, pairs, min_match_score)
    with open_database(database_path) as db:
        for (name0, name1), m in matches.items():
            id0, id1 = image_ids[name0], image_ids[name1]
            m = np.ascontiguousarray(m, dtype=np.uint32).reshape(-1, 2)
            if db.exists_matches(id0, id1):
                db.delete_matches(id0, id1)
            db.write_matches(id0, id1, m)
            if skip_geometric_verification:
                _write_geometry(db, id0, id1, pycolmap.TwoViewGeometry(config=CALIBRATED,
                                                                      inlier_matches=m))
    return pairs


def _write_geometry(db: pycolmap.Database, id0: int, id1: int, tvg: pycolmap.TwoViewGeometry) -> None:
    if db.exists_two_view_geometry(id0, id1):
        db.delete_two_view_geometry(id0, id1)
    if len(tvg.inlier_matches) == 0:
        return  # no row: equivalent for COLMAP, and never an UNDEFINED one
    db.write_two_view_geometry(id0, id1, tvg)


def write_pairs_for_colmap(pairs: Sequence[Pair], path: str | Path) -> Path:
    """COLMAP's pairs format (space separated, no quoting)."""
    bad = [p for p in pairs if any(any(c.isspace() for c in n) for n in p)]
    if bad:
        raise ValueError(f"COLMAP pair files cannot hold names with spaces: {bad[:5]}")
    Path(path).write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
    return Path(path)


@contextmanager
def colmap_pairs_file(database_path: str | Path, pairs: str | Path | Iterable[Pair]) -> Iterator[Path]:
    """A COLMAP pairs file of ``pairs`` for the images of ``database_path``, for as long as the
    context lasts. COLMAP splits those lines at spaces, so images whose names hold whitespace are
    renamed in the database to space-free aliases meanwhile, and back afterwards (also on error)."""
    pairs = _pairs(pairs)
    spaced = {n for p in pairs for n in p if any(c.isspace() for c in n)}
    renamed: dict[str, tuple[int, str]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        try:
            if spaced:
                with open_database(database_path) as db:
                    for im in db.read_all_images():
                        if im.name in spaced:
                            renamed[im.name] = (im.image_id, f"sgformer-alias-{im.image_id}")
                            im.name = renamed[im.name][1]
                            db.update_image(im)
            alias = {n: a for n, (_, a) in renamed.items()}
            yield write_pairs_for_colmap([(alias.get(a, a), alias.get(b, b)) for a, b in pairs],
                                         Path(tmp) / "pairs.txt")
        finally:
            if renamed:
                with open_database(database_path) as db:
                    for name, (image_id, _) in renamed.items():
                        im = db.read_image(image_id)
                        im.name = name
                        db.update_image(im)


def verify_ransac(database_path: str | Path, pairs: str | Path | Iterable[Pair],
                  options: dict | None = None, verbose: bool = False) -> None:
    """RANSAC geometric verification of imported matches (``pycolmap.verify_matches``; hloc's
    options ``max_num_trials=20000, min_inlier_ratio=0.1`` by default). Names with whitespace,
    which COLMAP pair files cannot hold, are verified pair by pair with
    ``pycolmap.estimate_two_view_geometry``."""
    pairs = _pairs(pairs)
    opts = options or {"ransac": {"max_num_trials": 20000, "min_inlier_ratio": 0.1}}
    opts = pycolmap.TwoViewGeometryOptions(opts) if isinstance(opts, dict) else opts
    if not any(any(c.isspace() for c in n) for p in pairs for n in p):
        with tempfile.TemporaryDirectory() as tmp:
            path = write_pairs_for_colmap(pairs, Path(tmp) / "pairs.txt")
            with quiet_colmap(verbose):
                pycolmap.verify_matches(str(database_path), str(path), options=opts)
        return
    with open_database(database_path) as db:
        ids = {im.name: im for im in db.read_all_images()}
        for name0, name1 in pairs:
            im0, im1 = ids[name0], ids[name1]
            m = db.read_matches(im0.image_id, im1.image_id)
            k0 = db.read_keypoints(im0.image_id)[:, :2].astype(np.float64)
            k1 = db.read_keypoints(im1.image_id)[:, :2].astype(np.float64)
            tvg = pycolmap.estimate_two_view_geometry(
                db.read_camera(im0.camera_id), k0, db.read_camera(im1.camera_id), k1,
                np.ascontiguousarray(m, dtype=np.uint32), opts)
            if tvg.config in (UNDEFINED, pycolmap.TwoViewGeometryConfiguration.DEGENERATE):
                continue
            _write_geometry(db, im0.image_id, im1.image_id, tvg)


def epipolar_errors(cam1_from_cam0: pycolmap.Rigid3d, p0: np.ndarray, p1: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Point-to-epipolar-line distances (normalized image plane) of matched normalized points."""
    E = pycolmap.essential_matrix_from_pose(cam1_from_cam0)
    h0 = np.concatenate([p0, np.ones((len(p0), 1))], 1)
    h1 = np.concatenate([p1, np.ones((len(p1), 1))], 1)
    l1 = h0 @ E.T  # lines in image 1
    l0 = h1 @ E  # lines in image 0
    num = np.abs(np.sum(h1 * l1, 1))
    e1 = num / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    e0 = num / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return e0, e1


def verify_with_poses(image_ids: dict[str, int], reference: pycolmap.Reconstruction,
                      database_path: str | Path, features_path: str | Path,
                      pairs: str | Path | Iterable[Pair], matches_path: str | Path,
                      max_error: float = 4.0) -> dict[Pair, int]:
    """Known-pose verification: keep matches whose epipolar distances in both images are below
    ``uncertainty * max_error`` pixels; writes CALIBRATED geometries with E and the relative pose.

    Returns {pair: number of inliers}.
    """
    pairs = _pairs(pairs)
    names = {n for p in pairs for n in p}
    normalized: dict[str, np.ndarray] = {}
    noise: dict[str, float] = {}
    with hio.open_h5(features_path, "r") as fd:
        for name in names:
            image = reference.images[image_ids[name]]
            cam = reference.cameras[image.camera_id]
            dset = fd[name]["keypoints"]
            kpts = dset[()].reshape(-1, 2).astype(np.float64) + 0.5
            normalized[name] = cam.cam_from_img(kpts) if len(kpts) else np.zeros((0, 2))
            u = dset.attrs.get("uncertainty")
            noise[name] = 1.0 if u is None else float(u)
    matches = read_matches(matches_path, pairs)
    inliers: dict[Pair, int] = {}
    ratios = []
    with open_database(database_path) as db:
        for (name0, name1), m in matches.items():
            id0, id1 = image_ids[name0], image_ids[name1]
            im0, im1 = reference.images[id0], reference.images[id1]
            cam0, cam1 = reference.cameras[im0.camera_id], reference.cameras[im1.camera_id]
            rel = im1.cam_from_world() * im0.cam_from_world().inverse()
            if len(m) == 0:
                _write_geometry(db, id0, id1, pycolmap.TwoViewGeometry())
                inliers[(name0, name1)] = 0
                continue
            e0, e1 = epipolar_errors(rel, normalized[name0][m[:, 0]], normalized[name1][m[:, 1]])
            valid = (e0 <= cam0.cam_from_img_threshold(noise[name0] * max_error)) & \
                    (e1 <= cam1.cam_from_img_threshold(noise[name1] * max_error))
            good = np.ascontiguousarray(m[valid], dtype=np.uint32)
            tvg = pycolmap.TwoViewGeometry(config=CALIBRATED, inlier_matches=good)
            tvg.E = pycolmap.essential_matrix_from_pose(rel)
            tvg.cam2_from_cam1 = rel
            _write_geometry(db, id0, id1, tvg)
            inliers[(name0, name1)] = int(valid.sum())
            ratios.append(float(valid.mean()))
    if ratios:
        logger.info("Known-pose verification: mean/median/min/max inlier ratio "
                    "%.1f/%.1f/%.1f/%.1f%%.", *(100 * f(ratios) for f in
                                              (np.mean, np.median, np.min, np.max)))
    return inliers


def verified_two_view_geometries(db: pycolmap.Database) -> list[tuple[int, int, pycolmap.TwoViewGeometry]]:
    """(id0, id1, geometry) of an open database's verified pairs (not UNDEFINED, not DEGENERATE),
    in the database's order."""
    pair_ids, geoms = db.read_two_view_geometries()
    return [(*_pair_id_to_image_ids(pid), g) for pid, g in zip(pair_ids, geoms)
            if g.config not in (UNDEFINED, pycolmap.TwoViewGeometryConfiguration.DEGENERATE)]


def fix_undefined_two_view_geometries(database_path: str | Path) -> int:
    """Rewrite UNDEFINED two-view geometries that hold inliers as CALIBRATED (repairs databases
    written by hloc for pycolmap >= 4.2); returns how many were changed."""
    with open_database(database_path) as db:
        pair_ids, geoms = db.read_two_view_geometries()
        fixed = 0
        for pair_id, tvg in zip(pair_ids, geoms):
            if tvg.config != UNDEFINED or len(tvg.inlier_matches) == 0:
                continue
            id0, id1 = _pair_id_to_image_ids(pair_id)
            tvg.config = CALIBRATED
            db.delete_two_view_geometry(id0, id1)
            db.write_two_view_geometry(id0, id1, tvg)
            fixed += 1
    if fixed:
        logger.info("Marked %d UNDEFINED two-view geometries as CALIBRATED.", fixed)
    return fixed


def _pair_id_to_image_ids(pair_id: int) -> tuple[int, int]:
    """COLMAP's pair id = id0 * (2**31 - 1) + id1 (id0 < id1)."""
    return int(pair_id // 2147483647), int(pair_id % 2147483647)


def triangulate(sfm_dir: str | Path, reference: pycolmap.Reconstruction | str | Path,
                image_dir: str | Path, database_path: str | Path, options: dict | None = None,
                clear_points: bool = True, refine_intrinsics: bool = False,
                verbose: bool = False) -> pycolmap.Reconstruction:
    """``pycolmap.triangulate_points`` into ``sfm_dir`` (poses fixed)."""
    sfm_dir = Path(sfm_dir)
    sfm_dir.mkdir(parents=True, exist_ok=True)
    rec = reference if isinstance(reference, pycolmap.Reconstruction) \
        else pycolmap.Reconstruction(str(reference))
    opts = pycolmap.IncrementalPipelineOptions(options or {})
    with quiet_colmap(verbose):
        out = pycolmap.triangulate_points(rec, str(database_path), str(image_dir), str(sfm_dir),
                                          clear_points=clear_points, options=opts,
                                          refine_intrinsics=refine_intrinsics)
    logger.info("Triangulated %d points in %d images.", out.num_points3D(), out.num_reg_images())
    return out


def triangulation_from_reference(sfm_dir: str | Path, reference_model: str | Path,
                                 image_dir: str | Path, pairs: str | Path | Iterable[Pair],
                                 features: str | Path, matches: str | Path,
                                 verification: str = "poses", min_match_score: float | None = None,
                                 max_error: float = 4.0, mapper_options: dict | None = None,
                                 verbose: bool = False) -> pycolmap.Reconstruction:
    """hloc's ``triangulation.main``: database from the reference model, features and matches,
    verification (``"poses"`` known-pose, ``"ransac"``, or ``"none"``), triangulation."""
    sfm_dir = Path(sfm_dir)
    sfm_dir.mkdir(parents=True, exist_ok=True)
    reference = pycolmap.Reconstruction(str(reference_model))
    database = sfm_dir / "database.db"
    image_ids = create_db_from_model(reference, database)
    pairs = _pairs(pairs)
    import_features(image_ids, database, features)
    import_matches(image_ids, database, pairs, matches, min_match_score,
                   skip_geometric_verification=verification == "none")
    if verification == "poses":
        verify_with_poses(image_ids, reference, database, features, pairs, matches, max_error)
    elif verification == "ransac":
        verify_ransac(database, pairs, verbose=verbose)
    elif verification != "none":
        raise ValueError(f"verification must be poses|ransac|none, not {verification!r}")
    return triangulate(sfm_dir, reference, image_dir, database, mapper_options, verbose=verbose)


# ----------------------------------------------------------------------------------------------
# Localization helpers


def query_2d3d(reconstruction: pycolmap.Reconstruction, features: str | Path, matches: str | Path,
               query: str, db_names: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """2D-3D correspondences of a query (hloc's ``pose_from_cluster``): every query keypoint matched
    to a db keypoint that has a 3D point. Returns COLMAP-frame points2D (N, 2), points3D (N, 3) and
    the 3D point ids (N,); one (keypoint, 3D point) pair appears once."""
    kpq = hio.get_keypoints(features, query).reshape(-1, 2).astype(np.float64) + 0.5
    found = []
    with hio.open_h5(matches, "r") as fd:
        for name in db_names:
            image = reconstruction.find_image_with_name(name)
            if image is None or image.num_points3D == 0:
                continue
            key, reverse = hio.find_pair(fd, query, name)
            m0 = fd[key]["matches0"][()]
            idx = np.where(m0 != -1)[0]
            m = np.stack([idx, m0[idx]], -1)
            if reverse:
                m = np.flip(m, -1)
            p3d = np.array([image.points2D[int(j)].point3D_id if image.points2D[int(j)].has_point3D()
                            else -1 for j in m[:, 1]], dtype=np.int64) if len(m) else np.zeros(0, np.int64)
            ok = p3d >= 0
            found.append(np.stack([m[ok, 0], p3d[ok]], -1))
    if not found or sum(len(f) for f in found) == 0:
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, np.int64)
    pairs = np.unique(np.concatenate(found), axis=0)
    xyz = np.stack([reconstruction.points3D[int(i)].xyz for i in pairs[:, 1]])
    return kpq[pairs[:, 0]], xyz, pairs[:, 1]


def localize(reconstruction: pycolmap.Reconstruction, camera: pycolmap.Camera,
             points2D: np.ndarray, points3D: np.ndarray, ransac_thresh: float = 12.0,
             estimation: dict | None = None, refinement: dict | None = None) -> dict | None:
    """``estimate_and_refine_absolute_pose`` with hloc's defaults; None if it fails or there are
    fewer than 4 correspondences. Result: cam_from_world (Rigid3d), num_inliers, inlier_mask."""
    del reconstruction  # kept in the signature for symmetry with query_2d3d
    if len(points2D) < 4:
        return None
    est = {"ransac": {"max_error": ransac_thresh}, **(estimation or {})}
    return pycolmap.estimate_and_refine_absolute_pose(
        np.asarray(points2D, np.float64), np.asarray(points3D, np.float64), camera,
        estimation_options=pycolmap.AbsolutePoseEstimationOptions(est),
        refinement_options=pycolmap.AbsolutePoseRefinementOptions(refinement or {}))


def write_poses(poses: dict[str, pycolmap.Rigid3d], path: str | Path,
                prepend_camera_name: bool = False) -> Path:
    """Submission lines ``name qw qx qy qz tx ty tz`` (world-to-camera, file name only)."""
    lines = []
    for query, pose in poses.items():
        q = np.asarray(pose.rotation.quat)[[3, 0, 1, 2]]
        t = np.asarray(pose.translation)
        name = query.split("/")[-1]
        if prepend_camera_name:
            name = query.split("/")[-2] + "/" + name
        lines.append(f"{name} {' '.join(map(str, q))} {' '.join(map(str, t))}\n")
    with hio.atomic_path(path) as tmp:
        Path(tmp).write_text("".join(lines), encoding="utf-8")
    return Path(path)


__all__ = ["open_database", "create_empty_db", "create_db_from_model", "import_images",
           "get_image_ids", "import_features", "read_matches", "import_matches", "verify_ransac",
           "verify_with_poses", "auto_camera_mode", "verified_two_view_geometries", "epipolar_errors", "fix_undefined_two_view_geometries",
           "triangulate", "triangulation_from_reference", "query_2d3d", "localize",
           "write_poses", "CALIBRATED"]


def track_points(rec: pycolmap.Reconstruction, min_track: int = 2, max_error: float = float("inf")
                 ) -> dict[int, set[int]]:
    """{registered image id: ids of the 3D points it observes} over the points with a track of at
    least ``min_track`` images and a mean reprojection error of at most ``max_error`` px."""
    good = {pid for pid, p in rec.points3D.items() if p.track.length() >= min_track and p.error <= max_error}
    return {i: {p.point3D_id for p in rec.images[i].points2D if p.has_point3D() and p.point3D_id in good}
            for i in sorted(rec.reg_image_ids())}


def covisibility(rec: pycolmap.Reconstruction, min_track: int = 2, max_error: float = float("inf"),
                 seen: dict[int, set[int]] | None = None) -> tuple[list[int], np.ndarray, np.ndarray, np.ndarray]:
    """Registered image ids (sorted) and, for each pair (a < b) of them, the overlap
    ``min(|P_a & P_b| / |P_a|, |P_a & P_b| / |P_b|)`` of the 3D point sets P they observe (D2-Net /
    MegaDepth's score, the smaller direction), the number of common points and the median
    triangulation angle (degrees) of those points; points as :func:`track_points` keeps them (or
    ``seen``, its result computed by the caller)."""
    seen = track_points(rec, min_track, max_error) if seen is None else seen
    ids = list(seen)
    centres = {i: np.asarray(rec.images[i].projection_center()) for i in ids}
    n = len(ids)
    overlap, common, angle = np.zeros((n, n)), np.zeros((n, n), int), np.zeros((n, n))
    for a in range(n):
        for b in range(a + 1, n):
            shared = seen[ids[a]] & seen[ids[b]]
            if not shared:
                continue
            overlap[a, b] = len(shared) / max(len(seen[ids[a]]), len(seen[ids[b]]))
            common[a, b] = len(shared)
            xyz = np.array([rec.points3D[p].xyz for p in shared])
            r0, r1 = xyz - centres[ids[a]], xyz - centres[ids[b]]
            cos = np.sum(r0 * r1, 1) / (np.linalg.norm(r0, axis=1) * np.linalg.norm(r1, axis=1))
            angle[a, b] = np.degrees(np.median(np.arccos(np.clip(cos, -1, 1))))
    return ids, overlap, common, angle
