"""The package's layering, read from the source with `ast` (nothing is imported): io/ reads and writes
files and imports only io, errors and lightfield; models never import train; no two modules import each
other, directly or round a loop (imports inside functions count: a lazy import is still a dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "iimdepth"


def _modules() -> dict[str, Path]:
    out = {}
    for f in sorted((SRC / PACKAGE).rglob("*.py")):
        parts = list(f.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = f
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules that module `name` imports, anywhere in its file."""
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".") if is_pkg else name.split(".")[:-1]
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            # `from pkg import mod` imports the module pkg.mod; `from mod import name` the module mod
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in modules:  # `import a.b.c` where c is a name: the deepest module
                t = t.rpartition(".")[0]
            if t and t != name and t.startswith(PACKAGE + "."):
                found.add(t)
    return found


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: _imports(m, p, modules) for m, p in modules.items()}


def test_the_import_reader_sees_known_imports():
    g = _graph()
    assert "iimdepth.io.atomic" in g["iimdepth.io.images"]  # a module-level import
    assert "iimdepth.io.inputs" in g["iimdepth.commands.info"]  # an import inside a function
    assert "iimdepth.pipeline" in g["iimdepth.batch"]


def test_io_imports_only_io_errors_and_lightfield():
    allowed = ("iimdepth.io", "iimdepth.errors", "iimdepth.lightfield")
    bad = {m: sorted(t for t in deps if not any(t == a or t.startswith(a + ".") for a in allowed))
           for m, deps in _graph().items() if m == "iimdepth.io" or m.startswith("iimdepth.io.")}
    assert {m: d for m, d in bad.items() if d} == {}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_loop():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_models_never_import_train():
    bad = {m: sorted(t for t in deps if t == "iimdepth.train" or t.startswith("iimdepth.train."))
           for m, deps in _graph().items()
           if m == "iimdepth.models" or m.startswith("iimdepth.models.")}
    assert {m: d for m, d in bad.items() if d} == {}
