"""The layers of docs/architecture.md, read from the source: every import of ``ssp/`` and ``app/``
(those inside functions included, parsed with :mod:`ast`) goes to the module's own layer or a
lower one, the model packages never import each other, and the import graph has no cycle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: Bottom to top; a module belongs to the first (longest) prefix that names it.
LAYERS: list[tuple[str, ...]] = [
    ("ssp.core",),
    ("ssp.data",),
    ("ssp.contracts",),
    ("ssp.evaluation", "ssp.training"),
    ("ssp.models.ssp", "ssp.models.social_lstm"),
    ("ssp.registry",),
    ("ssp.commands", "ssp.cli"),
    ("app",),
]
MODELS = ("ssp.models.ssp", "ssp.models.social_lstm")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in ("ssp", "app") for p in sorted((ROOT / pkg).rglob("*.py"))}


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules ``name`` imports anywhere in its body (resolved to known modules)."""
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join([*pkg, base] if base else pkg)
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {m: imported(m, p, known) for m, p in mods.items()}


def layer_of(module: str) -> int:
    best, level = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, level = len(p), i
    if level is None:
        raise AssertionError(f"{module} is in no layer of LAYERS (docs/architecture.md)")
    return level


def find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(g.get(m, ())):
            if state.get(n) == 1:
                return stack[stack.index(n):] + [n]
            if n not in state and (c := visit(n)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(g):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_import_graph_is_acyclic():
    assert find_cycle(graph()) is None, " -> ".join(find_cycle(graph()) or [])


def test_modules_import_only_their_own_or_lower_layers():
    bad = [f"{m} (layer {layer_of(m)}) imports {n} (layer {layer_of(n)})"
           for m, deps in graph().items() for n in sorted(deps) if layer_of(n) > layer_of(m)]
    assert not bad, "\n".join(bad)


def test_models_never_import_each_other():
    def model(m: str) -> str | None:
        return next((p for p in MODELS if m == p or m.startswith(p + ".")), None)

    bad = [f"{m} imports {n}" for m, deps in graph().items() for n in deps
           if model(m) and model(n) and model(m) != model(n)]
    assert not bad, "\n".join(bad)


def test_the_checks_see_function_level_imports_and_cycles(tmp_path):
    """The checker itself: an import inside a function counts, and a two-module cycle is found."""
    (tmp_path / "a.py").write_text("def f():\n    from b import x\n")
    (tmp_path / "b.py").write_text("import a\nx = 1\n")
    g = {m: imported(m, tmp_path / f"{m}.py", {"a", "b"}) for m in ("a", "b")}
    assert g == {"a": {"b"}, "b": {"a"}}
    assert find_cycle(g) in (["a", "b", "a"], ["b", "a", "b"])
    with pytest.raises(AssertionError, match="no layer"):
        layer_of("elsewhere.module")
