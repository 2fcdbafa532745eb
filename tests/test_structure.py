"""Package structure: the import graph of ``jax_assembly`` has no cycle, and the layers import
only downwards (losses and data never see the model, shipped checkpoints see nothing)."""
import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "jax_assembly"


def _module_name(path):
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_type_checking(node):
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _imports(path, modules):
    """Package modules imported anywhere in ``path`` (function-level imports included, blocks
    under ``if TYPE_CHECKING:`` excluded): ``from a import b`` counts ``a.b`` when that is a
    module, else ``a``."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    tree = ast.parse(path.read_text())
    skip = {id(n) for t in ast.walk(tree) if _is_type_checking(t) for n in ast.walk(t)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "jax_assembly")
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            elif node.module and node.module.split(".")[0] == "jax_assembly":
                target = node.module
            else:
                continue
            for a in node.names:
                sub = f"{target}.{a.name}"
                out.add(sub if sub in modules else target)
    return {m for m in out if m in modules and m != name}


@pytest.fixture(scope="module")
def graph():
    paths = sorted(ROOT.rglob("*.py"))
    modules = {_module_name(p) for p in paths}
    return {_module_name(p): _imports(p, modules) for p in paths}


def _reachable(graph, start):
    seen, todo = set(), [start]
    while todo:
        for m in graph[todo.pop()]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return seen


def test_graph_sees_known_edges(graph):
    # the parser itself: relative, absolute and package imports are all found
    assert "jax_assembly.geometry" in graph["jax_assembly.losses"]
    assert "jax_assembly.model" in graph["jax_assembly.train.objective"]
    assert "jax_assembly.data.errors" in graph["jax_assembly.data.layouts"]
    assert "jax_assembly.ops" in graph["jax_assembly.vn"]


def test_no_import_cycle(graph):
    cycles = sorted(m for m in graph if m in _reachable(graph, m))
    assert not cycles, f"modules on an import cycle: {cycles}"


@pytest.mark.parametrize("module, forbidden", [
    ("jax_assembly.losses", ("jax_assembly.model", "jax_assembly.train")),
    ("jax_assembly.metrics", ("jax_assembly.model", "jax_assembly.train")),
    ("jax_assembly.data", ("jax_assembly.model", "jax_assembly.train", "jax_assembly.losses")),
    ("jax_assembly.vn", ("jax_assembly.model", "jax_assembly.graph")),
    ("jax_assembly.config", ("jax_assembly.presets",)),
    ("jax_assembly.solve", ("jax_assembly.model", "jax_assembly.train", "jax_assembly.losses", "jax_assembly.data")),
])
def test_layers_import_downwards(graph, module, forbidden):
    owned = [m for m in graph if m == module or m.startswith(module + ".")]
    for m in owned:
        bad = sorted(r for r in _reachable(graph, m) if r.startswith(forbidden))
        assert not bad, f"{m} imports {bad}"


def test_pretrained_imports_nothing_from_the_package(graph):
    assert graph["jax_assembly.pretrained"] == set()
