"""The one-way dependency rule between the packages of awam_dist, read from the source with ast.

config is the ground (it imports nothing of the project); model knows nothing of data,
distribution, training or inference; data knows nothing of the model or what runs it; the
engine (distributed/) knows nothing of the trainer; inference reads checkpoints through
``awam_dist.distributed.checkpoint`` (and checks them through ``awam_dist.distributed.verify``) and
nothing else of the engine or the trainer; the trainer nothing of inference. Evaluation (eval/) reads
data, the model and inference (checkpoints as inference does) and nothing of the trainer; nothing imports
eval. Top-level helper modules (files.py, seeding.py, shapes.py) may be imported by any package. No two modules import each other, directly or through others (no import
circles). Every import counts, including those inside functions and under ``TYPE_CHECKING``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "awam_dist"

# importer -> the parts of the project it must not import
FORBIDDEN = {
    "model": ("distributed", "train", "data", "infer", "eval"),
    "data": ("model", "train", "distributed", "infer", "eval"),
    "distributed": ("train", "eval"),
    "infer": ("train", "distributed", "eval"),
    "train": ("infer", "eval"),
    "eval": ("train", "distributed"),
}
# policies load checkpoints, checked by content; the benchmark asks whether a run's checkpoint is complete
ALLOWED = {("infer", "awam_dist.distributed.checkpoint"), ("infer", "awam_dist.distributed.verify"),
           ("eval", "awam_dist.distributed.checkpoint"), ("eval", "awam_dist.distributed.verify")}


def part_of(path: Path) -> str:
    """'config' for awam_dist/config.py, 'model' for awam_dist/model/..., and so on."""
    return path.relative_to(PACKAGE).parts[0].removesuffix(".py")


def module_file(module: str) -> Path | None:
    """The file of an awam_dist module name (a package's __init__.py), or None for a name inside a module."""
    path = PACKAGE.parent.joinpath(*module.split("."))
    if path.with_suffix(".py").is_file():
        return path.with_suffix(".py")
    return path / "__init__.py" if (path / "__init__.py").is_file() else None


def project_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) for every import of an awam_dist module in the file (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = ["awam_dist", *path.relative_to(PACKAGE).with_suffix("").parts]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(here[: len(here) - node.level])
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module
            # 'from awam_dist.model import flow' imports the module awam_dist.model.flow (and 'from awam_dist
            # import model' the package awam_dist.model); other names come from the module itself
            submodules = [f"{module}.{a.name}" for a in node.names if module_file(f"{module}.{a.name}") is not None]
            if len(submodules) < len(node.names):
                found.append((node.lineno, module))
            found += [(node.lineno, m) for m in submodules]
    return [(line, m) for line, m in found if m == "awam_dist" or m.startswith("awam_dist.")]


def violations(importer: str, forbidden: tuple[str, ...]) -> list[str]:
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if part_of(path) != importer:
            continue
        for line, module in project_imports(path):
            parts = module.split(".")
            target = parts[1] if len(parts) > 1 else "awam_dist"
            if target in forbidden and (importer, module) not in ALLOWED:
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line} imports {module}")
    return bad


def test_the_parser_sees_imports():
    awam = {m for _, m in project_imports(PACKAGE / "model" / "awam.py")}
    assert {"awam_dist.config", "awam_dist.shapes", "awam_dist.model.action"} <= awam
    policy = {m for _, m in project_imports(PACKAGE / "infer" / "policy.py")}
    assert "awam_dist.distributed.checkpoint" in policy  # the one allowed edge into the engine


def test_config_imports_nothing_of_the_project():
    assert project_imports(PACKAGE / "config.py") == []


def test_shapes_depend_on_config_only():
    assert {m for _, m in project_imports(PACKAGE / "shapes.py")} == {"awam_dist.config"}


@pytest.mark.parametrize("importer", sorted(FORBIDDEN))
def test_one_way_dependencies(importer):
    assert violations(importer, FORBIDDEN[importer]) == []


def import_graph() -> dict[Path, set[Path]]:
    """Every awam_dist module and the project modules it imports (at module level or inside functions)."""
    graph = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        targets = {module_file(m) for _, m in project_imports(path)}
        graph[path] = {t for t in targets if t is not None and t != path}
    return graph


def cycles(graph: dict[Path, set[Path]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), as sorted module paths."""
    index, low, stack, on_stack, found, counter = {}, {}, [], set(), [], [0]

    def visit(node):
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for nxt in graph.get(node, ()):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(str(p.relative_to(PACKAGE.parent)) for p in component))

    for node in graph:
        if node not in index:
            visit(node)
    return found


def test_the_cycle_finder_sees_a_cycle():
    a, b, c = PACKAGE / "a.py", PACKAGE / "b.py", PACKAGE / "c.py"
    assert cycles({a: {b}, b: {a}, c: {a}}) == [["awam_dist/a.py", "awam_dist/b.py"]]
    assert cycles({a: {b}, b: {c}, c: set()}) == []


def test_no_import_circles():
    assert cycles(import_graph()) == []
