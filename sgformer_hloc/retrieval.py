"""Image pairs for matching: exhaustive, sequential, from poses, from covisibility, and a built-in
image retrieval (VLAD or bag of words over RootSIFT).

Pair generators return lists of ``(name0, name1)`` tuples (write them with
:func:`sgformer_hloc.io.write_pairs`); they are deterministic (ties broken by name order).

- :func:`exhaustive_pairs`: every unordered pair of a list, or every (query, db) pair;
- :func:`sequential_pairs`: each image with its ``overlap`` successors (video / ordered sets),
  optionally with quadratic jumps (1, 2, 4, 8, ...) and a loop closure;
- :func:`pairs_from_poses`: nearest camera centres with a viewing-direction limit (hloc's
  ``pairs_from_poses``), for models without 3D points;
- :func:`covisibility_pairs`: the top-k images sharing the most 3D points (hloc's
  ``pairs_from_covisibility``), images without any covisible partner fall back to pose neighbours;
- :func:`retrieve`: global descriptors of db and query images, cosine top-k. The descriptors are
  **VLAD** (intra-normalised residual sums, signed square root, L2; Arandjelovic & Zisserman 2013)
  or **bag of words** (tf-idf histograms) of RootSIFT (Arandjelovic & Zisserman 2012) on
  histogram-equalised gray images, with a k-means vocabulary learned on the **db images only**
  (so queries never shape the index). Descriptors are cached in an HDF5 file in hloc's layout
  (one group per image with ``global_descriptor``, usable by ``hloc.pairs_from_retrieval``); the
  vocabulary lives in ``<descriptors>.vocab.h5``. A cached entry is reused only if the vocabulary and
  the settings are the same.

This is a small, dependency-free stand-in for NetVLAD: good enough for the rendered worlds and
small photo sets, not for Aachen-scale day-night retrieval (use hloc's NetVLAD pair lists there).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import cv2
import h5py
import numpy as np

from . import io as hio
from .images import read_image
from .progress import progress

logger = logging.getLogger(__name__)

Pair = tuple[str, str]
METHODS = ("vlad", "bow")
DESCRIPTOR_FORMAT = 1


class RetrievalError(ValueError):
    """Bad retrieval inputs (no db images, unreadable images, a vocabulary that does not fit)."""


# =============================================================================================
# Pair generators
# =============================================================================================
def exhaustive_pairs(names: Sequence[str], ref_names: Sequence[str] | None = None) -> list[Pair]:
    """All unordered pairs ``(names[i], names[j]), i < j``; with ``ref_names`` every
    ``(name, ref)`` with ``name != ref`` instead (queries against a database)."""
    names = list(dict.fromkeys(names))
    if ref_names is None:
        return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]
    refs = list(dict.fromkeys(ref_names))
    return [(n, r) for n in names for r in refs if n != r]


def sequential_pairs(names: Sequence[str], overlap: int = 10, quadratic: bool = False,
                     loop: bool = False) -> list[Pair]:
    """Each image with its next ``overlap`` images in the given order; ``quadratic`` adds the
    images 2^k ahead (k < overlap, COLMAP's quadratic overlap); ``loop`` also pairs the last
    ``overlap`` images with the first ones (a closed ring of views)."""
    if overlap < 1:
        raise ValueError(f"overlap must be >= 1, got {overlap}")
    names = list(dict.fromkeys(names))
    n = len(names)
    out: list[Pair] = []
    seen: set[frozenset] = set()

    def add(i: int, j: int) -> None:
        if i == j:
            return
        key = frozenset((i, j))
        if key not in seen:
            seen.add(key)
            out.append((names[i], names[j]))

    for i in range(n):
        steps = list(range(1, overlap + 1))
        if quadratic:
            steps += [2 ** k for k in range(overlap) if 2 ** k > overlap]
        for s in steps:
            j = i + s
            if j < n:
                add(i, j)
            elif loop and n > 2:
                add(i, j % n)
    return out


def _centres_and_axes(poses: Mapping[str, np.ndarray]) -> tuple[list[str], np.ndarray, np.ndarray]:
    names = list(poses)
    T = np.stack([np.asarray(poses[n], np.float64)[:3, :4] for n in names]) if names else np.zeros((0, 3, 4))
    R, t = T[:, :, :3], T[:, :, 3]
    centres = -np.einsum("nji,nj->ni", R, t)
    axes = R[:, 2, :]  # viewing direction (camera z) in world coordinates
    return names, centres, axes


def reconstruction_poses(reconstruction, names: Iterable[str] | None = None) -> dict[str, np.ndarray]:
    """{name: 3x4 world-to-camera} of the registered images of a ``pycolmap.Reconstruction``."""
    wanted = None if names is None else set(names)
    out = {}
    for image in reconstruction.images.values():
        if not image.has_pose or (wanted is not None and image.name not in wanted):
            continue
        out[image.name] = np.asarray(image.cam_from_world().matrix())
    return dict(sorted(out.items()))


def pairs_from_poses(poses: Mapping[str, np.ndarray], num_matched: int,
                     query_names: Sequence[str] | None = None, db_names: Sequence[str] | None = None,
                     rotation_threshold: float = 30.0) -> list[Pair]:
    """For each query, the ``num_matched`` db images with the nearest camera centres among those
    whose viewing directions differ by at most ``rotation_threshold`` degrees (hloc's
    ``pairs_from_poses``). ``poses`` maps names to 3x4/4x4 world-to-camera matrices; queries and db
    default to all of them (self-pairs excluded)."""
    names, centres, axes = _centres_and_axes(poses)
    index = {n: i for i, n in enumerate(names)}
    queries = list(query_names) if query_names is not None else names
    dbs = list(db_names) if db_names is not None else names
    unknown = sorted((set(queries) | set(dbs)) - set(index))
    if unknown:
        raise KeyError(f"{len(unknown)} images have no pose: {unknown[:10]}")
    qi = np.array([index[n] for n in queries], int)
    di = np.array([index[n] for n in dbs], int)
    if len(qi) == 0 or len(di) == 0:
        return []
    dist = np.linalg.norm(centres[qi, None] - centres[None, di], axis=-1)
    cos = np.clip(axes[qi] @ axes[di].T, -1.0, 1.0)
    valid = np.rad2deg(np.arccos(cos)) <= rotation_threshold
    valid &= qi[:, None] != di[None, :]
    dist = np.where(valid, dist, np.inf)
    out = []
    for a, q in enumerate(queries):
        order = np.lexsort((np.arange(len(dbs)), dist[a]))
        for b in order[:num_matched]:
            if np.isfinite(dist[a, b]):
                out.append((q, dbs[b]))
    return out


def covisibility_matrix(reconstruction) -> tuple[list[str], np.ndarray]:
    """(image names sorted by id, dense (N, N) int matrix of shared 3D points) of a model."""
    from scipy import sparse

    images = sorted(reconstruction.images.items())
    ids = {image_id: i for i, (image_id, _) in enumerate(images)}
    rows, cols = [], []
    for col, (_, point) in enumerate(sorted(reconstruction.points3D.items())):
        for el in point.track.elements:
            if el.image_id in ids:
                rows.append(ids[el.image_id])
                cols.append(col)
    n = len(images)
    if not rows:
        return [im.name for _, im in images], np.zeros((n, n), np.int64)
    A = sparse.coo_matrix((np.ones(len(rows), np.int64), (rows, cols)),
                          shape=(n, reconstruction.num_points3D())).tocsr()
    A.data[:] = 1  # an image observing a point twice counts once
    C = (A @ A.T).toarray().astype(np.int64)
    np.fill_diagonal(C, 0)
    return [im.name for _, im in images], C


def covisibility_pairs(reconstruction, num_matched: int = 20, fill_from_poses: bool = True
                       ) -> list[Pair]:
    """For each image, the ``num_matched`` images sharing the most 3D points with it (at least one;
    hloc's ``pairs_from_covisibility``; ties by image id). Images without any covisible partner get
    their ``num_matched`` pose neighbours (:func:`pairs_from_poses`) if ``fill_from_poses``, so that
    every image of the model takes part in matching. Returns unique unordered pairs."""
    names, C = covisibility_matrix(reconstruction)
    out: list[Pair] = []
    isolated = []
    for i, name in enumerate(names):
        order = np.lexsort((np.arange(len(names)), -C[i]))
        partners = [j for j in order[:num_matched] if C[i, j] > 0]
        if not partners:
            isolated.append(name)
        out.extend((name, names[j]) for j in partners)
    if isolated and fill_from_poses:
        poses = reconstruction_poses(reconstruction)
        isolated = [n for n in isolated if n in poses]
        extra = pairs_from_poses(poses, num_matched, isolated, rotation_threshold=90.0)
        if extra:
            logger.info("%d images share no 3D point with any other; paired with their %d nearest "
                        "cameras instead.", len(isolated), num_matched)
        out.extend(extra)
    return hio.unique_pairs(out)


def pairs_from_scores(scores: np.ndarray, query_names: Sequence[str], db_names: Sequence[str],
                      num_matched: int, min_score: float | None = None) -> list[Pair]:
    """Top-``num_matched`` db images per query of a (Q, D) similarity matrix; a query never pairs
    with itself; ties by db order."""
    out = []
    for a, q in enumerate(query_names):
        s = np.asarray(scores[a], np.float64).copy()
        for b, d in enumerate(db_names):
            if d == q:
                s[b] = -np.inf
        order = np.lexsort((np.arange(len(db_names)), -s))
        for b in order[:num_matched]:
            if not np.isfinite(s[b]) or (min_score is not None and s[b] < min_score):
                continue
            out.append((q, db_names[b]))
    return out


# =============================================================================================
# Local features for retrieval
# =============================================================================================
def rootsift(desc: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """RootSIFT: L1-normalise each SIFT descriptor, then take the element-wise square root."""
    desc = np.asarray(desc, np.float32).reshape(-1, 128)
    desc = desc / (np.abs(desc).sum(axis=1, keepdims=True) + eps)
    return np.sqrt(np.maximum(desc, 0.0))


class LocalFeatures:
    """RootSIFT descriptors of histogram-equalised gray images (OpenCV SIFT via
    :class:`sgformer_hloc.matchers.SIFTMatcher`), at most ``max_keypoints`` per image, longest
    side ``resize_max``."""

    def __init__(self, max_keypoints: int = 1000, resize_max: int = 640, equalize: bool = True):
        from .matchers import SIFTMatcher

        self.max_keypoints = max_keypoints
        self.resize_max = resize_max
        self.equalize = equalize
        self.sift = SIFTMatcher(resize_max=resize_max, max_keypoints=max_keypoints)

    @property
    def settings(self) -> dict:
        return {"local": "rootsift-opencv", "max_keypoints": self.max_keypoints,
                "resize_max": self.resize_max, "equalize": self.equalize}

    def __call__(self, image: np.ndarray) -> np.ndarray:
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if self.equalize:
            gray = cv2.equalizeHist(gray)
        _, desc = self.sift.detect(gray)
        if desc is None or len(desc) == 0:
            return np.zeros((0, 128), np.float32)
        return rootsift(desc)


# =============================================================================================
# Vocabulary, VLAD, bag of words
# =============================================================================================
class Vocabulary:
    """k-means centroids (K, 128) of RootSIFT descriptors, plus idf weights for bag of words."""

    def __init__(self, centroids: np.ndarray, idf: np.ndarray | None = None, info: dict | None = None):
        self.centroids = np.asarray(centroids, np.float32)
        self.idf = None if idf is None else np.asarray(idf, np.float32)
        self.info = dict(info or {})

    @property
    def size(self) -> int:
        return len(self.centroids)

    @property
    def sha256(self) -> str:
        h = hashlib.sha256(self.centroids.tobytes())
        if self.idf is not None:
            h.update(self.idf.tobytes())
        return h.hexdigest()

    def assign(self, desc: np.ndarray) -> np.ndarray:
        """Nearest centroid of each descriptor (N,)."""
        if len(desc) == 0:
            return np.zeros(0, np.int64)
        d2 = (desc ** 2).sum(1)[:, None] - 2 * desc @ self.centroids.T + (self.centroids ** 2).sum(1)[None]
        return np.argmin(d2, axis=1)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        with hio.atomic_path(path) as tmp:
            with h5py.File(str(tmp), "w") as fd:
                fd.create_dataset("centroids", data=self.centroids)
                if self.idf is not None:
                    fd.create_dataset("idf", data=self.idf)
                fd.attrs["info"] = json.dumps(self.info, sort_keys=True)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Vocabulary":
        with hio.open_h5(path, "r") as fd:
            idf = fd["idf"][()] if "idf" in fd else None
            return cls(fd["centroids"][()], idf, json.loads(fd.attrs.get("info", "{}")))


def kmeans(data: np.ndarray, k: int, seed: int = 0, iterations: int = 20) -> np.ndarray:
    """Seeded k-means++ / Lloyd (deterministic for a given seed); (k, D) centroids."""
    from scipy.cluster.vq import kmeans2

    data = np.asarray(data, np.float64)
    if len(data) < k:
        raise RetrievalError(f"k-means needs at least {k} descriptors, got {len(data)}: the db images "
                             "have too little texture, or use a smaller vocabulary (vocab_size)")
    rng = np.random.default_rng(seed)
    centroids, _ = kmeans2(data, k, iter=iterations, minit="++", seed=rng, missing="warn")
    return centroids.astype(np.float32)


def learn_vocabulary(descriptors: Sequence[np.ndarray], size: int = 64, seed: int = 0,
                     max_samples: int = 50000) -> Vocabulary:
    """k-means vocabulary of ``size`` words from per-image descriptor arrays (a seeded subsample of
    at most ``max_samples``), with the smoothed bag-of-words idf ``1 + log((1 + N) / (1 + n_w))``
    over these N images (never 0, so a word seen in every image still counts)."""
    descriptors = [np.asarray(d, np.float32) for d in descriptors]
    pool = np.concatenate([d for d in descriptors if len(d)], 0) if any(len(d) for d in descriptors) \
        else np.zeros((0, 128), np.float32)
    rng = np.random.default_rng(seed)
    if len(pool) > max_samples:
        pool = pool[np.sort(rng.choice(len(pool), max_samples, replace=False))]
    size = int(min(size, max(1, len(pool) // 4)))
    vocab = Vocabulary(kmeans(pool, size, seed=seed))
    n_images = max(len(descriptors), 1)
    df = np.zeros(vocab.size, np.float64)
    for d in descriptors:
        df[np.unique(vocab.assign(d))] += 1
    vocab.idf = (1.0 + np.log((1.0 + n_images) / (1.0 + df))).astype(np.float32)
    vocab.info = {"size": vocab.size, "seed": seed, "num_images": len(descriptors),
                  "num_samples": int(len(pool))}
    return vocab


def vlad(desc: np.ndarray, vocab: Vocabulary) -> np.ndarray:
    """VLAD (K * 128,): per-word residual sums, intra-normalised, signed square root, L2."""
    K, D = vocab.centroids.shape
    out = np.zeros((K, D), np.float32)
    if len(desc):
        words = vocab.assign(desc)
        np.add.at(out, words, desc - vocab.centroids[words])
        norms = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.where(norms > 0, out / np.maximum(norms, 1e-12), 0.0)
    out = out.ravel()
    out = np.sign(out) * np.sqrt(np.abs(out))
    n = np.linalg.norm(out)
    return (out / n if n > 0 else out).astype(np.float32)


def bag_of_words(desc: np.ndarray, vocab: Vocabulary) -> np.ndarray:
    """tf-idf histogram (K,), L2-normalised."""
    hist = np.zeros(vocab.size, np.float32)
    if len(desc):
        np.add.at(hist, vocab.assign(desc), 1.0)
        hist /= hist.sum()
    if vocab.idf is not None:
        hist *= vocab.idf
    n = np.linalg.norm(hist)
    return hist / n if n > 0 else hist


def _encode(desc: np.ndarray, vocab: Vocabulary, method: str) -> np.ndarray:
    if method == "vlad":
        return vlad(desc, vocab)
    if method == "bow":
        return bag_of_words(desc, vocab)
    raise ValueError(f"retrieval method must be one of {METHODS}, not {method!r}")


# =============================================================================================
# Global descriptors (cached) and retrieval
# =============================================================================================
def _read_local(image_dir: Path, names: Sequence[str], features: LocalFeatures,
                desc: str = "RootSIFT") -> dict[str, np.ndarray]:
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise RetrievalError(f"{len(missing)} images for retrieval are missing in {image_dir}: "
                             f"{missing[:10]}{' ...' if len(missing) > 10 else ''}")
    out = {}
    for name in progress(names, desc=desc, unit="image"):
        out[name] = features(read_image(image_dir / name, grayscale=True))
    return out


def _settings(method: str, features: LocalFeatures, vocab: Vocabulary) -> str:
    return json.dumps({"format": DESCRIPTOR_FORMAT, "method": method, **features.settings,
                       "vocabulary_sha256": vocab.sha256}, sort_keys=True)


def vocabulary_path(descriptors: str | Path) -> Path:
    """Where the vocabulary of a descriptors file lives: ``<descriptors>.vocab.h5``."""
    descriptors = Path(descriptors)
    return descriptors.with_name(descriptors.stem + ".vocab.h5")


def global_descriptors(image_dir: str | Path, db_names: Sequence[str],
                       other_names: Sequence[str] = (), descriptors: str | Path | None = None,
                       method: str = "vlad", vocab_size: int = 64, max_keypoints: int = 1000,
                       resize_max: int = 640, seed: int = 0, overwrite: bool = False
                       ) -> dict[str, np.ndarray]:
    """Global descriptors of ``db_names`` and ``other_names`` (queries), with a vocabulary learned
    on the db images. With ``descriptors`` (an HDF5 path) the results are cached there (hloc
    layout: ``<name>/global_descriptor``) and reused on the next call unless ``overwrite``; a
    cached vocabulary is reused if it was learned on the same db images with the same settings."""
    if method not in METHODS:
        raise ValueError(f"retrieval method must be one of {METHODS}, not {method!r}")
    image_dir = Path(image_dir)
    db_names = list(dict.fromkeys(db_names))
    if not db_names:
        raise RetrievalError("retrieval needs at least one db image")
    names = list(dict.fromkeys([*db_names, *other_names]))
    features = LocalFeatures(max_keypoints, resize_max)
    vocab_info = {"db_sha256": hashlib.sha256("\n".join(sorted(db_names)).encode()).hexdigest(),
                  "size_requested": vocab_size, "seed": seed, **features.settings}
    vocab = None
    vpath = vocabulary_path(descriptors) if descriptors is not None else None
    if vpath is not None and vpath.exists() and not overwrite:
        cached = Vocabulary.load(vpath)
        if {k: cached.info.get(k) for k in vocab_info} == vocab_info:
            vocab = cached
        else:
            logger.info("The cached vocabulary %s was learned with other settings or db images; "
                        "learning a new one.", vpath)
    cache: dict[str, np.ndarray] = {}
    if vocab is not None and descriptors is not None and Path(descriptors).exists():
        settings = _settings(method, features, vocab)
        with hio.open_h5(descriptors, "r") as fd:
            if fd.attrs.get("sgformer_retrieval") == settings:
                for name in names:
                    if name in fd and "global_descriptor" in fd[name]:
                        cache[name] = fd[name]["global_descriptor"][()]
    todo = [n for n in names if n not in cache]
    if vocab is None:
        db_local = _read_local(image_dir, db_names, features, "RootSIFT (db, vocabulary)")
        vocab = learn_vocabulary([db_local[n] for n in db_names], vocab_size, seed)
        vocab.info.update(vocab_info)
        if vpath is not None:
            vocab.save(vpath)
        logger.info("Learned a %d-word vocabulary on %d db images.", vocab.size, len(db_names))
        cache, todo = {}, names  # descriptors of another vocabulary are void
        others = [n for n in names if n not in db_local]
        local = {**db_local, **(_read_local(image_dir, others, features, "RootSIFT (queries)")
                                if others else {})}
    else:
        local = _read_local(image_dir, todo, features, "RootSIFT") if todo else {}
    new = {n: _encode(local[n], vocab, method) for n in todo}
    if descriptors is not None and new:
        settings = _settings(method, features, vocab)
        path = Path(descriptors)
        path.parent.mkdir(parents=True, exist_ok=True)
        keep = cache if path.exists() else {}
        with hio.atomic_path(path) as tmp:
            with h5py.File(str(tmp), "w") as fd:
                for name, d in sorted({**keep, **new}.items()):
                    grp = fd.require_group(name)
                    grp.create_dataset("global_descriptor", data=d)
                fd.attrs["sgformer_retrieval"] = settings
    return {n: (new[n] if n in new else cache[n]) for n in names}


def retrieve(image_dir: str | Path, query_names: Sequence[str], db_names: Sequence[str],
             num_matched: int, descriptors: str | Path | None = None, method: str = "vlad",
             vocab_size: int = 64, max_keypoints: int = 1000, resize_max: int = 640, seed: int = 0,
             overwrite: bool = False) -> list[Pair]:
    """Pairs (query, db) of the ``num_matched`` most similar db images per query (cosine
    similarity of :func:`global_descriptors`). A query that is also a db image is not paired
    with itself (``retrieve(dir, names, names, k)`` gives SfM pairs)."""
    desc = global_descriptors(image_dir, db_names, query_names, descriptors, method, vocab_size,
                              max_keypoints, resize_max, seed, overwrite)
    Q = np.stack([desc[n] for n in query_names]) if len(query_names) else np.zeros((0, 1))
    D = np.stack([desc[n] for n in db_names])
    scores = Q @ D.T
    pairs = pairs_from_scores(scores, list(query_names), list(db_names), num_matched)
    logger.info("Retrieval (%s): %d queries x top-%d of %d db images -> %d pairs.", method,
                len(query_names), num_matched, len(db_names), len(pairs))
    return pairs


__all__ = ["exhaustive_pairs", "sequential_pairs", "pairs_from_poses", "reconstruction_poses",
           "covisibility_matrix", "covisibility_pairs", "pairs_from_scores", "rootsift",
           "LocalFeatures", "Vocabulary", "kmeans", "learn_vocabulary", "vlad", "bag_of_words",
           "global_descriptors", "retrieve", "vocabulary_path", "RetrievalError", "METHODS"]
