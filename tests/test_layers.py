"""The import graph obeys the layers of docs/design.md: numerics (the predictors among them)
import no I/O, jobs, CLI or hardware layer; io imports no jobs; nothing in sssjax imports hw
(outside the CLI's acquire and demo verbs)."""

from __future__ import annotations

import ast
from pathlib import Path
from conftest import CHILD_TIMEOUT

ROOT = Path(__file__).resolve().parents[1] / "sssjax"
# Orchestration, allowed to read and write: the CLI (the composition root). The verbs are jobs/;
# the trainer's pure loop (sssjax.train) is numerics, its run folder io/run.py.
ORCHESTRATION = {"cli"}
UPPER = ("sssjax.io", "sssjax.jobs", "sssjax.cli", "hw")


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def _layer(path: Path) -> str:
    rel = path.relative_to(ROOT)
    if rel.parts[0] in ("io", "jobs"):
        return rel.parts[0]
    return "orchestration" if rel.stem in ORCHESTRATION and len(rel.parts) == 1 else "numerics"


def test_numerics_import_no_io_jobs_or_hw():
    """Every numerics module (sssjax/*.py but the CLI, models/, sim/, kernels/; the trainer
    sssjax.train and sssjax.predictors among them) imports nothing from sssjax.io, sssjax.jobs,
    the CLI or hw; io imports no jobs or hw. The trainer used to be an exception (it wrote the
    run folder)."""
    upward = []
    for path in sorted(ROOT.rglob("*.py")):
        layer = _layer(path)
        for name in _imports(path):
            if layer == "numerics" and name.startswith(UPPER):
                upward.append(f"{path.relative_to(ROOT.parent)} imports {name}")
            if layer == "io" and name.startswith(("sssjax.jobs", "sssjax.cli", "hw")):
                upward.append(f"{path.relative_to(ROOT.parent)} imports {name}")
    assert not upward, "\n".join(upward)


def test_the_package_exposes_its_modules_lazily():
    """`import sssjax` starts no JAX (so the CLI can set XLA's host devices first), and every name
    in sssjax.__all__ is a submodule reachable as an attribute."""
    import subprocess
    import sys

    script = (
        "import sys, sssjax\n"
        "assert 'jax' not in sys.modules, 'import sssjax imported jax'\n"
        "mods = [getattr(sssjax, n) for n in sssjax.__all__]\n"
        "assert all(m.__name__ == 'sssjax.' + n for m, n in zip(mods, sssjax.__all__))\n"
        "print('OK')\n"
    )
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=CHILD_TIMEOUT)
    assert res.returncode == 0 and "OK" in res.stdout, res.stderr[-2000:]


def test_no_function_over_80_lines_but_named_transcriptions():
    """No function in sssjax/ is longer than 80 lines (docstring included) unless the comment just
    above it (and its decorators) names the paper's algorithm it transcribes ("# Transcription:")."""
    long = []
    for path in sorted(ROOT.rglob("*.py")):
        lines = path.read_text().splitlines()
        for node in ast.walk(ast.parse("\n".join(lines))):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            if node.end_lineno - node.lineno + 1 <= 80:
                continue
            first = min([node.lineno] + [d.lineno for d in node.decorator_list]) - 1  # 0-based
            above = []
            i = first - 1
            while i >= 0 and lines[i].lstrip().startswith("#"):
                above.insert(0, lines[i].strip())
                i -= 1
            if not any(c.startswith("# Transcription:") for c in above):
                n = node.end_lineno - node.lineno + 1
                long.append(f"{path.relative_to(ROOT.parent)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "\n".join(long)


def test_the_import_graph_document_is_current():
    """docs/imports.md is what experiments/import_graph.py draws from today's imports, and that
    graph has no upward arrow and no import cycle (function-level imports included)."""
    import importlib.util

    path = ROOT.parent / "experiments" / "import_graph.py"
    spec = importlib.util.spec_from_file_location("import_graph", path)
    graph = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(graph)
    es = graph.edges()
    assert ("sssjax.jobs.evaluate", "sssjax.predictors") in es  # edges are read from the code
    assert not graph.upward(es) and not graph.cycles(es)
    doc = ROOT.parent / "docs" / "imports.md"
    assert doc.read_text() == graph.graph_markdown(), "docs/imports.md is stale: run python experiments/import_graph.py"
