"""hloc-compatible dense matching (sgformer_hloc.dense): layout, aggregation, faults, kill/rerun."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import torch
import h5py
import numpy as np
import pytest

STUB = Path(__file__).resolve().parent / "hloc_stub"
if str(STUB) not in sys.path:
    sys.path.insert(0, str(STUB))

import dense_testkit as tk  # noqa: E402

from sgformer_hloc import confs, dense  # noqa: E402
from sgformer_hloc import io as hio  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
DEMO = REPO / "sgformer_hloc" / "weights" / "demo.pt"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return tk.make_scene(tmp_path_factory.mktemp("scene"), n_db=4, n_query=2)


def aachen():
    return confs["sgformer_aachen"]


def run_ref(scene, out, **kw):
    kw.setdefault("matcher", tk.OracleMatcher(scene))
    kw.setdefault("num_workers", 0)
    return dense.main(aachen(), scene.db_pairs, scene.image_dir, out, **kw)


def run_loc(scene, feats, matches, **kw):
    kw.setdefault("matcher", tk.OracleMatcher(scene))
    kw.setdefault("num_workers", 0)
    return dense.main(aachen(), scene.loc_pairs, scene.image_dir, features=feats, matches=matches,
                      max_kps=None, **kw)


def h5_dump(path) -> dict:
    """{dataset path: (dtype, array)} plus root attributes (without volatile ones)."""
    out = {}
    with h5py.File(path, "r") as fd:
        fd.visititems(lambda n, o: out.__setitem__(n, (o.dtype, o[()]))
                      if isinstance(o, h5py.Dataset) else None)
        out["@attrs"] = {k: fd.attrs[k] for k in fd.attrs}
    return out


def assert_same_files(a, b):
    da, db = h5_dump(a), h5_dump(b)
    assert da.keys() == db.keys()
    for key in da:
        if key == "@attrs":
            assert da[key] == db[key]
            continue
        assert da[key][0] == db[key][0], key
        np.testing.assert_array_equal(da[key][1], db[key][1], err_msg=key)


# ---------------------------------------------------------------------------------------------
# confs and rules


def test_confs_and_third_party_files():
    assert set(confs.confs) == {"sgformer", "sgformer_aachen", "sgformer_superpoint"}
    for name, (me, cs) in {"sgformer": (1, 1), "sgformer_aachen": (2, 8),
                           "sgformer_superpoint": (4, 4)}.items():
        c = confs[name]
        assert (c["max_error"], c["cell_size"]) == (me, cs)
        assert c["preprocessing"] == {"grayscale": True, "resize_max": 1024, "dfactor": 16}
        assert c["model"] == {"name": "sgformer", "weights": "demo", "preset": None,
                              "match_threshold": 0.2, "max_num_matches": None, "rotation_search": 1}
    c = confs["sgformer"]
    c["max_error"] = 99
    assert confs["sgformer"]["max_error"] == 1  # copies
    sys.path.insert(0, str(REPO / "third_party_configs"))
    try:
        import hloc_sgformer_confs
    finally:
        sys.path.pop(0)
    assert hloc_sgformer_confs.confs == confs.confs
    data = json.loads((REPO / "third_party_configs" / "hloc_sgformer_confs.json").read_text())
    data.pop("_comment")
    assert data == confs.confs


def test_quantization_rule_matches_hloc_formula():
    k = np.array([[0.0, 0.0], [3.4, 7.6], [-0.5, 100.2]], np.float32)
    np.testing.assert_array_equal(dense.to_cpts(k, 8), [[-0.5, -0.5], [-0.5, 7.5], [-0.5, 103.5]])
    np.testing.assert_array_equal(dense.to_cpts(k, 0), k)
    assert dense.quantization(2, 8) == (8, 2) and dense.quantization(4, None) == (4, 4)
    assert dense.quantization(1.5, 1) == (1.5, 1)


def test_matches0_rules():
    ids0 = np.array([0, 0, 2, 5, -1, 3])
    ids1 = np.array([1, 2, 2, 4, 0, -1])
    s = np.array([0.5, 0.9, 0.8, 0.7, 1.0, 1.0], np.float32)
    m0, s0 = dense.matches_to_matches0(ids0, ids1, s)
    # kp0 0 -> best is 1-2 (0.9) but kp1 2's best is (0.9) too; 2-2 (0.8) loses kp1 2; 5-4 stays
    assert m0.dtype == np.int32 and s0.dtype == np.float16
    assert len(m0) == 6 and m0.tolist() == [2, -1, -1, -1, -1, 4]
    assert s0[0] == np.float16(0.9)
    e0, es = dense.matches_to_matches0(np.array([-1]), np.array([3]), np.array([1.0]))
    assert e0.shape == (0,) and e0.dtype == np.int32 and es.dtype == np.float16


# ---------------------------------------------------------------------------------------------
# end to end with the oracle matcher


@pytest.fixture(scope="module")
def passes(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("passes")
    feats, matches = run_ref(scene, out)
    ref_copy = out / "ref_matches_copy.h5"
    shutil.copyfile(matches, ref_copy)
    feats_copy = out / "ref_feats_copy.h5"
    shutil.copyfile(feats, feats_copy)
    run_loc(scene, feats, matches)
    return {"out": out, "feats": feats, "matches": matches, "ref_matches": ref_copy,
            "ref_feats": feats_copy}


def test_hloc_layout_and_dtypes(scene, passes):
    from hloc.utils import io as hloc_io  # the stand-in's readers
    feats, matches = passes["feats"], passes["matches"]
    assert feats.name == "feats_matches-sgformer_aachen.h5"
    assert matches.name == "matches-sgformer_aachen_pairs-db.h5"
    assert sorted(hloc_io.list_h5_names(feats)) == sorted(scene.db + scene.queries)
    with h5py.File(feats, "r") as fd:
        assert set(fd.keys()) == {"db", "query"}  # nested on "/"
        for name in scene.db + scene.queries:
            grp = fd[name]
            assert set(grp.keys()) == {"keypoints", "score"}
            assert grp["keypoints"].dtype == np.float32 and grp["keypoints"].shape[1] == 2
            assert grp["score"].dtype == np.float32
            assert grp["score"].shape == (len(grp["keypoints"]),)
            assert grp["keypoints"].attrs["uncertainty"] == pytest.approx(1.0)
        assert json.loads(fd.attrs["sgformer_conf"])["max_error"] == 2
        assert fd.attrs["sgformer_weights_sha256"] == "custom-matcher"
        assert fd.attrs["sgformer_version"]
    all_pairs = hio.parse_pairs(scene.db_pairs) + hio.parse_pairs(scene.loc_pairs)
    with h5py.File(matches, "r") as fd:
        for name0, name1 in all_pairs:
            grp = fd[hio.names_to_pair(name0, name1)]
            assert set(grp.keys()) == {"keypoints0", "keypoints1", "scores", "matches0",
                                       "matching_scores0"}
            for k in ("keypoints0", "keypoints1", "scores"):
                assert grp[k].dtype == np.float32
            assert grp["matches0"].dtype == np.int32
            assert grp["matching_scores0"].dtype == np.float16
            m0 = grp["matches0"][()]
            assert len(m0) == (np.flatnonzero(m0 >= 0).max() + 1 if (m0 >= 0).any() else 0)
    # readers agree, and matched keypoints are close to the raw dense matches
    for name0, name1 in all_pairs:
        m, s = hloc_io.get_matches(matches, name0, name1)
        ours, _ = hio.get_matches(matches, name0, name1)
        np.testing.assert_array_equal(m, ours)
        k0 = hloc_io.get_keypoints(feats, name0)
        k1 = hloc_io.get_keypoints(feats, name1)
        assert len(m) > 100 and m[:, 0].max() < len(k0) and m[:, 1].max() < len(k1)
        assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)
        c0, c1 = scene.cameras[name0], scene.cameras[name1]
        from sgformer_hloc import geometry as geo
        w, valid = geo.warp_points_depth(k0[m[:, 0]], scene.depths[name0], c0.K, c1.K,
                                         geo.relative_pose(c0.T_w2c, c1.T_w2c))
        err = np.linalg.norm(w[valid] - k1[m[valid, 1]], axis=1)
        assert np.median(err) < 2.5, (name0, name1, np.median(err))


def test_localization_pass_keeps_reference_and_does_not_quantize(scene, passes):
    feats, matches = passes["feats"], passes["matches"]
    before, after = h5_dump(passes["ref_matches"]), h5_dump(matches)
    for key, value in before.items():
        if key != "@attrs":
            assert after[key][0] == value[0]
            np.testing.assert_array_equal(after[key][1], value[1], err_msg=key)
    fb, fa = h5_dump(passes["ref_feats"]), h5_dump(feats)
    for key in fb:
        if key != "@attrs":
            np.testing.assert_array_equal(fa[key][1], fb[key][1])
    q = scene.queries[0]
    with h5py.File(matches, "r") as fd:
        raw = np.concatenate([fd[hio.names_to_pair(q, d)]["keypoints0"][()] for d in scene.db])
    kq = hio.get_keypoints(feats, q)
    # unquantized: every query keypoint is a raw refined point (only exact duplicates merged)
    assert len(kq) == len(np.unique(raw, axis=0))
    assert set(map(tuple, kq.tolist())) == set(map(tuple, raw.tolist()))
    # db keypoints were quantized: one per 8-px cell, each inside its 2-px sub-bin (at the mean
    # of the raw points that fell into it)
    kd = hio.get_keypoints(feats, scene.db[0])
    assert np.all(np.abs(kd - dense.to_cpts(kd, 2)) <= 1.0 + 1e-3)
    cells = dense.to_cpts(kd, 8)
    assert len(np.unique(cells, axis=0)) == len(kd)


def test_rerun_skips_done_pairs(scene, passes, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(passes["out"], out)
    feats, matches = out / passes["feats"].name, out / passes["matches"].name
    m = tk.OracleMatcher(scene)
    run_ref(scene, out, matcher=m)
    run_loc(scene, feats, matches, matcher=m)
    assert m.calls == 0
    assert_same_files(matches, passes["matches"])
    assert not any(p.name.endswith((".sgformer-work", ".sgformer-tmp", ".sgformer-lock"))
                   for p in out.iterdir())


def test_refuses_other_conf_or_weights(scene, passes, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(passes["out"], out)
    with pytest.raises(dense.DenseMatchingError, match="different configuration"):
        dense.main(aachen(), scene.db_pairs, scene.image_dir, out, max_error=3,
                   matcher=tk.OracleMatcher(scene), num_workers=0)
    with pytest.raises(dense.DenseMatchingError, match="different configuration"):
        run_ref(scene, out, matcher=tk.OracleMatcher(scene, step=16))
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as fd:
        fd.create_group("a.png/b.png").create_dataset("matches0", data=np.zeros(1, np.int32))
    with pytest.raises(dense.DenseMatchingError, match="not written by sgformer_hloc"):
        run_ref(scene, None, features=tmp_path / "f.h5", matches=foreign)


def test_network_weights_fingerprint(tmp_path, scene):
    """A random-weights (seeded) network run and a different threshold refuse to mix."""
    conf = aachen()
    conf["model"].update(weights=None, preset="tiny", match_threshold=0.0)
    pairs = tmp_path / "p.txt"
    hio.write_pairs(pairs, [(scene.db[0], scene.db[1])])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        feats, matches = dense.main(conf, pairs, scene.image_dir, tmp_path, num_workers=0)
        with h5py.File(matches) as fd:
            assert fd.attrs["sgformer_weights_sha256"] == dense.RANDOM_WEIGHTS_ID
            fp = json.loads(fd.attrs["sgformer_fingerprint"])
            assert fp["model"]["preset"] == "tiny"
        conf["model"]["match_threshold"] = 0.1
        with pytest.raises(dense.DenseMatchingError, match="different configuration"):
            dense.main(conf, pairs, scene.image_dir, tmp_path, num_workers=0)


# ---------------------------------------------------------------------------------------------
# the network's keypoints through hloc's quantization


def test_network_coarse_side_survives_hloc_quantization(tmp_path, scene):
    conf = aachen()
    conf["model"].update(weights=None, preset="tiny", match_threshold=0.0)
    img = cv2.imread(str(scene.image_dir / scene.db[0]), cv2.IMREAD_GRAYSCALE)[40:200, 48:272]
    img1 = cv2.imread(str(scene.image_dir / scene.db[1]), cv2.IMREAD_GRAYSCALE)[40:200, 48:272]
    images = tmp_path / "im"
    images.mkdir()
    cv2.imwrite(str(images / "a.png"), img)  # 224 x 160
    cv2.imwrite(str(images / "b.png"), img1)
    cv2.imwrite(str(images / "big.png"), cv2.resize(img1, (350, 250)))  # scale 350/224 != 1
    pairs = tmp_path / "pairs.txt"
    hio.write_pairs(pairs, [("a.png", "b.png"), ("a.png", "big.png")])
    conf["preprocessing"]["resize_max"] = 224
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        feats, matches = dense.main(conf, pairs, images, tmp_path / "out", num_workers=0)
    ps, pb = dense.quantization(2, 8)
    with h5py.File(matches) as fd:
        for name1, scale in (("b.png", 1.0), ("big.png", 350 / 224)):
            grp = fd[hio.names_to_pair("a.png", name1)]
            k0, k1 = grp["keypoints0"][()], grp["keypoints1"][()]
            assert len(k1) >= 5
            grid = (k1 + 0.5) / scale - 0.5  # back to the network's frame
            np.testing.assert_allclose(grid, np.round(grid / 8) * 8, atol=1e-3)  # coarse grid
            assert not np.allclose(k0, np.round(k0))  # refined side is sub-pixel
            coarse_cells = {tuple(c) for c in np.round(grid / 8).astype(int).tolist()}
            hloc_cells = {tuple(c) for c in dense.to_cpts(k1, ps).tolist()}
            assert len(hloc_cells) == len(coarse_cells)  # distinct cells stay distinct
        m, _ = hio.get_matches(matches, "a.png", "b.png")
        assert len(m) == len(fd[hio.names_to_pair("a.png", "b.png")]["scores"])


# ---------------------------------------------------------------------------------------------
# kill and rerun


def _crash_child(spec, **env):
    proc = subprocess.run([sys.executable, "-c", f"import dense_testkit as tk; tk.run_spec({str(spec)!r})"],
                          env=tk.subprocess_env(**env), capture_output=True, text=True, timeout=120)
    return proc


@pytest.mark.parametrize("env", [
    {dense.ENV_CRASH_AFTER: "2"},
    {dense.ENV_CRASH_AFTER: "3", dense.ENV_CRASH_IN: "journal"},
    {dense.ENV_CRASH_IN: "features"},
    {dense.ENV_CRASH_IN: "matches"},
    {dense.ENV_CRASH_IN: "commit"},
], ids=["after-2-pairs", "mid-journal-record", "mid-features-h5", "mid-matches-h5", "between-renames"])
def test_kill_and_rerun_reference_pass(scene, passes, tmp_path, env):
    out = tmp_path / "out"
    spec = tk.write_spec(tmp_path / "spec.pkl", scene, conf=aachen(), pairs=scene.db_pairs,
                         image_dir=scene.image_dir, export_dir=out)
    proc = _crash_child(spec, **env)
    assert proc.returncode == dense.CRASH_EXIT_CODE, proc.stderr[-2000:]
    for path in out.glob("*.h5"):  # whatever is there opens
        h5py.File(path, "r").close()
    m = tk.OracleMatcher(scene)
    feats, matches = run_ref(scene, out, matcher=m)
    n_pairs = len(hio.parse_pairs(scene.db_pairs))
    expected_calls = {"after-2-pairs": n_pairs - 2, "mid-journal-record": n_pairs - 3}
    key = next(k for k, v in {"after-2-pairs": {dense.ENV_CRASH_AFTER: "2"},
                              "mid-journal-record": {dense.ENV_CRASH_AFTER: "3",
                                                     dense.ENV_CRASH_IN: "journal"}}.items()
                if v == env) if dense.ENV_CRASH_AFTER in env else None
    assert m.calls == expected_calls.get(key, 0)
    ref = passes["out"] / "uninterrupted"
    if not ref.exists():
        run_ref(scene, ref)
    assert_same_files(feats, ref / feats.name)
    assert_same_files(matches, ref / matches.name)
    assert sorted(p.name for p in out.iterdir()) == sorted([feats.name, matches.name])


def test_kill_in_localization_pass_never_touches_reference(scene, passes, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(passes["out"], out)
    feats, matches = out / passes["feats"].name, out / passes["matches"].name
    shutil.copyfile(passes["ref_matches"], matches)  # reference-only state
    shutil.copyfile(passes["ref_feats"], feats)
    spec = tk.write_spec(tmp_path / "spec.pkl", scene, conf=aachen(), pairs=scene.loc_pairs,
                         image_dir=scene.image_dir, features=feats, matches=matches, max_kps=None)
    for where in ("matches", "commit"):
        proc = _crash_child(spec, **{dense.ENV_CRASH_IN: where})
        assert proc.returncode == dense.CRASH_EXIT_CODE, proc.stderr[-2000:]
        if where == "matches":
            assert_same_files(matches, passes["ref_matches"])
            assert_same_files(feats, passes["ref_feats"])
    run_loc(scene, feats, matches)
    assert_same_files(matches, passes["matches"])
    assert_same_files(feats, passes["feats"])


# ---------------------------------------------------------------------------------------------
# bad input and odd images


def test_bad_images_one_error_before_matching(scene, tmp_path):
    images = tmp_path / "im"
    shutil.copytree(scene.image_dir, images)
    (images / "db" / "0001.png").write_bytes(b"not an image")
    data = (images / "db" / "0002.png").read_bytes()
    (images / "db" / "0002.png").write_bytes(data[: len(data) // 2])
    pairs = tmp_path / "p.txt"
    hio.write_pairs(pairs, [("db/0000.png", "db/0001.png"), ("db/0000.png", "db/0002.png"),
                            ("db/0000.png", "missing.png"), ("db/0003.png", "db/0000.png")])
    m = tk.OracleMatcher(scene)
    with pytest.raises(dense.DenseMatchingError) as err:
        dense.main(aachen(), pairs, images, tmp_path / "out", matcher=m, num_workers=0)
    text = str(err.value)
    assert "3 of 5 images" in text
    assert "db/0001.png: unreadable" in text and "db/0002.png: unreadable" in text
    assert "missing.png: missing" in text and m.calls == 0
    out = tmp_path / "out"  # a refused run leaves nothing behind (no work folder, journal or lock)
    assert not out.exists() or not list(out.iterdir()), sorted(p.name for p in out.iterdir())


def _write_formats(src_gray: np.ndarray, folder: Path) -> dict[str, Path]:
    from PIL import Image
    rgb = cv2.cvtColor(src_gray, cv2.COLOR_GRAY2RGB)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {}
    paths["16-bit.png"] = folder / "16-bit.png"
    cv2.imwrite(str(paths["16-bit.png"]), src_gray.astype(np.uint16) * 257)
    paths["alpha.png"] = folder / "alpha.png"
    Image.fromarray(rgb).convert("RGBA").save(paths["alpha.png"])
    paths["palette.png"] = folder / "palette.png"
    Image.fromarray(rgb).convert("P").save(paths["palette.png"])
    paths["cmyk.jpg"] = folder / "cmyk.jpg"
    Image.fromarray(rgb).convert("CMYK").save(paths["cmyk.jpg"], quality=95)
    paths["exif rot ü.jpg"] = folder / "sub dir" / "exif rot ü.jpg"
    paths["exif rot ü.jpg"].parent.mkdir()
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW" -- ignored, as COLMAP ignores it
    Image.fromarray(rgb).save(paths["exif rot ü.jpg"], exif=exif.tobytes(), quality=95)
    return paths


def test_image_formats_and_names(scene, tmp_path):
    gray0 = cv2.imread(str(scene.image_dir / scene.db[0]), cv2.IMREAD_GRAYSCALE)
    images = tmp_path / "images"
    shutil.copytree(scene.image_dir, images)
    paths = _write_formats(cv2.imread(str(scene.image_dir / scene.db[1]), cv2.IMREAD_GRAYSCALE),
                           images)
    names = {k: str(p.relative_to(images)) for k, p in paths.items()}
    import pycolmap
    from sgformer_hloc.images import read_image
    for key, path in paths.items():
        img = read_image(path)
        assert img.shape == gray0.shape and img.dtype == np.uint8, key
        # the pixels COLMAP reads (EXIF orientation ignored, 16-bit / alpha / palette / CMYK converted)
        ref = pycolmap.Bitmap.read(str(path), as_rgb=True).to_array().reshape(*gray0.shape, 3)
        diff = np.abs(read_image(path, grayscale=False).astype(int) - ref.astype(int))
        assert diff.max() <= 2, key
    pairs = tmp_path / "pairs.txt"
    hio.write_pairs(pairs, [(scene.db[0], n) for n in names.values()])
    assert '"sub dir/exif rot ü.jpg"' in pairs.read_text(encoding="utf-8")

    class Alias(tk.OracleMatcher):  # every new file shows the geometry of db[1]
        def __call__(self, data):
            alias = {n: scene.db[1] for n in names.values()}
            data = {**data, "name0": alias.get(data["name0"], data["name0"]),
                    "name1": alias.get(data["name1"], data["name1"])}
            return super().__call__(data)

    feats, matches = dense.main(aachen(), pairs, images, tmp_path / "out", matcher=Alias(scene),
                                num_workers=1)
    for name in names.values():
        m, _ = hio.get_matches(matches, scene.db[0], name)
        assert len(m) > 300, name
    with h5py.File(feats) as fd:
        assert "sub dir" in fd and "exif rot ü.jpg" in fd["sub dir"]

    # pycolmap's importer sees the EXIF-rotated image unrotated, like read_image
    db = tmp_path / "exif.db"
    with pycolmap.Database.open(str(db)):
        pass
    pycolmap.import_images(str(db), str(images), pycolmap.CameraMode.PER_IMAGE,
                           image_names=[names["exif rot ü.jpg"]])
    with pycolmap.Database.open(str(db)) as d:
        (im,) = d.read_all_images()
        cam = d.read_camera(im.camera_id)
    assert (cam.width, cam.height) == (gray0.shape[1], gray0.shape[0])


def test_zero_match_pair_is_recorded(scene, tmp_path):
    drop = {(scene.db[0], scene.db[3])}
    feats, matches = run_ref(scene, tmp_path, matcher=tk.OracleMatcher(scene, drop=drop))
    with h5py.File(matches) as fd:
        grp = fd[hio.names_to_pair(scene.db[0], scene.db[3])]
        assert grp["keypoints0"].shape == (0, 2) and grp["matches0"].shape == (0,)
        assert grp["matches0"].dtype == np.int32
    m, s = hio.get_matches(matches, scene.db[0], scene.db[3])
    assert m.shape == (0, 2) and s.shape == (0,)
    m2 = tk.OracleMatcher(scene, drop=drop)
    run_ref(scene, tmp_path, matcher=m2)
    assert m2.calls == 0  # recorded, not redone


def test_features_ref_mode(scene, tmp_path):
    rng = np.random.default_rng(0)
    sp = tmp_path / "feats-superpoint.h5"
    with h5py.File(sp, "w") as fd:
        for name in scene.db:
            grp = fd.create_group(name)
            kp = rng.uniform([0, 0], [319, 239], (600, 2)).astype(np.float16)
            grp.create_dataset("keypoints", data=kp)
            grp.create_dataset("descriptors", data=rng.random((256, 600)).astype(np.float16))
            grp.create_dataset("scores", data=rng.random(600).astype(np.float16))
            grp.create_dataset("image_size", data=np.array([320, 240]))
    conf = confs["sgformer_superpoint"]
    feats, matches = dense.main(conf, scene.db_pairs, scene.image_dir, tmp_path / "out",
                                features_ref=sp, matcher=tk.OracleMatcher(scene), num_workers=0)
    assert not feats.exists()  # as hloc: every image is a reference, nothing to build
    for name0, name1 in hio.parse_pairs(scene.db_pairs):
        m, _ = hio.get_matches(matches, name0, name1)
        k0, k1 = hio.get_keypoints(sp, name0), hio.get_keypoints(sp, name1)
        assert len(m) > 20 and m[:, 0].max() < len(k0) and m[:, 1].max() < len(k1)
        with h5py.File(matches) as fd:
            grp = fd[hio.names_to_pair(name0, name1)]
            raw0 = grp["keypoints0"][()]
        d = np.linalg.norm(raw0[:, None] - k0[m[:, 0]][None].astype(np.float32), axis=2).min(0)
        assert d.max() <= 4.0  # within max_error of a raw match


def test_workers_and_overwrite(scene, passes, tmp_path):
    feats, matches = run_ref(scene, tmp_path, num_workers=1)
    ref = passes["out"] / "uninterrupted"
    if not ref.exists():
        run_ref(scene, ref)
    assert_same_files(matches, ref / matches.name)
    m = tk.OracleMatcher(scene)
    run_ref(scene, tmp_path, matcher=m, overwrite=True)
    assert m.calls == len(hio.parse_pairs(scene.db_pairs))
    assert_same_files(matches, ref / matches.name)
    assert_same_files(feats, ref / feats.name)


def test_locked_output_file_gives_clear_error(scene, passes, tmp_path):
    out = tmp_path / "o"
    shutil.copytree(passes["out"], out)
    matches = out / passes["matches"].name
    holder = subprocess.Popen(
        [sys.executable, "-c", "import h5py, sys, time; f = h5py.File(sys.argv[1], 'a'); "
         "print('open', flush=True); time.sleep(60)", str(matches)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        with pytest.raises(hio.FileLockedError, match="locked"):
            run_ref(scene, out)
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.skipif(not DEMO.exists(), reason="sgformer_hloc/weights/demo.pt not shipped yet")
def test_demo_weights_pipeline(scene, tmp_path):
    from sgformer_hloc import colmap
    feats, matches = dense.main(aachen(), scene.db_pairs, scene.image_dir, tmp_path, num_workers=0)
    rec = colmap.triangulation_from_reference(tmp_path / "sfm", scene.reference, scene.image_dir,
                                              scene.db_pairs, feats, matches)
    assert rec.num_points3D() > 50


class _HomographyOracle:
    """Exact SGFormer-shaped matches of a known homography: image-1 points on the 8-px grid
    (coarse side), their exact sub-pixel positions in image 0 (refined side)."""

    provenance = {"matcher": "homography-oracle"}

    def __init__(self, H_0to1: np.ndarray):
        self.H_1to0 = np.linalg.inv(H_0to1)

    def __call__(self, data: dict) -> dict:
        h1, w1 = data["image1"].shape[-2:]
        h0, w0 = data["image0"].shape[-2:]
        H = self.H_1to0 if data["name0"] == "a.png" else np.linalg.inv(self.H_1to0)
        ys, xs = np.mgrid[0:h1:8, 0:w1:8]
        k1 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        p = np.c_[k1, np.ones(len(k1))] @ H.T
        k0 = p[:, :2] / p[:, 2:]
        ok = (k0[:, 0] >= 0) & (k0[:, 0] <= w0 - 1) & (k0[:, 1] >= 0) & (k0[:, 1] <= h0 - 1)
        return {"keypoints0": torch.from_numpy(k0[ok]).float(), "keypoints1": torch.from_numpy(k1[ok]).float(),
                "scores": torch.linspace(0.3, 1.0, int(ok.sum()))}


def test_quantization_keeps_keypoints_unbiased(tmp_path):
    """hloc's sub-bin centres move the grid side by -0.5 px (measured with hloc's rule: median error
    vector (-0.51, -0.50) px on these exact matches); the weighted mean of the sub-bin's raw points
    keeps them exact (0.00 px)."""
    images = tmp_path / "im"
    images.mkdir()
    tex = (np.random.default_rng(0).random((240, 320)) * 255).astype(np.uint8)
    H = np.array([[1.02, 0.03, 3.3], [-0.02, 0.99, -2.7], [2e-5, 1e-5, 1.0]])
    cv2.imwrite(str(images / "a.png"), tex)
    cv2.imwrite(str(images / "b.png"), cv2.warpPerspective(tex, H, (320, 240)))
    cv2.imwrite(str(images / "c.png"), tex)
    pairs = tmp_path / "pairs.txt"
    hio.write_pairs(pairs, [("a.png", "b.png")])
    feats, matches = dense.main(aachen(), pairs, images, tmp_path / "out", matcher=_HomographyOracle(H),
                                num_workers=0)
    m, _ = hio.get_matches(matches, "a.png", "b.png")
    k0, k1 = hio.get_keypoints(feats, "a.png")[m[:, 0]], hio.get_keypoints(feats, "b.png")[m[:, 1]]
    p = np.c_[k0, np.ones(len(k0))] @ H.T
    d = k1 - p[:, :2] / p[:, 2:]
    bias = np.median(d, axis=0)
    print(f"{len(m)} matches; median error vector {np.round(bias, 3).tolist()} px, "
          f"median error {np.median(np.linalg.norm(d, axis=1)):.3f} px")
    assert len(m) > 500
    assert np.all(np.abs(bias) <= 0.05)
    assert np.median(np.linalg.norm(d, axis=1)) < 0.05


def test_workers_after_the_parent_used_opencv_threads(scene, tmp_path):
    """The pipelines use OpenCV's thread pool (SIFT, retrieval, resizing) before dense matching; the
    decoding workers must not hang on it (spawned, not forked) and give the same files."""
    code = f"""
