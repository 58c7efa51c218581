"""Shared test fixtures.

``SGFORMER_TEST_HIDE=mod1,mod2`` makes those top-level modules unimportable for the whole run (a
meta-path finder installed before any test module is imported), so that the suite can be run as if
optional packages (torchvision, the baseline wheels) were not installed.
"""

import importlib
import importlib.abc
import importlib.util
import os
import sys
from pathlib import Path

import pytest


class _Hide(importlib.abc.MetaPathFinder):
    def __init__(self, names):
        self.names = set(names)

    def find_spec(self, fullname, path=None, target=None):
        if fullname.split(".")[0] in self.names:
            raise ModuleNotFoundError(f"No module named {fullname!r} (hidden by SGFORMER_TEST_HIDE)", name=fullname)
        return None


_HIDDEN = [m.strip() for m in os.environ.get("SGFORMER_TEST_HIDE", "").split(",") if m.strip()]
if _HIDDEN:
    for _m in [m for m in sys.modules if m.split(".")[0] in _HIDDEN]:
        del sys.modules[_m]
    sys.meta_path.insert(0, _Hide(_HIDDEN))


CHECKOUT_PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"


def load_job(name: str):
    """A pipeline module: the installed ``sgformer_hloc.pipelines`` (plain ``pytest``), else the
    checkout's ``pipelines`` (``python -m pytest`` from the repo root without an install, or when
    the installed one is another checkout's: an editable install elsewhere must not stand in for
    the jobs of the checkout under test)."""
    try:
        spec = importlib.util.find_spec("sgformer_hloc.pipelines")
    except ModuleNotFoundError:
        spec = None
    places = [Path(p).resolve() for p in (spec.submodule_search_locations or [])] if spec else []
    if spec is None or (CHECKOUT_PIPELINES.is_dir() and CHECKOUT_PIPELINES not in places):
        return importlib.import_module(f"pipelines.{name}")
    return importlib.import_module(f"sgformer_hloc.pipelines.{name}")


@pytest.fixture
def one_torch_thread():
    """On a shared 2-core machine torch's 2-thread OpenMP pool spins against other processes
    (a LoFTR forward at 160x120 measured 7 s with 2 threads vs 0.9 s with 1); use one thread."""
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield torch
    torch.set_num_threads(before)


def run_python(code: str, *args, env: dict[str, str] | None = None, unset: tuple[str, ...] = (),
               check: bool = False) -> "subprocess.CompletedProcess[str]":
    """``python -c CODE ARGS...`` in a fresh interpreter (this one's executable; text output
    captured). ``env``: variables added to this process's environment, ``unset``: variables left
    out of it; ``check``: raise when it fails. Test modules take it as ``from conftest import
    run_python``, as :func:`load_job`."""
    import subprocess

    full_env = {k: v for k, v in os.environ.items() if k not in unset} | (env or {})
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], env=full_env, capture_output=True,
                          text=True, check=check)
