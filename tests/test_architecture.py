"""The house's layers, read from the code: every import of ``pipeline`` and ``hmp`` points down or sideways
within its layer, no module imports itself round a circle, ``pipeline`` never imports ``hmp``, and no import
of the project's own modules hides inside a function (where it could only be dodging a circle).

The layers are the picture in ``docs/architecture.md``; a module matches the first pattern that names it
(``pkg.*`` names the package and everything in it).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("pipeline", "hmp")

LAYERS: dict[str, tuple[tuple[str, ...], ...]] = {
    "pipeline": (
        ("pipeline", "pipeline.base.*"),
        ("pipeline.semantics.*", "pipeline.tiles.*"),
        ("pipeline.recipe.*",),
        ("pipeline.frozen.*",),
        ("pipeline.tileserver.*",),
        ("pipeline.jobs.*",),
        ("pipeline.stages.*",),
        ("pipeline.tools.*",),
        ("pipeline.cli", "pipeline.__main__"),
    ),
    "hmp": (
        ("hmp", "hmp.errors", "hmp.data", "hmp.config_files", "hmp.onnx_planner"),
        ("hmp.sim.*",),
        ("hmp.evaluation.*",),
        ("hmp.learning.*",),
        ("hmp.reproduce",),
        ("hmp.__main__",),
    ),
}
"""Bottom first; a pipeline folder is one floor. ``hmp`` may import :data:`HMP_DOORS` of ``pipeline``;
``pipeline`` may import nothing of ``hmp``."""
HMP_DOORS = ("pipeline.base.", "pipeline.frozen.")
"""What of the pipeline ``hmp`` may import: the common floor and the frozen dataset (shards, manifests,
splits, A*), never the machinery that makes a dataset."""


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def resolve(importer: str, node: ast.Import | ast.ImportFrom) -> Iterator[str]:
    """The project modules an import statement loads (a ``from package import module`` names the module)."""
    if isinstance(node, ast.Import):
        yield from (alias.name for alias in node.names if alias.name.split(".")[0] in PACKAGES)
        return
    base = node.module or ""
    if node.level:  # relative: from the importer's package
        package = importer.split(".")
        is_package = MODULES[importer].name == "__init__.py"
        anchor = package if is_package else package[:-1]
        anchor = anchor[: len(anchor) - node.level + 1]
        base = ".".join([*anchor, base] if base else anchor)
    if base.split(".")[0] not in PACKAGES:
        return
    for alias in node.names:
        candidate = f"{base}.{alias.name}"
        yield candidate if candidate in MODULES else base


def imports(name: str) -> Iterator[tuple[str, int, bool]]:
    """``(imported module, line, at module level)`` for every project import in module ``name``."""
    tree = ast.parse(MODULES[name].read_text(encoding="utf-8"))
    top = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import | ast.ImportFrom):
            for target in resolve(name, node):
                yield target, node.lineno, id(node) in top


GRAPH = {name: sorted({t for t, _, _ in imports(name) if t != name}) for name in MODULES}


def layer_of(name: str) -> tuple[str, int]:
    package = name.split(".")[0]
    for rank, patterns in enumerate(LAYERS[package]):
        for pattern in patterns:
            if name == pattern or (pattern.endswith(".*") and (name + ".").startswith(pattern[:-1])):
                return package, rank
    raise AssertionError(f"{name} is in no layer of tests/test_architecture.py: add it where it belongs")


def cycles(graph: dict[str, list[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each a circle of imports."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, []):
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
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_every_module_has_a_layer() -> None:
    for name in MODULES:
        layer_of(name)


def test_no_module_imports_itself_round_a_circle() -> None:
    assert cycles(GRAPH) == []


@pytest.mark.parametrize("package", PACKAGES)
def test_every_import_points_down_or_sideways(package: str) -> None:
    upward = []
    for name in (n for n in MODULES if n.split(".")[0] == package):
        home, rank = layer_of(name)
        for target, line, _ in imports(name):
            there, target_rank = layer_of(target)
            if there == home and target_rank > rank:
                upward.append(f"{MODULES[name].relative_to(ROOT)}:{line} imports {target} (a layer above)")
    assert upward == []


def crossings(package: str, into: str, allowed: tuple[str, ...] = ()) -> list[str]:
    """``file:line imports target`` for every import from ``package`` into ``into`` not under ``allowed``."""
    return [
        f"{MODULES[name].relative_to(ROOT)}:{line} imports {target}"
        for name in MODULES
        if name.startswith(package)
        for target, line, _ in imports(name)
        if target.startswith(into) and not (allowed and target.startswith(allowed))
    ]


def test_the_pipeline_never_imports_hmp() -> None:
    assert crossings("pipeline", "hmp") == []


def test_hmp_enters_the_pipeline_by_its_doors_only() -> None:
    assert crossings("hmp", "pipeline", HMP_DOORS) == []


def test_no_import_of_the_project_hides_inside_a_function() -> None:
    deferred = [
        f"{MODULES[name].relative_to(ROOT)}:{line} imports {target}"
        for name in MODULES
        for target, line, at_top in imports(name)
        if not at_top
    ]
    assert deferred == []


def test_the_walker_sees_a_circle_and_an_upward_arrow() -> None:
    """The checks above can fail: a made-up circle is found, and an arrow from sim to learning is upward."""
    assert cycles({"a": ["b"], "b": ["c"], "c": ["a"], "d": ["a"]}) == [["a", "b", "c"]]
    assert layer_of("hmp.sim.env")[1] < layer_of("hmp.learning.train")[1]
    assert "hmp.sim.env" in GRAPH["hmp.learning.policy"]
    assert layer_of("pipeline.base.tables")[1] < layer_of("pipeline.jobs.runner")[1]
    assert crossings("pipeline.tools", "pipeline.stages") != []  # the tools do import the stages
