"""A training scene's photos from a local folder: stride, resizing, EXIF-date order, refusals, resume."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from sgformer_hloc.train.data.scene import exif_date, prepare_scene


def _jpeg(image: np.ndarray, date: str | None = None) -> bytes:
    """JPEG bytes, with an APP1 (Exif) segment holding ``date`` when given."""
    data = cv2.imencode(".jpg", image)[1].tobytes()
    if date is None:
        return data
    payload = b"Exif\x00\x00MM\x00*" + date.encode() + b"\x00"
    return data[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + data[2:]


@pytest.fixture
def photos(tmp_path):
    rng = np.random.default_rng(0)
    folder = tmp_path / "clone" / "images"
    folder.mkdir(parents=True)
    dates = ["2020:05:01 10:00:03", None, "2020:05:01 10:00:01", "2020:05:01 10:00:02"]
    for name, date in zip(["a.JPG", "b.JPG", "c.JPG", "d.JPG"], dates):
        (folder / name).write_bytes(_jpeg(rng.integers(0, 255, (300, 400, 3), dtype=np.uint8), date))
    return folder


def test_exif_order_resize_and_resume(photos, tmp_path):
    assert exif_date(photos / "c.JPG") == "2020:05:01 10:00:01" and exif_date(photos / "b.JPG") is None
    out = tmp_path / "scene"
    got = prepare_scene(photos, out, max_side=200, order="exif", note="repo @ abc")
    # undated first, then by date; re-encoded as .jpg at a longest side of 200
    assert got["images"] == ["000_b.jpg", "001_c.jpg", "002_d.jpg", "003_a.jpg"]
    assert sorted(p.name for p in (out / "images").iterdir()) == got["images"]
    assert cv2.imread(str(out / "images" / "001_c.jpg")).shape == (150, 200, 3)
    assert "EXIF date order" in (out / "SOURCE.txt").read_text() and "repo @ abc" in (out / "SOURCE.txt").read_text()
    stamp = (out / "images" / "003_a.jpg").stat().st_mtime_ns
    prepare_scene(photos, out, max_side=200, order="exif")  # a rerun writes nothing again
    assert (out / "images" / "003_a.jpg").stat().st_mtime_ns == stamp


def test_every_kth_copied_as_is(photos, tmp_path):
    got = prepare_scene(photos, tmp_path / "s", every=2)
    assert got["images"] == ["a.JPG", "c.JPG"]
    assert (tmp_path / "s" / "images" / "c.JPG").read_bytes() == (photos / "c.JPG").read_bytes()


def test_refusals(photos, tmp_path):
    reserved = tmp_path / "hpatches-sequences-release" / "v_x"
    reserved.mkdir(parents=True)
    (reserved / "1.ppm").write_bytes(b"P6 1 1 255\n\x00\x00\x00")
    with pytest.raises(ValueError, match="reserved"):
        prepare_scene(reserved, tmp_path / "o")
    with pytest.raises(ValueError, match="every"):
        prepare_scene(photos, tmp_path / "o", every=0)
    with pytest.raises(FileNotFoundError, match="not found"):
        prepare_scene(tmp_path / "missing", tmp_path / "o2")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="No images"):
        prepare_scene(tmp_path / "empty", tmp_path / "o2")
