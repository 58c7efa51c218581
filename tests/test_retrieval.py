"""Pair generation and the built-in VLAD / bag-of-words retrieval (sgformer_hloc.retrieval)."""

from __future__ import annotations

import cv2
import h5py
import numpy as np
import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pycolmap
import pytest

from sgformer_hloc import retrieval as R
from sgformer_hloc.synthetic import procedural_texture

pytestmark = pytest.mark.usefixtures("one_torch_thread")


# ---------------------------------------------------------------------------------------------
# pair generators


def test_exhaustive_and_sequential():
    assert R.exhaustive_pairs(["a", "b", "c"]) == [("a", "b"), ("a", "c"), ("b", "c")]
    assert R.exhaustive_pairs(["q1", "q2"], ["a", "q1"]) == [("q1", "a"), ("q2", "a"), ("q2", "q1")]
    assert R.sequential_pairs(list("abcd"), 1) == [("a", "b"), ("b", "c"), ("c", "d")]
    loop = R.sequential_pairs(list("abcde"), 2, loop=True)
    assert ("e", "a") in loop and ("d", "a") in loop and ("e", "b") in loop
    assert len(loop) == len({frozenset(p) for p in loop}) == 10
    quad = R.sequential_pairs([str(i) for i in range(20)], 3, quadratic=True)  # offsets 1, 2, 3, 4
    assert ("0", "4") in quad and ("0", "8") not in quad  # COLMAP: i + 2^k, k < overlap
    with pytest.raises(ValueError):
        R.sequential_pairs(list("ab"), 0)


def _pose(centre, yaw_deg):
    a = np.deg2rad(yaw_deg)
    R_ = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    return np.concatenate([R_, (-R_ @ np.asarray(centre, float))[:, None]], 1)


def test_pairs_from_poses_and_scores():
    poses = {"a": _pose([0, 0, 0], 0), "b": _pose([1, 0, 0], 5), "c": _pose([5, 0, 0], 0),
             "d": _pose([0.5, 0, 0], 90)}  # d is near but looks elsewhere
    pairs = R.pairs_from_poses(poses, 2, ["a"], rotation_threshold=30)
    assert pairs == [("a", "b"), ("a", "c")]
    assert R.pairs_from_poses(poses, 1, ["a"], rotation_threshold=120) == [("a", "d")]
    with pytest.raises(KeyError, match="no pose"):
        R.pairs_from_poses(poses, 1, ["zz"])
    scores = np.array([[0.1, 0.9, 0.9, 0.5]])
    assert R.pairs_from_scores(scores, ["q"], ["a", "b", "c", "q"], 2) == [("q", "b"), ("q", "c")]
    assert R.pairs_from_scores(scores, ["q"], ["a", "b", "c", "q"], 4) == [("q", "b"), ("q", "c"), ("q", "a")]


def _model(tmp_path):
    """4 images: 1-2 share 3 points, 2-3 share 1, 4 shares none."""
    rec = pycolmap.Reconstruction()
    for i in range(1, 5):
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=100, height=100,
                                                        params=[100, 50, 50], camera_id=i))
        image = pycolmap.Image(name=f"im{i}.jpg", keypoints=np.full((5, 2), 10.0), camera_id=i, image_id=i)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(_pose([i, 0, 0], 0)))
    for k in range(3):
        rec.add_point3D([0, 0, 5 + k], pycolmap.Track([pycolmap.TrackElement(1, k), pycolmap.TrackElement(2, k)]))
    rec.add_point3D([0, 1, 5], pycolmap.Track([pycolmap.TrackElement(2, 3), pycolmap.TrackElement(3, 0)]))
    rec.write(str(tmp_path))
    return pycolmap.Reconstruction(str(tmp_path))


def test_covisibility_pairs(tmp_path):
    rec = _model(tmp_path)
    names, C = R.covisibility_matrix(rec)
    assert names == ["im1.jpg", "im2.jpg", "im3.jpg", "im4.jpg"]
    assert C[0, 1] == 3 and C[1, 2] == 1 and C[3].sum() == 0
    pairs = R.covisibility_pairs(rec, 1, fill_from_poses=False)
    assert pairs == [("im1.jpg", "im2.jpg"), ("im3.jpg", "im2.jpg")]
    filled = R.covisibility_pairs(rec, 1)
    assert ("im4.jpg", "im3.jpg") in filled  # the isolated image gets its nearest camera


# ---------------------------------------------------------------------------------------------
# retrieval


