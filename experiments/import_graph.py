"""The import graph of the ``sssjax`` package, drawn from the code's imports (docs/imports.md).

    python experiments/import_graph.py            # rewrites docs/imports.md
    python experiments/import_graph.py --check    # exit 1 if docs/imports.md is not current

Every ``import`` / ``from ... import`` of an ``sssjax`` module (function-level ones included) is an
edge; modules are grouped by the layers of docs/design.md ("Layers"), lowest first:
numerics (``sssjax/*.py``, ``models/``, ``predictors/``, ``sim/``, ``kernels/``), ``io``, ``jobs``, and
the CLI. An upward arrow is an edge from a lower layer to a higher one; the graph is written with
their count (``tests/test_layers.py`` fails on any).
"""

from __future__ import annotations

import ast
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "sssjax"
LAYERS = ("numerics", "io", "jobs", "cli")


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) > 1 and parts[1] in ("io", "jobs"):
        return parts[1]
    return "cli" if module == "sssjax.cli" else "numerics"


def edges(package: Path = PACKAGE) -> set[tuple[str, str]]:
    """``(importer, imported)`` pairs between modules of the package."""
    modules = {module_name(p): p for p in package.rglob("*.py")}
    out: set[tuple[str, str]] = set()
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # ``from pkg import sub`` imports the submodule; other names come from ``pkg`` itself
                subs = [f"{node.module}.{a.name}" for a in node.names]
                targets = [t if t in modules else node.module for t in subs]
            for t in targets:
                while t and t not in modules:  # sssjax.io.run.load_run_meta -> sssjax.io.run
                    t = t.rpartition(".")[0]
                if t and t != name and t != "sssjax":
                    out.add((name, t))
    return out


def upward(es: set[tuple[str, str]]) -> list[tuple[str, str]]:
    return sorted((a, b) for a, b in es if LAYERS.index(layer(b)) > LAYERS.index(layer(a)))


def cycles(es: set[tuple[str, str]]) -> list[list[str]]:
    """The import cycles: strongly connected components of more than one module (Tarjan)."""
    succ: dict[str, list[str]] = {}
    for a, b in es:
        succ.setdefault(a, []).append(b)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in succ.get(v, []):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted({m for e in es for m in e}):
        if v not in index:
            visit(v)
    return sorted(out)


def graph_markdown(package: Path = PACKAGE) -> str:
    es = edges(package)
    up = upward(es)
    loops = cycles(es)
    between = Counter((layer(a), layer(b)) for a, b in es if layer(a) != layer(b))
    lines = [
        "# The import graph of sssjax",
        "",
        "Drawn from the code's imports by `experiments/import_graph.py` (do not edit by hand;",
        "`tests/test_layers.py` checks that this file is current). Layers as in docs/design.md",
        f'("Layers"), lowest first: {", ".join(LAYERS)}. Upward arrows (a lower layer importing a',
        f"higher one): **{len(up)}**. Import cycles: **{len(loops)}**"
        + ("".join(f"; {' <-> '.join(c)}" for c in loops) + "." if loops else "."),
        "",
        "## Between layers (number of module imports)",
        "",
        "```mermaid",
        "graph TD",
    ]
    for (a, b), n in sorted(between.items()):
        lines.append(f"  {a} -->|{n}| {b}")
    lines += ["```", "", "## Modules", "", "```mermaid", "graph TD"]
    by_layer: dict[str, list[str]] = {}
    for m in sorted({m for e in es for m in e}):
        by_layer.setdefault(layer(m), []).append(m)
    for lay in LAYERS:
        lines.append(f"  subgraph {lay}")
        lines += [f"    {m.replace('.', '_')}[{m}]" for m in by_layer.get(lay, [])]
        lines.append("  end")
    for a, b in sorted(es):
        lines.append(f"  {a.replace('.', '_')} --> {b.replace('.', '_')}")
    lines += ["```", ""]
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    doc = ROOT / "docs" / "imports.md"
    text = graph_markdown()
    if "--check" in argv:
        if not doc.is_file() or doc.read_text() != text:
            print(f"{doc}: not current; run python experiments/import_graph.py", file=sys.stderr)
            return 1
        return 0
    doc.write_text(text)
    print(f"{doc}: {len(edges())} imports, {len(upward(edges()))} upward")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
