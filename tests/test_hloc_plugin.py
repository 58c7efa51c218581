"""hloc plugin (sgformer_hloc.hloc_plugin) against the stand-in hloc in tests/hloc_stub."""

from __future__ import annotations

import importlib
import sys
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

STUB = Path(__file__).resolve().parent / "hloc_stub"
if str(STUB) not in sys.path:
    sys.path.insert(0, str(STUB))

import dense_testkit as tk  # noqa: E402

from sgformer_hloc import confs, dense, hloc_plugin  # noqa: E402
from sgformer_hloc import io as hio  # noqa: E402


def tiny_conf():
    conf = confs["sgformer_aachen"]
    conf["model"].update(weights=None, preset="tiny", match_threshold=0.0)
    return conf


def test_register_is_idempotent_and_dynamic_load_finds_one_class():
    import hloc.matchers
    from hloc.utils.base_model import BaseModel, dynamic_load
    mod = hloc_plugin.register()
    assert hloc_plugin.register() is mod and hloc_plugin.is_registered()
    assert importlib.import_module("hloc.matchers.sgformer") is mod
    assert hloc.matchers.sgformer is mod
    cls = dynamic_load(hloc.matchers, "sgformer")
    assert issubclass(cls, BaseModel) and cls.__module__ == "hloc.matchers.sgformer"
    import hloc.match_dense
    assert "sgformer_aachen" in hloc.match_dense.confs


def test_clear_message_without_hloc(monkeypatch):
    """hloc hidden (not assumed absent: users run this suite where the real hloc is installed)."""
    import importlib.abc

    class HideHloc(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path=None, target=None):
            if fullname == "hloc" or fullname.startswith("hloc."):
                raise ModuleNotFoundError(f"No module named {fullname!r}", name=fullname)
            return None

    for name in list(sys.modules):
        if name == "hloc" or name.startswith("hloc."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "meta_path", [HideHloc()] + sys.meta_path)
    with pytest.raises(hloc_plugin.HlocNotFoundError, match="(?s)not on PyPI.*git clone"):
        hloc_plugin.register()


def test_model_outputs_follow_hloc_convention():
    import torch
    hloc_plugin.register()
    import hloc.matchers
    from hloc.utils.base_model import dynamic_load
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = dynamic_load(hloc.matchers, "sgformer")(tiny_conf()["model"]).eval()
    g = torch.Generator().manual_seed(0)
    img = torch.rand(1, 1, 160, 224, generator=g)
    with torch.no_grad():
        pred = model({"image0": img, "image1": torch.roll(img, 8, dims=-1)})
    k0, k1 = pred["keypoints0"], pred["keypoints1"]
    assert isinstance(k0, torch.Tensor) and k0.ndim == 2 and k0.shape == k1.shape
    assert pred["scores"].shape == (len(k0),) and len(k0) > 0
    np.testing.assert_allclose(k1.numpy() % 8, 0, atol=1e-4)  # keypoints1 on the coarse grid
    assert model.conf["name"] == "sgformer" and model.conf["max_num_matches"] is None


def test_stub_hloc_match_dense_end_to_end_equals_ours(tmp_path):
    """hloc's (stand-in) match_dense.main runs our network; dense.main gives the same files."""
    hloc_plugin.register()
    from hloc import match_dense
    from hloc.utils import io as hloc_io
    scene = tk.make_scene(tmp_path / "scene", n_db=3, n_query=1, size=(224, 160), reference=False)
    conf = {**tiny_conf(), "cell_keypoint": "center"}  # hloc's sub-bin-centre rule, for equality
    (tmp_path / "hloc").mkdir()  # hloc's match_dense does not create export_dir
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f_h, m_h = match_dense.main(conf, scene.db_pairs, scene.image_dir, tmp_path / "hloc")
        match_dense.main(conf, scene.loc_pairs, scene.image_dir, features=f_h, matches=m_h,
                         max_kps=None)
        f_o, m_o = dense.main(conf, scene.db_pairs, scene.image_dir, tmp_path / "ours",
                              num_workers=0)
        dense.main(conf, scene.loc_pairs, scene.image_dir, features=f_o, matches=m_o,
                   max_kps=None, num_workers=0)
    assert f_h.name == f_o.name and m_h.name == m_o.name
    names = scene.db + scene.queries
    assert sorted(hloc_io.list_h5_names(f_h)) == sorted(names) == sorted(hio.list_h5_names(f_o))
    pairs = hio.parse_pairs(scene.db_pairs) + hio.parse_pairs(scene.loc_pairs)
    total = 0
    with h5py.File(m_h) as fh, h5py.File(m_o) as fo:
        for a, b in pairs:
            gh, go = fh[hio.names_to_pair(a, b)], fo[hio.names_to_pair(a, b)]
            for k in ("keypoints0", "keypoints1", "scores"):  # same network output
                np.testing.assert_allclose(gh[k][()], go[k][()], atol=1e-4, err_msg=k)
            assert go["matches0"].dtype == gh["matches0"].dtype == np.int32
    for a, b in pairs:  # same matches as keypoint coordinates (order of keypoints may differ)
        sets = []
        for f, m in ((f_h, m_h), (f_o, m_o)):
            mm, _ = hloc_io.get_matches(m, a, b)
            k0, k1 = hloc_io.get_keypoints(f, a), hloc_io.get_keypoints(f, b)
            sets.append({(tuple(k0[i]), tuple(k1[j])) for i, j in mm})
        assert sets[0] == sets[1], (a, b)
        total += len(sets[0])
    assert total > 0
    for name in names:  # same keypoints with the same scores
        for f in (f_h, f_o):
            with h5py.File(f) as fd:
                assert fd[name]["keypoints"].dtype == np.float32
        kh = {tuple(r): s for r, s in zip(hloc_io.get_keypoints(f_h, name).tolist(),
                                          h5py.File(f_h)[name]["score"][()])}
        ko = {tuple(r): s for r, s in zip(hloc_io.get_keypoints(f_o, name).tolist(),
                                          h5py.File(f_o)[name]["score"][()])}
        assert kh.keys() == ko.keys(), name
        np.testing.assert_allclose([kh[k] for k in kh], [ko[k] for k in kh], rtol=1e-5)
