"""The package's import graph: no cycle between modules, and no import upward across the layers.

The graph is built from the source with ``ast`` (nothing is imported): every ``import hcdrnn…`` and
``from hcdrnn… import …`` in a module, at any depth (function-level imports included), relative ones
resolved against the module's package. ``from P import name`` is an edge to the submodule ``P.name``
where that module exists, else to ``P`` itself, so a package ``__init__`` that re-exports its modules
depends on them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import hcdrnn

ROOT = Path(hcdrnn.__file__).resolve().parent

# The pipeline, lowest first: a module may import modules of its own layer or of a layer before it.
LAYERS = ("plant", "data", "models", "optim", "train", "control", "experiments")

# The modules directly under hcdrnn/ (hcdrnn.errors, hcdrnn.shapes, hcdrnn.parallel, hcdrnn.output, …)
# and ``hcdrnn`` itself are cross-cutting utilities below every layer: exception types and the CLIs'
# error reporting, tensor shape checks, the task backend of sweeps and studies, atomic writers of
# result files. A utility may import only other utilities, never a layer.
UTILITY = -1


def module_name(path: Path, top: Path) -> str:
    """``hcdrnn.data.records`` for ``top/hcdrnn/data/records.py``, ``hcdrnn.data`` for its ``__init__.py``."""
    parts = path.relative_to(top).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def discover(package: Path) -> dict[str, Path]:
    """Module name → source file, for every module under the package directory ``package``."""
    return {module_name(p, package.parent): p for p in sorted(package.rglob("*.py"))}


def resolve(name: str, modules: dict[str, Path]) -> str | None:
    """The module an imported dotted name lands in: the longest prefix that is a module of the package."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in modules:
            return candidate
    return None


