"""The reconstruct job (pipelines.reconstruct): SfM of a photo folder, determinism, camera errors after alignment."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import sgformer_hloc  # noqa: F401  (before pycolmap: the package binds the zlib users first)
import pycolmap
import pytest
import torch

from sgformer_hloc import geometry as geo
from sgformer_hloc import matchers, matching, retrieval, synthetic, viewgraph

from conftest import load_job

Rc = load_job("reconstruct")

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TEMPLE = SHARED / "middlebury_temple"
MAUPERTUIS = SHARED / "maupertuis"
HAS_WEIGHTS = matchers.DEMO_WEIGHTS.is_file()


def write_photo_set(root: Path, n: int = 8, size=(320, 240), seed: int = 0) -> dict:
    """Photos of a facade from an arc of cameras looking at it (11 m away, 50 deg arc), with
    their true poses as a COLMAP model."""
    world = synthetic.town_square(seed, texel_size=0.04)
    rng = np.random.default_rng(seed)
    facade = next(p for p in world.planes if p.name.startswith("facade0"))
    target = facade.texel_to_world([[0.5 * facade.texture.shape[1], 0.6 * facade.texture.shape[0]]])[0]
    normal = facade.normal if facade.normal @ -target > 0 else -facade.normal
    base = np.arctan2(normal[1], normal[0])
    cams, names = [], []
    for i in range(n):
        phi = base + np.deg2rad(-25 + 50 * i / (n - 1))
        centre = target + 11.0 * np.array([np.cos(phi), np.sin(phi), 0.0])
        centre[2] = 1.7 + rng.uniform(-0.2, 0.2)
        cams.append(synthetic.Camera.looking_at(centre, target + rng.normal(0, 0.3, 3), *size, 60.0,
                                                rng.normal(0, 1), name=f"{i:03d}"))
    (root / "images").mkdir(parents=True)
    for c in cams:
        synthetic.write_image(root / "images" / f"{c.name}.jpg",
                              synthetic.render(world, c, synthetic.Lighting.day(rng, 0.3), 1).image)
        names.append(f"{c.name}.jpg")
    rec = synthetic.build_reconstruction(cams, names, [np.zeros((c.height, c.width)) for c in cams], None,
                                         "SIMPLE_RADIAL")
    (root / "reference").mkdir()
    rec.write(str(root / "reference"))
    return {"images": root / "images", "reference": root / "reference", "cameras": cams, "names": names}


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    return write_photo_set(tmp_path_factory.mktemp("photos"))


def test_reconstruct_twice_same_result(photos, tmp_path):
    runs = [Rc.main(photos["images"], tmp_path / f"run{i}", matcher="sift", reference=photos["reference"])
            for i in (1, 2)]
    a, b = runs
    assert a["num_reg_images"] >= 6 and a["num_points3D"] > 100
    assert a["registered"] == b["registered"]
    assert a["num_points3D"] == b["num_points3D"]
    # same model up to floating-point summation order in bundle adjustment (seen: 2e-7 px apart)
    assert a["mean_reprojection_error"] == pytest.approx(b["mean_reprojection_error"], rel=1e-4)
    assert 1 <= len(a["attempts"]) <= 3
    ce = a["camera_errors"]
    assert ce["num_common"] == a["num_reg_images"]
    assert ce["centre_error_relative"]["median"] < 0.05 and ce["rotation_error_deg"]["median"] < 3.0
    out = tmp_path / "run1"
    for name in ("cameras.bin", "images.bin", "points3D.bin", "database.db", "summary.json", "summary.md",
                 "model_top.png", "pairs-exhaustive.txt"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "summary.json").read_text())
    assert saved["num_reg_images"] == a["num_reg_images"] and "attempts" in saved
    assert "mapping attempts" in (out / "summary.md").read_text()
    # rerun in place: the model is reused
    c = Rc.main(photos["images"], out, matcher="sift", reference=photos["reference"])
    assert c["reused"] and c["registered"] == a["registered"]


def test_pair_strategies(photos, tmp_path):
    names = Rc.list_images(photos["images"])
    assert names == photos["names"]
    pairs, used = Rc.make_pairs(names, "auto", photos["images"], tmp_path, exhaustive_max=40)
    assert used == "exhaustive" and len(pairs) == 28
    pairs, used = Rc.make_pairs(names, "auto", photos["images"], tmp_path, exhaustive_max=4, num_matched=3)
    assert used == "retrieval" and {n for p in pairs for n in p} == set(names)
    # retrieval on an arc of views pairs mostly neighbours
    gaps = [abs(names.index(a) - names.index(b)) for a, b in pairs]
    assert np.median(gaps) <= 2
    pairs, used = Rc.make_pairs(names, "sequential", photos["images"], tmp_path, overlap=2)
    assert used == "sequential" and len(pairs) == 13
    with pytest.raises(Rc.ReconstructionError, match="--pairs"):
        Rc.make_pairs(names, "vocab", photos["images"], tmp_path)


def _poses(cams):
    return {f"{c.name}.jpg": c.T_w2c[:3, :4] for c in cams}


def test_camera_errors_after_similarity(photos, tmp_path):
    ref = _poses(photos["cameras"])
    # the true model moved by a similarity: errors vanish after alignment
    s, R, t = 0.37, geo.rotation_about_axis([0.3, -1, 0.2], 40), np.array([3.0, -1.0, 2.0])
    rec = pycolmap.Reconstruction(str(photos["reference"]))
    rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
    ce = Rc.camera_errors(rec, ref)
    assert ce["num_common"] == len(ref) and ce["alignment_inliers"] == len(ref)
    assert ce["centre_error"]["max"] < 1e-6 and ce["rotation_error_deg"]["max"] < 1e-4
    assert ce["scale"] == pytest.approx(1 / s, rel=1e-6)
    # Middlebury *_par.txt: name K (9) R (9) t (3)
    par = tmp_path / "cams_par.txt"
    lines = [str(len(ref))]
    for c in photos["cameras"]:
        lines.append(" ".join([f"{c.name}.jpg", *map(str, c.K.ravel()), *map(str, c.T_w2c[:3, :3].ravel()),
                               *map(str, c.T_w2c[:3, 3])]))
    par.write_text("\n".join(lines) + "\n")
    parsed = Rc.read_reference_cameras(par)
    assert set(parsed) == set(ref)
    np.testing.assert_allclose(parsed["000.jpg"], ref["000.jpg"], atol=1e-12)
    par.write_text("x.png 1 2 3\n")
    with pytest.raises(Rc.ReconstructionError, match="expected 22"):
        Rc.read_reference_cameras(par)


def test_rotation_tta_maps_keypoints_back():
    class Stub:
        provenance = {"name": "stub"}

        def __call__(self, data):  # matches only when image 1 is "upside down" (bright bottom row)
            img1 = data["image1"]
            if img1[0, 0, -1].mean() > img1[0, 0, 0].mean():
                k = torch.tensor([[3.0, 4.0], [10.0, 2.0]])
                return {"keypoints0": k, "keypoints1": k.clone(), "scores": torch.ones(2)}
            return {"keypoints0": torch.zeros((0, 2)), "keypoints1": torch.zeros((0, 2)), "scores": torch.zeros(0)}

    tta = matching.RotationTTA(Stub())
    img0 = torch.zeros(1, 1, 16, 32)
    img1 = torch.zeros(1, 1, 16, 32)
    img1[..., 0, :] = 1.0  # bright top row: rotated, it is at the bottom
    out = tta({"image0": img0, "image1": img1})
    assert tta.rotated == 1 and tta.provenance["rotation_tta"] == [0, 180]
    np.testing.assert_allclose(out["keypoints1"].numpy(), [[31 - 3.0, 15 - 4.0], [31 - 10.0, 15 - 2.0]])
    np.testing.assert_allclose(out["keypoints0"].numpy(), [[3.0, 4.0], [10.0, 2.0]])


def test_bad_inputs(tmp_path, capsys):
    (tmp_path / "one").mkdir()
    synthetic.write_image(tmp_path / "one" / "a.jpg", np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(SystemExit) as err:
        Rc.cli(["--images", str(tmp_path / "one"), "--outputs", str(tmp_path / "o"), "--matcher", "sift"])
    assert "reconstruct: error:" in str(err.value) and "at least 2" in str(err.value)
    with pytest.raises(Rc.ReconstructionError, match="not found"):
        Rc.list_images(tmp_path / "nope")
    with pytest.raises(Rc.ReconstructionError, match="missing"):
        Rc.list_images(tmp_path / "one", ["a.jpg", "b.jpg"])


# ---------------------------------------------------------------------------------------------
# real photo sets (slow; numbers in the README)


def _real(images, out, reference, matcher, **kw):
    s = Rc.main(images, out, matcher=matcher, reference=reference, **kw)
    print(f"\n{matcher} {images}:\n{s['table']}")
    return s


@pytest.mark.slow
@pytest.mark.skipif(not TEMPLE.is_dir(), reason="../shared/data/middlebury_temple is absent")
@pytest.mark.parametrize("matcher", ["sift"] + (["sgformer"] if HAS_WEIGHTS else []))
def test_middlebury_temple(tmp_path, matcher):
    """Exhaustive pairs: SIFT's bar is 13/16 at 1.1 / 1.3 deg; SGFormer's matches between opposite
    sides of the symmetric temple folded the model (16/16 at a median 50 deg) until the rotation
    pair filter; with it and two-view tracks kept for dense matches, measured 14/16 at 1.67 / 2.87
    deg, no suspected fold (README, 2026-12-20)."""
    kw = {"rotation_tta": True} if matcher == "sgformer" else {}
    s = _real(TEMPLE, tmp_path, TEMPLE / "templeSR_par.txt", matcher, pairs="exhaustive", **kw)
    assert s["num_reg_images"] >= 13 and s["num_points3D"] > 200
    assert s["camera_errors"]["rotation_error_deg"]["median"] < 3.0
    assert s["camera_errors"]["rotation_error_deg"]["max"] < 10.0
    assert not s["fold_check"]["suspected"]


@pytest.mark.slow
@pytest.mark.skipif(not MAUPERTUIS.is_dir(), reason="../shared/data/maupertuis is absent")
@pytest.mark.skipif(not HAS_WEIGHTS, reason="sgformer_hloc/weights/demo.pt not trained yet")
def test_maupertuis_sgformer(tmp_path):
    """A model at all needs the two-view tracks of small sets (incremental_mapping); the two
    widest-apart views do not register (their matches to the others are mostly wrong, README), so
    the result is a two-view model of a four-image set, which the model check does not take for a
    model of the set (reconstruct fails; the two-view numbers stay in summary.json)."""
    try:
        s = _real(MAUPERTUIS / "images", tmp_path, MAUPERTUIS / "reconstruction", "sgformer")
    except Rc.ReconstructionError as err:
        assert "no reliable model:" in str(err) and "images registered (needs >= 3" in str(err)
        s = json.loads((tmp_path / "summary.json").read_text())
    assert s["model_check"]["passed"] == (s["num_reg_images"] >= 3)
    assert s["num_reg_images"] >= 2 and s["num_points3D"] > 1000
    assert s["camera_errors"]["rotation_error_deg"]["median"] < 3.0


@pytest.mark.parametrize("name,max_rot", [("xfeat", 6.0), ("disk_lg", 3.0)])  # seen: 4.3 and 1.7 deg
def test_reconstruct_with_a_sparse_baseline(photos, tmp_path, name, max_rot):
    """A pretrained sparse baseline through the same dense files, database import and mapping."""
    from sgformer_hloc import baselines

    if not baselines.available(name):
        pytest.skip(f"{name} not installed")
    s = Rc.main(photos["images"], tmp_path / name, matcher=name, reference=photos["reference"], resize_max=320)
    print(f"{name}: {s['num_reg_images']}/8 registered, {s['num_points3D']} points, "
          f"rotation error median {s['camera_errors']['rotation_error_deg']['median']:.2f} deg")
    assert s["matcher"] == name and s["num_reg_images"] >= 6 and s["num_points3D"] > 100
    assert s["camera_errors"]["rotation_error_deg"]["median"] < max_rot
    import h5py

    with h5py.File(s["features"], "r") as fd:  # the detector's keypoints, one set per image
        assert fd[photos["names"][0]]["keypoints"].shape[0] > 100


@pytest.fixture(scope="module", params=[pytest.param(0, marks=pytest.mark.slow), 1,
                                        pytest.param(2, marks=pytest.mark.slow)])
def symmetric(request, tmp_path_factory):
    return synthetic.write_symmetric_object(tmp_path_factory.mktemp(f"symmetric{request.param}"),
                                            num_views=24, seed=request.param)


def test_pair_filter_unfolds_a_symmetric_object(symmetric, tmp_path):
    """24 views around a building whose front and back porches are copies: without the filter the
    doppelganger pairs fold the ring (half the cameras 180 deg off), with it every camera is right.
    Seeds 0-2 of the scene (1 in the default run); seed 3 stays folded, flagged by the fold check
    (README, SfM 'Where it stops'). Deterministic: SIFT and mapping on one thread (--num-threads)."""
    ref = pycolmap.Reconstruction(str(symmetric["reference"]))
    R = {im.name: np.asarray(im.cam_from_world().rotation.matrix()) for im in ref.images.values()}
    runs = {pf: Rc.main(symmetric["images"], tmp_path / pf, matcher="sift", reference=symmetric["reference"],
                        pairs="exhaustive", pair_filter=pf) for pf in ("none", "rotations")}
    folded, fixed = runs["none"], runs["rotations"]
    assert folded["camera_errors"]["rotation_error_deg"]["max"] > 90.0  # the fold, without the filter
    assert folded["fold_check"]["suspected"]  # ... is not silent
    assert fixed["num_reg_images"] >= 20
    assert fixed["camera_errors"]["rotation_error_deg"]["max"] < 3.0
    assert not fixed["fold_check"]["suspected"]
    dropped = {tuple(sorted(p)) for p in fixed["pair_filter"]["dropped"]}
    v = viewgraph.read_verified(tmp_path / "none" / "database.db")  # same verification, no filter
    edges = viewgraph.relative_rotations(v, focal_ratio=fixed["pair_filter"]["focal_ratio"])
    err = {tuple(sorted((v.names[e.id0], v.names[e.id1]))): e.residual(R[v.names[e.id0]], R[v.names[e.id1]])
           for e in edges}
    wrong = {p for p, e in err.items() if e is not None and e > viewgraph.THRESHOLD_DEG}
    right = {p for p, e in err.items() if e is not None and e < 5.0}
    assert len(wrong) >= 10 and len(wrong - dropped) <= 0.05 * len(wrong)  # the wrong pairs go (seed 1: all;
    # seed 0 keeps 2 of 64, harmless: the model is right)
    assert len(dropped & right) <= 0.02 * len(right)  # and nearly all right ones are kept


# ---------------------------------------------------------------------------------------------
# --mapper global: pycolmap's global SfM (GLOMAP) on the same database, pair filter and fold check


def test_global_mapping_registers_all_and_is_deterministic(photos, tmp_path):
    """The rendered facade (8 views, exact cameras): global mapping registers every view with
    rotations within 1 deg and centres within 2 % of the scene radius of the truth (seen: 0.12 /
    0.18 deg, 0.41 / 0.55 %), and gives the same model twice (one thread and the seed)."""
    a, b = (Rc.main(photos["images"], tmp_path / f"g{i}", matcher="sift", reference=photos["reference"],
                    mapper_type="global") for i in (1, 2))
    assert a["mapper"] == "global" and a["model_check"]["passed"]
    assert a["num_reg_images"] == len(photos["names"]) and a["num_points3D"] > 100
    ce = a["camera_errors"]
    assert ce["num_common"] == len(photos["names"])
    assert ce["rotation_error_deg"]["max"] < 1.0 and ce["centre_error_relative"]["max"] < 0.02
    assert a["num_points3D"] == b["num_points3D"] and a["registered"] == b["registered"]
    pa, pb = (retrieval.reconstruction_poses(pycolmap.Reconstruction(str(tmp_path / f"g{i}"))) for i in (1, 2))
    for name in pa:
        np.testing.assert_allclose(pa[name], pb[name], atol=1e-9)
    # the effective options are in the reuse stamp and the summary; each phase has its time
    saved = json.loads((tmp_path / "g1" / "summary.json").read_text())
    mapping = saved["inputs"]["mapping"]
    assert mapping["method"] == "global" and mapping["pycolmap"] == pycolmap.__version__
    assert mapping["options"]["num_threads"] == 1 and mapping["options"]["random_seed"] == 0
    assert mapping["options"]["mapper"]["global_positioning"]["use_gpu"] is False
    assert all(saved["phase_seconds"][k] >= 0 for k in ("matching", "verification", "pair_filter", "mapping"))
    assert "time per phase (s) | matching" in (tmp_path / "g1" / "summary.md").read_text()
    # another mapper is another model: not reused
    c = Rc.main(photos["images"], tmp_path / "g1", matcher="sift", mapper_type="incremental")
    assert not c["reused"] and c["mapper"] == "incremental" and c["inputs"]["mapping"]["method"] == "incremental"
    # ... but the same calibration of the pair filter (no EXIF: its mappings are incremental
    # whatever the mapper): reused from calibration.json, as is a round left by an interrupted run
    rounds = a["pair_filter"]["focal_rounds"]
    assert len(rounds) == 2 and a["pair_filter"]["focal_rounds_reused"] == 0
    assert c["pair_filter"]["focal_rounds"] == rounds and c["pair_filter"]["focal_rounds_reused"] == 2
    cache = tmp_path / "g1" / Rc.CALIBRATION_FILE
    saved = json.loads(cache.read_text())
    cache.write_text(json.dumps({**saved, "rounds": rounds[:1]}))
    (tmp_path / "g1" / "summary.json").unlink()  # interrupted after the first round
    d = Rc.main(photos["images"], tmp_path / "g1", matcher="sift", mapper_type="global")
    assert d["pair_filter"]["focal_rounds"] == rounds and d["pair_filter"]["focal_rounds_reused"] == 1
    assert d["registered"] == a["registered"] and d["num_points3D"] == a["num_points3D"]
    for changed, overwrite in (({**saved, "key": "other input"}, False), (saved, True)):  # anew
        cache.write_text(json.dumps(changed))
        e = Rc.main(photos["images"], tmp_path / "g1", matcher="sift", mapper_type="incremental",
                    overwrite=overwrite)
        assert not e["reused"]
        assert e["pair_filter"]["focal_rounds"] == rounds and e["pair_filter"]["focal_rounds_reused"] == 0
    with pytest.raises(Rc.ReconstructionError, match="--mapper"):
        Rc.main(photos["images"], tmp_path / "g3", matcher="sift", mapper_type="hierarchical")


@pytest.fixture(scope="module")
def small_symmetric(tmp_path_factory):
    """The symmetric building of test_pair_filter_unfolds_a_symmetric_object, seed 1, at 320x240."""
    return synthetic.write_symmetric_object(tmp_path_factory.mktemp("small_symmetric"), num_views=24,
                                            image_size=(320, 240), seed=1)


def test_global_mapping_with_the_pair_filter_on_a_symmetric_object(small_symmetric, tmp_path):
    """The symmetric building on the global path: the same pair filter drops the doppelganger
    pairs before rotation averaging, every camera comes out right (seen: 0.26 / 0.51 deg), and the
    fold check runs on the global model and finds nothing. (Without the filter the global model
    folds: rotation errors 58 / 179 deg, one camera flagged by the fold check; docs/sfm_mappers.md.)"""
    symmetric = small_symmetric
    ref = pycolmap.Reconstruction(str(symmetric["reference"]))
    R = {im.name: np.asarray(im.cam_from_world().rotation.matrix()) for im in ref.images.values()}
    s = Rc.main(symmetric["images"], tmp_path / "g", matcher="sift", reference=symmetric["reference"],
                pairs="exhaustive", mapper_type="global")
    assert s["mapper"] == "global" and s["model_check"]["passed"]
    assert s["num_reg_images"] >= 20
    assert s["camera_errors"]["rotation_error_deg"]["max"] < 3.0
    fc = s["fold_check"]
    assert fc["pairs_checked"] > 50 and not fc["suspected"]
    pf = s["pair_filter"]
    dropped = {tuple(sorted(p)) for p in pf["dropped"]}
    v = viewgraph.read_verified(tmp_path / "g" / "database.db")  # after the filter: the kept pairs
    kept = {tuple(sorted((v.names[a], v.names[b]))) for a, b, _ in v.geoms}
    assert len(dropped) >= 10 and not dropped & kept and len(kept) == pf["pairs_kept"]
    edges = viewgraph.relative_rotations(v, focal_ratio=pf["focal_ratio"])
    wrong_kept = [e for e in edges if (r := e.residual(R[v.names[e.id0]], R[v.names[e.id1]])) is not None
                  and r > viewgraph.THRESHOLD_DEG]
    assert len(wrong_kept) <= 0.05 * len(dropped)  # the pairs rotation averaging saw were right
