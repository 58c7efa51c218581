"""Photograph collection (sgformer_hloc.train.data.collect): keep/reject, dedupe, manifest, reruns."""

import json
import logging
import os

import cv2
import numpy as np
import pytest

from sgformer_hloc.train.data import collect as C
from sgformer_hloc.train.data.homography import list_images


def photo_like(h: int, w: int, seed: int) -> np.ndarray:
    """A BGR image with photograph statistics: smooth colour field, multi-scale luminance texture,
    hard-edged shapes, luminance-dominated noise."""
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.uniform(50, 200, (5, 7, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    lum = np.zeros((h, w), np.float32)
    for cells, amp in ((6, 25.0), (24, 15.0), (96, 10.0), (384, 8.0)):
        noise = rng.normal(0, 1, (max(2, cells * h // w), cells)).astype(np.float32)
        lum += amp * cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    img += lum[..., None]
    for _ in range(30):
        mask = np.zeros((h, w), np.uint8)
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.circle(mask, (x, y), int(rng.integers(10, 80)), 1, -1)
        else:
            cv2.rectangle(mask, (x, y), (x + int(rng.integers(20, 150)), y + int(rng.integers(20, 150))), 1, -1)
        img += mask[..., None] * rng.uniform(-40, 40, 3).astype(np.float32)
    img += rng.normal(0, 3.0, (h, w, 1)).astype(np.float32) + rng.normal(0, 0.7, (h, w, 3)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def vector_art(h: int, w: int) -> np.ndarray:
    """Flat-colour shapes, as a vector wallpaper."""
    img = np.full((h, w, 3), (120, 60, 20), np.uint8)
    cv2.fillPoly(img, [np.array([[0, h], [w // 2, h // 3], [w, h]], np.int32)], (40, 160, 220), cv2.LINE_AA)
    cv2.circle(img, (w // 4, h // 4), h // 6, (250, 250, 250), -1, cv2.LINE_AA)
    return img


def grainy_render(h: int, w: int, seed: int) -> np.ndarray:
    """Flat shapes with grain drawn independently per channel (digital painting / render dither)."""
    rng = np.random.default_rng(seed)
    img = vector_art(h, w).astype(np.float32) + rng.normal(0, 12, (h, w, 3)).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def write(path, image) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image, [cv2.IMWRITE_JPEG_QUALITY, 92])
    return str(path)


@pytest.fixture()
def sources(tmp_path):
    src = tmp_path / "src"
    big = photo_like(900, 1200, seed=2)
    photo = photo_like(600, 800, seed=1)
    files = {
        "photo": write(src / "nature" / "photo.jpg", photo),
        "photo_gray": write(src / "copies" / "photo_gray.jpg", cv2.cvtColor(photo, cv2.COLOR_BGR2GRAY)),
        "big": write(src / "nature" / "big.jpg", big),
        "small_copy": write(src / "copies" / "big_small.png",
                            cv2.resize(big, (640, 480), interpolation=cv2.INTER_AREA)),
        "art": write(src / "art" / "vector.png", vector_art(600, 800)),
        "grain": write(src / "art" / "grain.png", grainy_render(600, 800, seed=3)),
        "tiny": write(src / "nature" / "tiny.jpg", photo_like(200, 300, seed=4)),
        "reserved": write(src / "HPatches_sequences" / "v_x" / "1.png", photo_like(600, 800, seed=5)),
        "skimage": write(src / "site" / "skimage" / "data" / "astronaut.png", photo_like(600, 800, seed=6)),
    }
    corrupt = src / "nature" / "broken.jpg"
    corrupt.write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg" + bytes(range(256)))
    files["corrupt"] = str(corrupt)
    rgba = np.dstack([photo_like(600, 800, seed=7), np.zeros((600, 800), np.uint8)])
    files["transparent"] = write(src / "art" / "cutout.png", rgba)
    return src, files


def run(src, out, **kw):
    return C.collect([src], out, progress=False, **kw)


def test_scores_separate_photographs_from_art():
    t = C.DEFAULT_THRESHOLDS
    assert C.photo_rejection(C.photo_scores(photo_like(600, 800, seed=1)), t) is None
    flat = C.photo_rejection(C.photo_scores(vector_art(600, 800)), t)
    assert "few colours" in flat and "little texture" in flat and "flat" in flat
    gradient = np.dstack([np.tile(np.linspace(0, 255, 800, dtype=np.float32), (600, 1))] * 3).astype(np.uint8)
    assert "little texture" in C.photo_rejection(C.photo_scores(gradient), t)
    assert "per-channel grain" in C.photo_rejection(C.photo_scores(grainy_render(600, 800, seed=3)), t)
    gray = cv2.cvtColor(cv2.cvtColor(photo_like(600, 800, seed=8), cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    assert C.photo_rejection(C.photo_scores(gray), t) is None  # monochrome photographs are not "few colours"


def test_collect_keeps_photographs_and_writes_manifest(sources, tmp_path, caplog):
    src, f = sources
    out = tmp_path / "photos"
    with caplog.at_level(logging.INFO, logger=C.__name__):
        manifest = run(src, out)
    kept = {k["source"]: k for k in manifest["kept"]}
    assert set(kept) == {f["photo"], f["big"]}
    reasons = {r["source"]: r["reason"] for r in manifest["rejected"]}
    assert reasons[f["small_copy"]] == f"duplicate of {f['big']}"  # same picture, smaller: dropped
    assert reasons[f["photo_gray"]] == f"duplicate of {f['photo']}"  # same size: the colour one stays
    assert reasons[f["art"]].startswith("not a photograph")
    assert "per-channel grain" in reasons[f["grain"]]
    assert reasons[f["tiny"]].startswith("too small")
    assert reasons[f["corrupt"]].startswith("unreadable")
    assert reasons[f["transparent"]].startswith("transparent")
    assert reasons[str(src / "HPatches_sequences")].startswith("refused: reserved evaluation set name 'hpatches'")
    assert reasons[str(src / "site" / "skimage")].startswith("refused: scikit-image data")
    assert f["reserved"] not in reasons and f["skimage"] not in reasons  # their folders were never walked
    log = caplog.text
    assert "broken.jpg: cannot decode" in log and "Refused" in log and "HPatches_sequences" in log

    big = kept[f["big"]]
    assert (big["width"], big["height"]) == (1024, 768) and (big["source_width"], big["source_height"]) == (1200, 900)
    photo = kept[f["photo"]]
    assert (photo["width"], photo["height"]) == (800, 600)  # never upscaled
    for k in kept.values():
        assert k["package"] is None and k["licence"] is None  # not a Debian package's file
        assert set(k["scores"]) >= {"colours", "gray_levels", "grad", "flat", "channel_corr"}
        assert k["file"].endswith(".jpg") and "/" not in k["file"]
        assert all(c.isalnum() or c in "_." for c in k["file"])
        image = cv2.imread(str(out / k["file"]))
        assert image.shape[:2] == (k["height"], k["width"])
    on_disk = json.loads((out / C.MANIFEST).read_text())
    assert on_disk["kept"] == manifest["kept"] and on_disk["counts"] == {"kept": 2, "rejected": len(reasons)}
    # directly usable as the images: folder of a homography training source
    assert sorted(p.name for p in list_images(out)) == sorted(k["file"] for k in manifest["kept"])


def test_rerun_is_a_no_op_and_adds_new_files(sources, tmp_path):
    src, f = sources
    out = tmp_path / "photos"
    first = run(src, out)
    state = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    manifest_bytes = (out / C.MANIFEST).read_bytes()
    second = run(src, out)
    assert second == first
    assert (out / C.MANIFEST).read_bytes() == manifest_bytes
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir() if p.name != C.MANIFEST} == \
        {k: v for k, v in state.items() if k != C.MANIFEST}

    new = write(src / "later" / "new.jpg", photo_like(600, 800, seed=9))
    write(src / "later" / "photo_again.jpg", photo_like(600, 800, seed=1))  # a copy of a collected one
    third = run(src, out)
    assert {k["source"] for k in third["kept"]} == {f["photo"], f["big"], new}
    again = [r for r in third["rejected"] if r["source"].endswith("photo_again.jpg")]
    assert again and again[0]["reason"] == f"duplicate of {f['photo']}"
    for k in first["kept"]:
        assert (out / k["file"]).stat().st_mtime_ns == state[k["file"]]


def test_interrupted_run_leaves_no_partial_files(sources, tmp_path, monkeypatch):
    src, _ = sources
    out = tmp_path / "photos"
    real_replace = os.replace

    def interrupted(a, b):
        raise KeyboardInterrupt

    monkeypatch.setattr(C.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(src, out)
    assert list(out.iterdir()) == []  # the temporary file was removed, nothing was renamed in
    monkeypatch.setattr(C.os, "replace", real_replace)
    manifest = run(src, out)
    assert len(manifest["kept"]) == 2 and not list(out.glob(f"*{C.PART_SUFFIX}"))


def test_max_images_and_version_names(tmp_path):
    src = tmp_path / "src"
    for i, name in enumerate(["a.jpg", "b.jpg", "c.jpg"]):
        write(src / name, photo_like(600, 800, seed=20 + i))
    manifest = run(src, tmp_path / "out", max_images=2)
    assert len(manifest["kept"]) == 2
    assert [r["reason"] for r in manifest["rejected"]] == ["over --max-images 2"]
    # KDE / MATE layouts: names that differ only by a resolution token are one picture
    assert C.version_key(src / "Elephants_3840x2160.jpg") == C.version_key(src / "Elephants.jpg")
    assert C.version_key(src / "contents/images/1920x1080.png") == C.version_key(src / "contents/images/5120x2880.png")
    assert C.version_key(src / "Wall_1366x768_Portrait.png") == C.version_key(src / "Wall_2048x1536.png")
    assert C.version_key(src / "a.jpg") != C.version_key(src / "b.jpg")


def test_licence_from_copyright_files(tmp_path, monkeypatch):
    doc = tmp_path / "doc"
    (doc / "pics").mkdir(parents=True)
    (doc / "pics" / "copyright").write_text(
        "Format: https://www.debian.org/doc/packaging-manuals/copyright-format/1.0/\n\n"
        "Files: *\nCopyright: someone\nLicense: GPL-2+\n\n"
        "Files: nature/Lake.jpg\n nature/Hill.jpg\nCopyright: a photographer\nLicense: CC-BY-SA-4.0\n\n"
        "Files: 16.04/seeding.jpg\nCopyright: b\nLicense: CC0-1.0\n\n"
        "Files: debian/*\nCopyright: packager\nLicense: MIT\n\n"
        "License: GPL-2+\n text\n")
    (doc / "old").mkdir()
    (doc / "old" / "copyright").write_text(
        "This package is free software; you can redistribute it under the terms of the GNU General\n"
        "Public License as published by the Free Software Foundation; either version 2 of the License,\n"
        "or (at your option) any later version.\n\n - Stones.jpg:\n   Licensed under Creative Commons "
        "Attribution 2.0 License.\n")
    assert C.licence_for("pics", "/usr/share/backgrounds/pics/nature/Hill.jpg", doc) == \
        ("CC-BY-SA-4.0", "DEP-5 Files: nature/Hill.jpg")
    assert C.licence_for("pics", "/usr/share/backgrounds/seeding.jpg", doc)[0] == "CC0-1.0"  # by file name
    assert C.licence_for("pics", "/usr/share/backgrounds/debian/other.jpg", doc) == ("GPL-2+", "DEP-5 Files: *")
    assert C.licence_for("old", "/usr/share/backgrounds/Stones.jpg", doc)[0] == "CC-BY-2.0"
    assert C.licence_for("old", "/usr/share/backgrounds/Other.jpg", doc) == \
        ("GPL-2+ / CC-BY-2.0", "free text, package-wide")
    assert C.licence_for("missing", "/x.jpg", doc) == (None, None)

    # the manifest records the owning package (dpkg -S) and its licence
    src = tmp_path / "src" / "nature"
    lake = write(src / "Lake.jpg", photo_like(600, 800, seed=30))
    monkeypatch.setattr(C, "dpkg_owners", lambda paths: {str(p): "pics" for p in paths})
    (k,) = C.collect([src], tmp_path / "out", progress=False, doc_root=doc)["kept"]
    assert (k["source"], k["package"], k["licence"]) == (lake, "pics", "CC-BY-SA-4.0")
    assert k["file"].startswith("pics_")


def test_cli_help_and_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        C.main(["--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--min-side" in text and "default: 480" in text and "default: 1024" in text
    write(tmp_path / "src" / "p.jpg", photo_like(600, 800, seed=40))
    assert C.main(["--from", str(tmp_path / "src"), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    assert len(json.loads((tmp_path / "out" / C.MANIFEST).read_text())["kept"]) == 1
