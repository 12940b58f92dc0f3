"""The direction of imports (docs/ARCHITECTURE.md "Direction of imports"), from the real imports.

Every module of ``featnet_jax/``, ``experiments/``, ``configs/`` and ``benchmarks/`` is parsed
with :mod:`ast` (nothing is imported); each ``import`` / ``from ... import`` of a project module
is an edge, tagged ``module`` (runs at import time: the module body, class bodies, ``if`` and
``try`` blocks at top level) or ``function`` (inside a ``def`` or ``lambda``). ``from pkg import
name`` is an edge to ``pkg.name`` when that is a module of the project, to ``pkg`` otherwise.
The package ``__init__`` that Python runs before a submodule is not an edge of its own (it
would make every package a cycle with its submodules); :func:`reachable` adds it.

Rules checked: no import cycle (over both kinds of edge); every edge points to the same or a
lower layer of :data:`LAYERS`; no module reaches a target of :data:`FORBIDDEN` (directly or
through other modules, at module level or in functions): the library never imports
``experiments``, ``configs`` or ``benchmarks``, ``featnet_jax/evaluation/`` never imports
``featnet_jax.sim``, the registration pipeline neither; and docs/ARCHITECTURE.md names every
module.

``python3 tests/test_architecture.py`` prints the graph: each module's depth (its longest chain
of module-level project imports), its layer, and its imports of both kinds.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("featnet_jax", "experiments", "configs", "benchmarks")
ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"
#: Folders whose files docs/ARCHITECTURE.md lists (as paths relative to the folder, under a
#: heading that names the folder), with the file patterns that count.
DOCUMENTED = (("featnet_jax", "*.py"), ("experiments", "*.py"), ("configs", "*.py"),
              ("benchmarks", "*.py"), ("scripts", "*"))
_FUNCTION_NODES = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)

#: The layers of docs/ARCHITECTURE.md, lowest first: a module imports only modules of its own
#: layer or of lower ones. ``name*`` is the package ``name`` and everything in it; the most
#: specific pattern of a module decides its layer.
LAYERS = (
    ("foundation", ("featnet_jax.errors", "featnet_jax.config", "featnet_jax.geometry",
                    "featnet_jax.features", "featnet_jax.acceptance", "featnet_jax.allocator",
                    "featnet_jax.xla_options", "featnet_jax.keypoint_budget",
                    "featnet_jax.compilation_cache")),
    ("operations and files", ("featnet_jax.sampling", "featnet_jax.grouping",
                              "featnet_jax.suppression", "featnet_jax.orientation",
                              "featnet_jax.packing", "featnet_jax.layers", "featnet_jax.loss",
                              "featnet_jax.registration", "featnet_jax.bin_columns",
                              "featnet_jax.legacy_vtk", "featnet_jax.io",
                              "featnet_jax.levelling", "featnet_jax.free_space",
                              "featnet_jax.preparation",
                              "featnet_jax.refinement", "featnet_jax.verification",
                              "featnet_jax.trajectories")),
    ("network", ("featnet_jax.model",)),
    ("uses of the network", ("featnet_jax.inference", "featnet_jax.training",
                             "featnet_jax.pretrained", "featnet_jax.checkpointing")),
    ("data, simulator, evaluation", ("featnet_jax.datasets*", "featnet_jax.sim*",
                                     "featnet_jax.sim.scenes*", "featnet_jax.evaluation*")),
    ("end to end", ("featnet_jax.pipeline", "featnet_jax.sim.demo", "featnet_jax.train_loop",
                    "featnet_jax.optim", "featnet_jax.train_config", "featnet_jax.warm_start",
                    "featnet_jax.metric_writer", "featnet_jax.sharding",
                    "featnet_jax.loop_closure*")),
    ("public API", ("featnet_jax",)),
    ("entry points", ("experiments*", "configs*", "benchmarks*")),
)

#: ``(importer, imported, why)``: no module within ``importer`` may reach ``imported``.
FORBIDDEN = (
    ("featnet_jax", "experiments", "the library never imports its entry points"),
    ("featnet_jax", "configs", "the library takes a config, it does not import one"),
    ("featnet_jax", "benchmarks", "the library never imports the benchmarks"),
    ("configs", "experiments", "configs are data for the entry points"),
    ("benchmarks", "experiments", "benchmarks call the library, not the entry points"),
    ("featnet_jax.evaluation", "featnet_jax.sim", "evaluation/ only evaluates (issue 17)"),
    ("featnet_jax.pipeline", "featnet_jax.evaluation", "registration is not evaluation"),
    ("featnet_jax.pipeline", "featnet_jax.sim", "registration needs no simulator"),
)


class Edge(NamedTuple):
    source: str     # importing module, dotted
    target: str     # imported project module, dotted
    kind: str       # "module" or "function"
    line: int


def module_files(root: Path = ROOT) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file of :data:`PACKAGES`."""
    modules = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            modules[".".join(parts)] = path
    return modules


