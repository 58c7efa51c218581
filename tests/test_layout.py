"""The repo's layout: ``pipelines/`` holds one module per job, and no job imports another.

Library code lives in ``sgformer_hloc/`` and the shared CLI plumbing in ``sgformer_hloc/jobs.py``;
a module of ``pipelines/`` keeps its job's own flow (``JOB``, ``main``, ``cli``) and imports the
library only. Checked on the sources with :mod:`ast` (nothing is imported here).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from sgformer_hloc.cli import JOBS

PIPELINES = Path(__file__).resolve().parents[1] / "pipelines"
MODULES = sorted(p for p in PIPELINES.glob("*.py") if p.name != "__init__.py")
PIPELINE_PACKAGES = ("pipelines", "sgformer_hloc.pipelines")


def _is_pipeline(module: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in PIPELINE_PACKAGES)


def pipeline_imports(path: Path) -> list[str]:
    """Every import of ``path`` that reaches into ``pipelines/``, as ``line: statement``."""
    bad: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.ImportFrom):
            names = ", ".join(a.name for a in node.names)
            if node.level > 0:  # from . import x, from .x import y, from .. import z
                bad.append((node.lineno, f"from {'.' * node.level}{node.module or ''} import {names}"))
            elif node.module and _is_pipeline(node.module):
                bad.append((node.lineno, f"from {node.module} import {names}"))
        elif isinstance(node, ast.Import):
            bad += [(node.lineno, f"import {a.name}") for a in node.names if _is_pipeline(a.name)]
    return [f"{line}: {text}" for line, text in sorted(bad)]


def test_the_job_modules_are_found():
    assert {p.stem for p in MODULES} >= {"localize", "aachen", "demo", "reconstruct", "hpatches", "megadepth",
                                         "divergence"}


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_no_pipeline_imports_another(path):
    bad = pipeline_imports(path)
    assert not bad, f"pipelines/{path.name} imports pipeline modules (move the shared code to sgformer_hloc/):\n" + \
        "\n".join(bad)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: p.name)
def test_every_pipeline_module_is_a_job(path):
    """``JOB``, ``main`` and ``cli`` at the top level, and the ``sgformer-hloc`` dispatcher knows the job:
    shared helpers (a ``_common.py``) belong in the library."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = {t.id for node in tree.body if isinstance(node, ast.Assign) for t in node.targets
             if isinstance(t, ast.Name)}
    names |= {node.name for node in tree.body if isinstance(node, ast.FunctionDef)}
    assert {"JOB", "main", "cli"} <= names, f"pipelines/{path.name} lacks {sorted({'JOB', 'main', 'cli'} - names)}"
    job = next(node.value.value for node in tree.body if isinstance(node, ast.Assign)
               and any(isinstance(t, ast.Name) and t.id == "JOB" for t in node.targets))
    assert JOBS[job][0] == f"sgformer_hloc.pipelines.{path.stem}"


def test_the_check_catches_pipeline_imports(tmp_path):
    src = tmp_path / "job.py"
    src.write_text("from . import localize as L\nfrom ._common import x\nimport pipelines.aachen\n"
                   "from pipelines import hpatches\nfrom sgformer_hloc.pipelines.megadepth import read_pairs\n"
                   "import sgformer_hloc.pipelines\n\ndef f():\n    from .reconstruct import plot_model\n"
                   "from sgformer_hloc import jobs\nimport sgformer_hloc.pipelines_extra\nimport numpy\n")
    assert [line.split(":")[0] for line in pipeline_imports(src)] == ["1", "2", "3", "4", "5", "6", "9"]
