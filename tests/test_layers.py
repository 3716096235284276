"""The architecture, checked: weakrect's imports flow one way through its layers, with no cycles,
and only the CLI layer imports click."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "weakrect"

# Lowest first. A module may import modules of its own layer or of a lower one, never of a higher one.
LAYERS = [
    ("base", ["weakrect._version", "weakrect.errors", "weakrect.config", "weakrect.geometry", "weakrect.hardware"]),
    ("io", ["weakrect.io", "weakrect.synthetic"]),
    ("dataset", ["weakrect.dataset"]),
    ("preprocess", ["weakrect.preprocess"]),
    ("readers", ["weakrect.stats", "weakrect.train"]),
    ("cli", ["weakrect.cli"]),
    ("package", ["weakrect"]),  # the package's own __init__: a facade over every layer
]


def layer_of(module: str) -> int:
    """The index in LAYERS of a module: its longest matching prefix."""
    best = max(
        (
            (len(p), i)
            for i, (_, prefixes) in enumerate(LAYERS)
            for p in prefixes
            if module == p or module.startswith(p + ".")
        ),
        default=None,
    )
    assert best is not None, f"{module} belongs to no layer; add it to LAYERS"
    return best[1]


def imports_of(module: str, is_package: bool, source: str, modules: set[str]) -> list[tuple[str, int]]:
    """(imported weakrect module, line) of every import in ``source``, lazy ones in functions included;
    ``from pkg import name`` counts as importing ``pkg.name`` when that is a module."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names if a.name.split(".")[0] == "weakrect"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] == "weakrect":
                found += [
                    (f"{target}.{a.name}" if f"{target}.{a.name}" in modules else target, node.lineno)
                    for a in node.names
                ]
    return found


def package_sources() -> dict[str, tuple[bool, str]]:
    """``{module: (is_package, source)}`` of every module of weakrect."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_package else parts)] = (is_package, path.read_text())
    return out


def edges(sources: dict[str, tuple[bool, str]]) -> dict[str, list[tuple[str, int]]]:
    modules = set(sources)
    return {m: imports_of(m, pkg, src, modules) for m, (pkg, src) in sources.items()}


def upward_imports(sources: dict[str, tuple[bool, str]]) -> list[str]:
    return [
        f"{m} ({LAYERS[layer_of(m)][0]}) imports {t} ({LAYERS[layer_of(t)][0]}), line {line}"
        for m, targets in edges(sources).items()
        for t, line in targets
        if layer_of(t) > layer_of(m)
    ]


def cycles(sources: dict[str, tuple[bool, str]]) -> list[list[str]]:
    """Import cycles between modules (a package's __init__ importing its own modules is not one)."""
    graph = {
        m: sorted({t for t, _ in ts if t != m and not m.startswith(t + ".") and t in sources})
        for m, ts in edges(sources).items()
    }
    state: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                found.append(stack[stack.index(nxt) :] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return found


def test_every_module_belongs_to_a_layer():
    for module in package_sources():
        layer_of(module)


def test_no_import_reaches_up_a_layer():
    upward = upward_imports(package_sources())
    assert not upward, "imports from a higher layer:\n" + "\n".join(upward)


def test_no_import_cycles():
    found = cycles(package_sources())
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


def test_only_the_cli_imports_click():
    offenders = []
    for module, (_, source) in package_sources().items():
        if layer_of(module) == layer_of("weakrect.cli"):
            continue
        for node in ast.walk(ast.parse(source)):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else ([node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            )
            offenders += [f"{module}:{node.lineno}" for n in names if n.split(".")[0] == "click"]
    assert not offenders, "click imported outside weakrect/cli: " + ", ".join(offenders)


def test_the_checks_catch_an_upward_import_and_a_cycle():
    fake = {
        "weakrect.io": (True, ""),
        "weakrect.io.frames": (False, "def f():\n    from ..dataset import shards\n"),  # lazy and upward
        "weakrect.dataset": (True, ""),
        "weakrect.dataset.shards": (False, "from .reader import x\n"),
        "weakrect.dataset.reader": (False, "import weakrect.dataset.shards\n"),
        "weakrect.preprocess": (True, "from .driver import preprocess\n"),
        "weakrect.preprocess.driver": (False, "from ..dataset import shards\nfrom ..io.frames import f\n"),
    }
    assert upward_imports(fake) == ["weakrect.io.frames (io) imports weakrect.dataset.shards (dataset), line 2"]
    assert cycles(fake) == [["weakrect.dataset.reader", "weakrect.dataset.shards", "weakrect.dataset.reader"]]
