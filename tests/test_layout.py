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


# ----------------------------------------------------------------------------------------------
# The library: no import cycles (imports inside functions counted), no oversized files

LIBRARY = Path(__file__).resolve().parents[1] / "sgformer_hloc"
MAX_LINES = 800


def _module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path) -> dict[str, set[str]]:
    """{module: the modules of ``root``'s package it imports}, from every import statement of
    every module (function-level ones too); ``from pkg import name`` counts as importing
    ``pkg.name`` when that is a module, else ``pkg``."""
    files = {_module_name(p, root): p for p in root.rglob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, path in files.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                for alias in node.names:
                    name = f"{target}.{alias.name}"
                    hit = name if name in files else target if target in files else None
                    if hit and hit != mod:
                        graph[mod].add(hit)
            elif isinstance(node, ast.Import):
                graph[mod].update(a.name for a in node.names if a.name in files and a.name != mod)
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(cycles)


def test_no_import_cycles_in_the_library():
    cycles = import_cycles(import_graph(LIBRARY))
    assert not cycles, "import cycles (give the shared piece one home below both):\n" + \
        "\n".join(" <-> ".join(c) for c in cycles)


def test_the_cycle_check_sees_function_level_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .b import x\n")
    (pkg / "b.py").write_text("def f():\n    from . import a\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "c.py").write_text("from ..a import y\nimport pkg.sub\n")
    (pkg / "d.py").write_text("from pkg.sub import c\n")
    assert import_cycles(import_graph(pkg)) == [["pkg.a", "pkg.b"]]
    (pkg / "sub" / "__init__.py").write_text("from pkg import d\n")
    assert import_cycles(import_graph(pkg)) == [["pkg.a", "pkg.b"], ["pkg.d", "pkg.sub", "pkg.sub.c"]]


def _oversized(root: Path, most: int) -> dict[str, int]:
    return {str(p.relative_to(root)): n for p in sorted(root.rglob("*.py"))
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > most}


def test_no_library_file_is_oversized():
    long = _oversized(LIBRARY, MAX_LINES)
    assert not long, f"split these by concern (over {MAX_LINES} lines): {long}"


#: a job is its options and the order of its steps; the steps live in the library
MAX_JOB_LINES = 400


def test_no_job_file_is_oversized():
    long = _oversized(PIPELINES, MAX_JOB_LINES)
    assert not long, f"move the library parts of these jobs to sgformer_hloc/ (over {MAX_JOB_LINES} lines): {long}"


def test_the_size_checks_count_lines(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n" * 5)
    (tmp_path / "sub" / "b.py").write_text("x = 1\n" * 3)
    assert _oversized(tmp_path, 4) == {"a.py": 5} and _oversized(tmp_path, 2) == {"a.py": 5, "sub/b.py": 3}


def test_the_sfm_package_and_the_submissions_module_are_the_homes():
    """SfM lives in the library's ``sfm/`` package (the reconstruct job imports it, not the other
    way round), and one module reads, validates and scores localization submissions: the others
    that judge submissions import it rather than keep their own copy."""
    graph = import_graph(LIBRARY)
    assert {"sgformer_hloc.sfm.mapping", "sgformer_hloc.sfm.calibration", "sgformer_hloc.sfm.reference",
            "sgformer_hloc.sfm.checks", "sgformer_hloc.sfm.summary", "sgformer_hloc.sfm.options"} <= set(graph)
    for user in ("sgformer_hloc.localization", "sgformer_hloc.aachen"):
        assert "sgformer_hloc.submissions" in graph[user], user
    assert not graph["sgformer_hloc.submissions"] & {"sgformer_hloc.localization", "sgformer_hloc.aachen",
                                                      "sgformer_hloc.datasets"}
    tree = ast.parse((LIBRARY / "datasets.py").read_text(encoding="utf-8"))
    defined = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert not defined & {"validate_submission", "read_ground_truth"}, "submissions are judged in submissions.py"


def test_dense_main_reads_as_the_steps_of_a_run():
    tree = ast.parse((LIBRARY / "dense" / "__init__.py").read_text(encoding="utf-8"))
    main = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main")
    assert main.end_lineno - main.lineno + 1 < 100
