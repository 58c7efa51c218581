"""pycolmap's bundled zlib-ng breaks zlib users loaded after it (Python's zlib, Pillow, OpenCV's PNG
writer): every module of the package must leave later PNG writes safe, whatever is imported next."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import sgformer_hloc

REPO = Path(__file__).resolve().parents[1]
MODULES = sorted(m.name for m in pkgutil.walk_packages(sgformer_hloc.__path__, "sgformer_hloc.")
                 if not m.name.endswith("__main__"))

WRITE_PNGS = """
import numpy as np, zlib
zlib.compress(b"x" * 100000)
import cv2
assert cv2.imwrite(r"{out}/a.png", np.zeros((8, 8), np.uint8))
import PIL.Image
PIL.Image.fromarray(np.zeros((8, 8), np.uint8)).save(r"{out}/b.png")
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
plt.plot([0, 1]); plt.savefig(r"{out}/c.png")
print("ok")
"""


@pytest.mark.parametrize("first", ["sgformer_hloc", "sgformer_hloc.colmap", "sgformer_hloc.viz",
                                   "sgformer_hloc.dense", "sgformer_hloc.retrieval"])
def test_pycolmap_after_the_library_leaves_png_writes_safe(first, tmp_path):
    code = f"import {first}\nimport pycolmap\n" + WRITE_PNGS.format(out=tmp_path)
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]


def test_every_module_imports_in_a_fresh_interpreter():
    """Every module of the package imports (alphabetical order, one fresh interpreter)."""
    code = "import importlib, sys\nfor m in sys.argv[1:]:\n    importlib.import_module(m)\nprint('ok')"
    r = subprocess.run([sys.executable, "-c", code, *MODULES], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