def _resolve(source: str, node: ast.ImportFrom, modules: dict[str, Path]) -> str:
    """The absolute module of ``from <module> import ...`` (relative imports resolved)."""
    if not node.level:
        return node.module or ""
    base = source.split(".")
    if modules[source].name != "__init__.py":
        base = base[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _in_project(name: str, modules: dict[str, Path]) -> str | None:
    """The longest project module that ``name`` is or lies in (``None`` outside the project)."""
    parts = name.split(".")
    while parts:
        if ".".join(parts) in modules:
            return ".".join(parts)
        parts.pop()
    return None


def _targets(source: str, node: ast.AST, modules: dict[str, Path]) -> list[str]:
    found = []
    if isinstance(node, ast.Import):
        found = [_in_project(alias.name, modules) for alias in node.names]
    elif isinstance(node, ast.ImportFrom):
        base = _resolve(source, node, modules)
        for alias in node.names:
            sub = f"{base}.{alias.name}"
            found.append(sub if sub in modules else _in_project(base, modules))
    return [t for t in found if t is not None and t != source]


def _walk(node: ast.AST, in_function: bool):
    for child in ast.iter_child_nodes(node):
        inside = in_function or isinstance(child, _FUNCTION_NODES)
        yield child, inside
        yield from _walk(child, inside)


def import_edges(root: Path = ROOT) -> list[Edge]:
    """Every project import of every project module, module-level and function-level."""
    modules = module_files(root)
    edges = []
    for source, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        for node, in_function in _walk(tree, False):
            for target in _targets(source, node, modules):
                edges.append(Edge(source, target, "function" if in_function else "module",
                                  node.lineno))
    return edges


def _graph(edges: list[Edge], kinds: tuple[str, ...] = ("module", "function")
           ) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for e in edges:
        graph.setdefault(e.source, set())
        graph.setdefault(e.target, set())
        if e.kind in kinds:
            graph[e.source].add(e.target)
    return graph


def find_cycles(edges: list[Edge]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), sorted."""
    graph = _graph(edges)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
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
                components.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(components)


def _parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def reachable(edges: list[Edge], source: str) -> dict[str, list[str]]:
    """Every module that importing ``source`` (and calling its functions) may import, with one
    chain of imports leading there; a submodule's parent packages count as imported with it."""
    graph = _graph(edges)
    chains = {source: [source]}
    todo = [source]
    while todo:
        v = todo.pop()
        for w in sorted(graph.get(v, set()) | {p for p in _parents(v) if p in graph}):
            if w not in chains:
                chains[w] = chains[v] + [w]
                todo.append(w)
    return chains


def _within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def layer_of(module: str) -> int | None:
    """Index into :data:`LAYERS` of ``module`` (None when no pattern matches)."""
    best, best_rank = None, (-1, -1)
    for i, (_, patterns) in enumerate(LAYERS):
        for pattern in patterns:
            if pattern.endswith("*"):
                matched, rank = _within(module, pattern[:-1]), (0, len(pattern))
            else:
                matched, rank = module == pattern, (1, len(pattern))
            if matched and rank > best_rank:
                best, best_rank = i, rank
    return best


def depths(edges: list[Edge]) -> dict[str, int]:
    """Module -> 0 when it imports no project module at module level, else 1 + the largest
    depth of what it imports at module level (the graph must be acyclic)."""
    graph = _graph(edges, ("module",))
    depth: dict[str, int] = {}

    def level(v: str) -> int:
        if v not in depth:
            depth[v] = 1 + max((level(w) for w in graph[v]), default=-1)
        return depth[v]

    for v in graph:
        level(v)
    return depth


def violations(edges: list[Edge], modules: dict[str, Path]) -> dict[str, list[str]]:
    """Each rule's violations as readable lines (empty lists when the rules hold)."""
    found = {"cycles": [" -> ".join(c) for c in find_cycles(edges)],
             "unlayered": sorted(m for m in modules if layer_of(m) is None),
             "upward": [], "forbidden": []}
    for e in edges:
        src, dst = layer_of(e.source), layer_of(e.target)
        if src is not None and dst is not None and dst > src:
            found["upward"].append(f"{e.source}:{e.line} ({LAYERS[src][0]}) imports "
                                   f"{e.target} ({LAYERS[dst][0]}) in a {e.kind}")
    for importer, imported, why in FORBIDDEN:
        for source in sorted(m for m in modules if _within(m, importer)):
            for target, chain in sorted(reachable(edges, source).items()):
                if _within(target, imported):
                    found["forbidden"].append(f"{' -> '.join(chain)}: {why}")
                    break
    return found


@pytest.fixture(scope="module")
def found() -> dict[str, list[str]]:
    return violations(import_edges(), module_files())


def test_every_module_is_parsed():
    modules = module_files()
    edges = import_edges()
    assert {"featnet_jax.pipeline", "featnet_jax.sim.demo", "experiments.register",
            "configs", "benchmarks.inference"} <= set(modules)
    assert ("featnet_jax.pipeline", "featnet_jax.inference", "module") in {
        (e.source, e.target, e.kind) for e in edges}


def test_no_import_cycles(found):
    assert found["cycles"] == []


def test_every_module_has_a_layer(found):
    assert found["unlayered"] == [], "add it to LAYERS and to docs/ARCHITECTURE.md"


def test_imports_point_down_the_layers(found):
    assert found["upward"] == []


def test_no_forbidden_imports(found):
    """Incl. the library never importing ``experiments`` and ``featnet_jax/evaluation/`` never
    importing ``featnet_jax.sim``, at module level or in functions, directly or not."""
    assert found["forbidden"] == []


def _sections(text: str) -> list[tuple[str, str]]:
    parts = re.split(r"^(## .*)$", text, flags=re.M)
    return list(zip(parts[1::2], parts[2::2]))


def test_architecture_names_every_module():
    """docs/ARCHITECTURE.md lists every file of :data:`DOCUMENTED` (``__init__.py`` files
    only when they hold code) as a path in backquotes in a ``##`` section whose heading names
    its folder."""
    sections = _sections(ARCHITECTURE.read_text())
    missing = []
    for folder, pattern in DOCUMENTED:
        body = "".join(b for h, b in sections if f"`{folder}/`" in h)
        assert body, f"docs/ARCHITECTURE.md: no heading names `{folder}/`"
        for path in sorted((ROOT / folder).rglob(pattern)):
            rel = path.relative_to(ROOT / folder).as_posix()
            if ("__pycache__" in rel or path.is_dir() or path.suffix not in (".py", ".sh")
                    or (path.name == "__init__.py" and not path.read_text().strip())):
                continue
            if f"`{rel}`" not in body:
                missing.append(f"{folder}/{rel}")
    assert missing == []


def test_checks_catch_violations(tmp_path):
    """Each rule fires on a made-up tree that breaks it."""
    files = {
        "featnet_jax/__init__.py": "",
        "featnet_jax/model.py": "from featnet_jax import inference\n",
        "featnet_jax/inference.py": "def f():\n    from . import model\n",
        "featnet_jax/evaluation/__init__.py": "",
        "featnet_jax/evaluation/metrics.py": "def g():\n    import featnet_jax.sim.demo\n",
        "featnet_jax/evaluation/protocol.py": "from .metrics import g\n",
        "featnet_jax/sim/__init__.py": "",
        "featnet_jax/sim/demo.py": "from experiments import run\n",
        "featnet_jax/newcomer.py": "",
        "experiments/__init__.py": "",
        "experiments/run.py": "",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    edges = import_edges(tmp_path)
    assert Edge("featnet_jax.inference", "featnet_jax.model", "function", 2) in edges
    assert Edge("featnet_jax.evaluation.metrics", "featnet_jax.sim.demo", "function", 2) in edges
    found = violations(edges, module_files(tmp_path))
    assert found["cycles"] == ["featnet_jax.inference -> featnet_jax.model"]
    assert found["unlayered"] == ["featnet_jax.newcomer"]
    assert ("featnet_jax.model:1 (network) imports featnet_jax.inference (uses of the "
            "network) in a module") in found["upward"]
    assert ("featnet_jax.evaluation.protocol -> featnet_jax.evaluation.metrics -> "
            "featnet_jax.sim.demo: evaluation/ only evaluates (issue 17)") in found["forbidden"]
    assert any(line.startswith("featnet_jax.sim.demo -> experiments.run:")
               for line in found["forbidden"])


def main() -> None:
    edges = import_edges()
    depth = depths(edges)
    for rule, lines in violations(edges, module_files()).items():
        print(f"{rule}: {'; '.join(lines) or 'none'}")
    for module in sorted(module_files(), key=lambda m: (layer_of(m) or 0, depth.get(m, 0), m)):
        mine = [e for e in edges if e.source == module]
        top = sorted({e.target for e in mine if e.kind == "module"})
        inner = sorted({e.target for e in mine if e.kind == "function"} - set(top))
        layer = layer_of(module)
        print(f"{LAYERS[layer][0] if layer is not None else '?':>28} {depth.get(module, 0):2d} "
              f"{module}: {', '.join(top) or '-'}"
              + (f"  | in functions: {', '.join(inner)}" if inner else ""))


if __name__ == "__main__":
    main()