def imports_of(module: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The package's modules that ``module`` imports anywhere in its source."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if is_package(path) else module.rpartition(".")[0]
    targets: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets.update(filter(None, (resolve(alias.name, modules) for alias in node.names)))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = package.split(".")
                if node.level > 1:
                    anchor = anchor[: -(node.level - 1)]
                base = ".".join(anchor + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if base != "hcdrnn" and not base.startswith("hcdrnn."):
                continue
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                target = sub if sub in modules else resolve(base, modules)
                if target is not None:
                    targets.add(target)
    targets.discard(module)
    return targets


def import_graph(package: Path = ROOT) -> dict[str, set[str]]:
    """Module → the package's modules it imports."""
    modules = discover(package)
    return {m: imports_of(m, p, modules) for m, p in modules.items()}


def packages_of(package: Path) -> set[str]:
    """The names of the package and its subpackages (the modules that are an ``__init__.py``)."""
    return {m for m, p in discover(package).items() if is_package(p)}


SUBPACKAGES = packages_of(ROOT)


def level(module: str, packages: set[str] | None = None) -> int:
    """:data:`UTILITY` for a utility, else the index of the module's layer in :data:`LAYERS`.

    ``packages``: the package's subpackages (``hcdrnn.data``, …), default those of the real package."""
    packages = SUBPACKAGES if packages is None else packages
    parts = module.split(".")
    if len(parts) == 1 or (len(parts) == 2 and module not in packages):
        return UTILITY
    if parts[1] not in LAYERS:
        raise AssertionError(f"{module} is in no layer: add its package to LAYERS, or move it under hcdrnn/ as a utility")
    return LAYERS.index(parts[1])


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles: every strongly connected component of more than one module, sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []

    def connect(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            connect(v)
    return sorted(components)


def upward_imports(graph: dict[str, set[str]], packages: set[str] | None = None) -> list[str]:
    """``"A -> B"`` for each import of a module ``B`` in a higher layer than ``A``'s."""
    bad = []
    for module, targets in sorted(graph.items()):
        for target in sorted(targets):
            if level(target, packages) > level(module, packages):
                bad.append(f"{module} -> {target}")
    return bad


def test_the_graph_covers_the_package():
    graph = import_graph()
    assert {"hcdrnn", "hcdrnn.data", "hcdrnn.train.loop", "hcdrnn.experiments.run"} <= set(graph)
    assert "hcdrnn.data" in graph["hcdrnn.train.loop"] or "hcdrnn.data.records" in graph["hcdrnn.train.loop"]


def test_no_import_cycle():
    assert find_cycles(import_graph()) == []


def test_no_upward_import_across_layers():
    assert upward_imports(import_graph()) == []


def test_every_module_has_a_level():
    for module in import_graph():
        level(module)


# ------------------------------------------------------------------ the checker on known graphs
def fake_graph(root: Path, files: dict[str, str]) -> dict[str, set[str]]:
    """The import graph of a package ``hcdrnn`` made of ``files`` (path → source) under ``root``."""
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text, encoding="utf-8")
    return import_graph(root / "hcdrnn")


FAKE = {
    "hcdrnn/__init__.py": "from hcdrnn.errors import E\n",
    "hcdrnn/errors.py": "import os\n",
    "hcdrnn/data/__init__.py": "from hcdrnn.data.records import R\nfrom . import io\n",
    "hcdrnn/data/records.py": "import numpy\nfrom hcdrnn.errors import E\n",
    "hcdrnn/data/io.py": "from .records import R\nfrom ..plant import kin\n",
    "hcdrnn/plant/__init__.py": "",
    "hcdrnn/plant/kin.py": "import hcdrnn.plant\n",
    "hcdrnn/train/__init__.py": "",
    "hcdrnn/train/loop.py": "def f():\n    from hcdrnn.train.checkpoint import save\n",
    "hcdrnn/train/checkpoint.py": "def g():\n    from hcdrnn.train import loop\n    import hcdrnn.experiments.out\n",
    "hcdrnn/experiments/__init__.py": "",
    "hcdrnn/experiments/out.py": "from hcdrnn.data import R\n",
}


def test_checker_resolves_relative_function_level_and_submodule_imports(tmp_path):
    graph = fake_graph(tmp_path, FAKE)
    assert graph["hcdrnn"] == {"hcdrnn.errors"}
    assert graph["hcdrnn.data"] == {"hcdrnn.data.records", "hcdrnn.data.io"}
    assert graph["hcdrnn.data.io"] == {"hcdrnn.data.records", "hcdrnn.plant.kin"}
    assert graph["hcdrnn.plant.kin"] == {"hcdrnn.plant"}
    assert graph["hcdrnn.train.loop"] == {"hcdrnn.train.checkpoint"}
    assert graph["hcdrnn.train.checkpoint"] == {"hcdrnn.train.loop", "hcdrnn.experiments.out"}
    assert graph["hcdrnn.experiments.out"] == {"hcdrnn.data"}


def test_checker_finds_the_cycle_and_the_upward_import(tmp_path):
    graph = fake_graph(tmp_path, FAKE)
    packages = packages_of(tmp_path / "hcdrnn")
    assert find_cycles(graph) == [["hcdrnn.train.checkpoint", "hcdrnn.train.loop"]]
    assert upward_imports(graph, packages) == ["hcdrnn.train.checkpoint -> hcdrnn.experiments.out"]
    clean = dict(FAKE, **{"hcdrnn/train/checkpoint.py": "import hcdrnn.data.records\n"})
    graph = fake_graph(tmp_path / "clean", clean)
    assert find_cycles(graph) == [] and upward_imports(graph, packages) == []


def test_a_cycle_through_a_package_init_is_one_component(tmp_path):
    files = dict(FAKE, **{"hcdrnn/data/records.py": "def f():\n    from hcdrnn.data import io\n",
                          "hcdrnn/data/io.py": "from hcdrnn.data import Dataset\n"})
    assert find_cycles(fake_graph(tmp_path, files)) == [
        ["hcdrnn.data", "hcdrnn.data.io", "hcdrnn.data.records"], ["hcdrnn.train.checkpoint", "hcdrnn.train.loop"]]
    files["hcdrnn/data/io.py"] = "from hcdrnn.data.records import R\n"  # records -> io -> records
    assert find_cycles(fake_graph(tmp_path / "b", files))[0] == ["hcdrnn.data.io", "hcdrnn.data.records"]


def test_a_utility_importing_a_layer_is_upward_and_a_re_export_counts(tmp_path):
    files = dict(FAKE, **{"hcdrnn/fileio.py": "from hcdrnn.errors import E\n",
                          "hcdrnn/errors.py": "from hcdrnn.plant.kin import k\n",
                          "hcdrnn/plant/kin.py": "from hcdrnn.data import R\n"})
    graph = fake_graph(tmp_path, files)
    packages = packages_of(tmp_path / "hcdrnn")
    assert level("hcdrnn.fileio", packages) == level("hcdrnn", packages) == UTILITY
    assert upward_imports(graph, packages) == [
        "hcdrnn.errors -> hcdrnn.plant.kin", "hcdrnn.plant.kin -> hcdrnn.data",
        "hcdrnn.train.checkpoint -> hcdrnn.experiments.out"]


def test_a_package_in_no_layer_is_reported():
    with pytest.raises(AssertionError, match="in no layer"):
        level("hcdrnn.viz.plots")
    with pytest.raises(AssertionError, match="in no layer"):
        level("hcdrnn.viz", {"hcdrnn", "hcdrnn.viz"})
    assert level("hcdrnn.viz", {"hcdrnn"}) == UTILITY  # a module hcdrnn/viz.py
