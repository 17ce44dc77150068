"""Imports point down only (DESIGN.md "Layout"): cli -> train | eval -> datasets | model -> labeling ->
records -> inputs, vocab, confio, atomic, executors. Siblings (train / eval, datasets / model) never import each
other, and no two modules import each other round a cycle. Imports inside functions count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "srwm"

#: package (or top-level module) under srwm -> layer; an import may only go to a lower layer or stay
#: inside its own package
LAYERS = {
    "cli": 5,
    "train": 4, "eval": 4,
    "datasets": 3, "model": 3,
    "labeling": 2,
    "records": 1, "timebase": 1,
    "inputs": 0, "vocab": 0, "confio": 0, "atomic": 0, "sched": 0, "executors": 0,
    "srwm": 0,  # the package's own (empty) __init__, imported for its location
}


def _module_name(root: Path, path: Path) -> str:
    parts = (root.name,) + path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _resolve(root: Path, name: str) -> str | None:
    """The srwm module a dotted name refers to (a module file or package), else None."""
    parts = name.split(".")
    while parts and parts[0] == root.name:
        rel = Path(*parts[1:]) if len(parts) > 1 else Path()
        if (root / rel).with_suffix(".py").is_file() or (root / rel / "__init__.py").is_file():
            return ".".join(parts)
        parts = parts[:-1]
    return None


def import_edges(root: Path) -> list[tuple[str, str, int]]:
    """Every (importer, imported module, line) among the modules under ``root``, at any depth."""
    edges = []
    for path in sorted(root.rglob("*.py")):
        mod = _module_name(root, path)
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                names = [f"{base}.{a.name}" for a in node.names] + [base]
            else:
                continue
            targets = {t for t in (_resolve(root, n) for n in names) if t}
            # `from pkg import sub` names the submodule; `from pkg.mod import fn` names pkg.mod only
            for t in sorted(targets):
                if not any(o != t and o.startswith(t + ".") for o in targets) and t != mod:
                    edges.append((mod, t, node.lineno))
    return edges


def _unit(mod: str) -> str:
    parts = mod.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def violations(root: Path, layers: dict[str, int]) -> list[str]:
    """Upward or sideways imports between units, units missing from ``layers``, and import cycles."""
    out = []
    edges = import_edges(root)
    for a, b, line in edges:
        ua, ub = _unit(a), _unit(b)
        if ua == ub or ua == root.name:
            continue
        if ua not in layers or ub not in layers:
            out.append(f"{a}:{line} imports {b}: {ua if ua not in layers else ub!r} has no layer")
        elif layers[ub] >= layers[ua]:
            kind = "sideways" if layers[ub] == layers[ua] else "upward"
            out.append(f"{a}:{line} imports {b}: {kind} ({ua} is layer {layers[ua]}, {ub} layer {layers[ub]})")
    graph: dict[str, set[str]] = {}
    for a, b, _ in edges:
        if not b.startswith(a + "."):  # a package importing its own submodules is not a cycle
            graph.setdefault(a, set()).add(b)
    state: dict[str, int] = {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                out.append("cycle: " + " -> ".join(stack[stack.index(nxt):] + [node, nxt]) if nxt in stack
                           else f"cycle: {node} -> {nxt}")
            elif nxt not in state:
                visit(nxt, stack + [node])
        state[node] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [])
    return out


def test_srwm_imports_point_down_only():
    assert import_edges(ROOT), "no srwm imports found: the walker is broken"
    assert violations(ROOT, LAYERS) == []


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    root = tmp_path / "srwm"
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    for d in {p.parent for p in root.rglob("*.py")} | {root}:
        (d / "__init__.py").touch()
    return root


@pytest.mark.parametrize("importer, text, expect", [
    ("records/io.py", "def f():\n    from srwm.train.loop import run\n", "upward"),  # inside a function
    ("train/loop.py", "from srwm.eval import rules\n", "sideways"),
    ("datasets/w.py", "from srwm.model.inputs import x\n", "sideways"),
    ("labeling/x.py", "import srwm.cli.main\n", "upward"),
    ("model/m.py", "from ..records.io import f\nfrom srwm import vocab\n", None),  # relative, downward: fine
])
def test_checker_flags_upward_and_sideways_imports(tmp_path, importer, text, expect):
    files = {"records/io.py": "", "train/loop.py": "", "eval/rules.py": "", "model/inputs.py": "",
             "datasets/w.py": "", "labeling/x.py": "", "cli/main.py": "", "model/m.py": "", "vocab.py": ""}
    files[importer] = text
    found = violations(_tree(tmp_path, files), LAYERS)
    if expect is None:
        assert found == []
    else:
        assert len(found) == 1 and expect in found[0] and importer.replace("/", ".")[:-3] in found[0], found


def test_checker_flags_cycles_and_unknown_units(tmp_path):
    root = _tree(tmp_path, {"model/a.py": "from srwm.model import b\n", "model/b.py": "def f():\n    from . import a\n",
                            "extras/z.py": "from srwm import vocab\n", "vocab.py": ""})
    found = violations(root, LAYERS)
    assert any(f.startswith("cycle:") and "srwm.model.a" in f and "srwm.model.b" in f for f in found), found
    assert any("'extras' has no layer" in f for f in found), found