@pytest.fixture(scope="module")
def textures(tmp_path_factory):
    """4 db images (different textures) and 4 queries (each a warped, darkened crop of one)."""
    root = tmp_path_factory.mktemp("retrieval")
    rng = np.random.default_rng(0)
    db, queries = [], []
    for i in range(4):
        tex = procedural_texture(rng, 240, 320)
        gray = cv2.cvtColor(tex, cv2.COLOR_RGB2GRAY) if tex.ndim == 3 else tex
        name = f"db/{i}.png"
        (root / "db").mkdir(exist_ok=True)
        cv2.imwrite(str(root / name), gray)
        H = np.array([[1.05, 0.04, -8], [-0.03, 1.0, 5], [1e-5, 2e-5, 1]])
        q = cv2.warpPerspective(gray, H, (320, 240), borderMode=cv2.BORDER_REFLECT)
        q = np.clip(q.astype(np.float32) * 0.45 + 10, 0, 255).astype(np.uint8)
        (root / "query").mkdir(exist_ok=True)
        cv2.imwrite(str(root / f"query/{i}.png"), q)
        db.append(name)
        queries.append(f"query/{i}.png")
    return root, db, queries


@pytest.mark.parametrize("method,words", [("vlad", 16), ("bow", 64)])
def test_retrieval_finds_the_right_image(textures, tmp_path, method, words):
    root, db, queries = textures
    pairs = R.retrieve(root, queries, db, 1, descriptors=tmp_path / "g.h5", method=method,
                       vocab_size=words, max_keypoints=500)
    assert pairs == [(q, d) for q, d in zip(queries, db)]
    # hloc layout; vocabulary learned on the db images only
    with h5py.File(tmp_path / "g.h5", "r") as fd:
        assert fd["query/0.png"]["global_descriptor"].shape == ((words * 128,) if method == "vlad" else (words,))
    vocab = R.Vocabulary.load(R.vocabulary_path(tmp_path / "g.h5"))
    assert vocab.info["num_images"] == len(db) and vocab.size == words


def test_retrieval_cache_and_determinism(textures, tmp_path, monkeypatch):
    root, db, queries = textures
    a = R.global_descriptors(root, db, queries, tmp_path / "g.h5", vocab_size=8, max_keypoints=300)
    calls = []
    orig = R.LocalFeatures.__call__
    monkeypatch.setattr(R.LocalFeatures, "__call__", lambda self, im: calls.append(1) or orig(self, im))
    b = R.global_descriptors(root, db, queries, tmp_path / "g.h5", vocab_size=8, max_keypoints=300)
    assert not calls  # everything from the cache
    for n in a:
        np.testing.assert_array_equal(a[n], b[n])
    # another vocabulary size: recomputed, not mixed
    c = R.global_descriptors(root, db, queries, tmp_path / "g.h5", vocab_size=4, max_keypoints=300)
    assert calls and c[db[0]].shape == (4 * 128,)
    # same settings in a fresh folder: identical (seeded k-means)
    d = R.global_descriptors(root, db, queries, tmp_path / "other.h5", vocab_size=8, max_keypoints=300)
    for n in a:
        np.testing.assert_allclose(a[n], d[n], atol=1e-6)


def test_retrieval_errors(textures, tmp_path):
    root, db, _ = textures
    with pytest.raises(R.RetrievalError, match="missing"):
        R.retrieve(root, ["query/nope.png"], db, 1)
    with pytest.raises(R.RetrievalError, match="at least one db image"):
        R.retrieve(root, db, [], 1)
    with pytest.raises(ValueError, match="method"):
        R.retrieve(root, db, db, 1, method="netvlad")


def test_vlad_and_rootsift_properties():
    rng = np.random.default_rng(0)
    desc = R.rootsift(rng.random((50, 128)) * 10)
    np.testing.assert_allclose(np.sum(desc ** 2, 1), 1.0, atol=1e-5)  # RootSIFT is L2-normalised
    vocab = R.learn_vocabulary([desc[:25], desc[25:]], size=4, seed=0)
    v = R.vlad(desc, vocab)
    assert v.shape == (4 * 128,) and abs(np.linalg.norm(v) - 1) < 1e-5
    assert np.all(R.vlad(np.zeros((0, 128), np.float32), vocab) == 0)
    assert (vocab.idf > 0).all()
    np.testing.assert_array_equal(R.kmeans(desc, 4, seed=3), R.kmeans(desc, 4, seed=3))
    with pytest.raises(R.RetrievalError, match="at least"):
        R.kmeans(desc[:2], 4)