import sys, cv2, numpy as np
sys.path[:0] = [{str(STUB)!r}, {str(REPO)!r}]
import dense_testkit as tk, pickle
from sgformer_hloc import confs, dense
cv2.setNumThreads(2)
big = np.random.default_rng(0).integers(0, 255, (3000, 3000), np.uint8)
for _ in range(3):
    cv2.resize(big, (1500, 1500)); cv2.GaussianBlur(big, (9, 9), 2)  # the pool is now in use
scene = pickle.load(open({str(tmp_path / 'scene.pkl')!r}, "rb"))
from sgformer_hloc import io as hio
hio.write_pairs({str(tmp_path / 'pairs.txt')!r}, [(a, b) for i, a in enumerate(scene.db) for b in scene.db[i + 1:]])
dense.MIN_PAIRS_FOR_WORKERS = 1
dense.main(confs["sgformer_aachen"], {str(tmp_path / 'pairs.txt')!r}, scene.image_dir, {str(tmp_path / 'w')!r},
           matcher=tk.OracleMatcher(scene), num_workers=2)
print("done")
"""
    import pickle

    with open(tmp_path / "scene.pkl", "wb") as f:
        pickle.dump(scene, f)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240,
                       env=tk.subprocess_env())
    assert r.returncode == 0 and r.stdout.strip().endswith("done"), r.stderr[-2000:]
    ref = dense.main(aachen(), tmp_path / "pairs.txt", scene.image_dir, tmp_path / "n",
                     matcher=tk.OracleMatcher(scene), num_workers=0)
    for a, b in zip(ref, (tmp_path / "w" / ref[0].name, tmp_path / "w" / ref[1].name)):
        da, db = h5_dump(a), h5_dump(b)
        assert set(da) == set(db)
        for key in da:
            if key != "@attrs":
                np.testing.assert_array_equal(da[key][1], db[key][1], err_msg=key)
