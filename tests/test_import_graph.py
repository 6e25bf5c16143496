"""The import graph of the project: layers import one way and no modules import each other.

Every import counts, including those inside functions and under ``TYPE_CHECKING``: an import moved into a
function hides a cycle from the interpreter, not from the design. Layers, lowest first: ``common`` <- ``services``
<- ``cli`` / ``bench`` / ``scripts``; a module may import its own layer or lower ones. An explicit re-export
(``from x import y as y``) is a second answer to "where does y live?" and is refused too.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "services", "cli", "bench", "scripts")
LAYER = {"common": 0, "services": 1, "cli": 2, "bench": 2, "scripts": 2}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def project_modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            if "__pycache__" not in p.parts:
                out[module_name(p)] = p
    return out


def _resolve(name: str, modules: Mapping[str, Path]) -> str | None:
    """The project module ``name`` is, or the closest package above it that is one; None outside the project."""
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in modules:
            return cand
        parts.pop()
    return None


def imports_of(path: Path, modules: Mapping[str, Path], me: str | None = None) -> set[str]:
    """Project modules imported anywhere in ``path`` (``from pkg import sub`` counts as importing ``pkg.sub``);
    ``me``: the module's own name (default: from its path in the tree), never counted."""
    tree = ast.parse(path.read_text(), filename=str(path))
    me = module_name(path) if me is None else me
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module is not None and node.level == 0:
            names = [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            target = _resolve(n, modules)
            if target is not None and target != me:
                out.add(target)
    return out


def graph() -> dict[str, set[str]]:
    modules = project_modules()
    return {m: imports_of(p, modules) for m, p in modules.items()}


def cycles(g: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted; sorted list."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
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

    for v in sorted(g):
        if v not in index:
            visit(v)
    return sorted(out)


def upward(g: Mapping[str, Iterable[str]]) -> list[tuple[str, str]]:
    """(importer, imported) pairs where a lower layer imports a higher one."""
    bad = []
    for a, targets in g.items():
        for b in targets:
            if LAYER[b.split(".")[0]] > LAYER[a.split(".")[0]]:
                bad.append((a, b))
    return sorted(bad)


def test_cycle_and_layer_checks_find_what_they_look_for() -> None:
    g = {
        "common.a": {"common.b"},
        "common.b": {"common.c"},
        "common.c": {"common.a"},
        "common.d": {"common.a"},
        "services.x": {"common.d"},
        "common.e": {"services.x"},
    }
    assert cycles(g) == [["common.a", "common.b", "common.c"]]
    assert upward(g) == [("common.e", "services.x")]
    assert cycles({"common.a": {"common.b"}, "common.b": set()}) == []


def test_resolution_sees_function_local_and_submodule_imports(tmp_path: Path) -> None:
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from common.wire import messages\n    import common.config\n")
    mods = {"common.wire": ROOT, "common.wire.messages": ROOT, "common.config": ROOT}
    assert imports_of(src, mods, me="m") == {"common.wire.messages", "common.config"}


def test_no_import_cycles() -> None:
    found = cycles(graph())
    assert not found, "modules that import each other (directly or round a loop): " + "; ".join(
        " <-> ".join(c) for c in found
    )


def concepts(g: Mapping[str, Iterable[str]]) -> dict[str, set[str]]:
    """The graph between ``common``'s concepts: a module of a subpackage stands for it (``common.wire.codec`` ->
    ``common.wire``), a top-level module for itself (``common.config``); edges inside one concept dropped."""

    def concept(m: str) -> str:
        return ".".join(m.split(".")[:2])

    out: dict[str, set[str]] = {}
    for a, targets in g.items():
        if a.startswith("common."):
            out.setdefault(concept(a), set()).update(
                concept(b) for b in targets if b.startswith("common.") and concept(b) != concept(a)
            )
    return out


def test_concept_graph_check_finds_a_loop_between_subpackages() -> None:
    g = {"common.wire.codec": {"common.rl.reward"}, "common.rl.ppo": {"common.wire.messages"}}
    assert cycles(concepts(g)) == [["common.rl", "common.wire"]]  # no module cycle, a concept cycle


def test_common_subpackages_import_each_other_one_way() -> None:
    """No two concepts of ``common`` depend on each other (e.g. wire -> rl and rl -> wire), even when no single pair of
    modules forms a cycle: the subpackages stay layers."""
    found = cycles(concepts(graph()))
    assert not found, "subpackages that import each other: " + "; ".join(" <-> ".join(c) for c in found)


def test_layers_import_downwards_only() -> None:
    bad = upward(graph())
    assert not bad, "upward imports: " + ", ".join(f"{a} -> {b}" for a, b in bad)


@pytest.mark.parametrize("pkg", ["common", "services"])
def test_no_re_export_shims(pkg: str) -> None:
    """``from x import y as y`` (the explicit re-export idiom) is nowhere in the library or the services."""
    shims = []
    for p in sorted((ROOT / pkg).rglob("*.py")):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.ImportFrom):
                shims += [f"{p.relative_to(ROOT)}: {a.name}" for a in node.names if a.asname == a.name]
    assert not shims, "re-exports: " + ", ".join(shims)
