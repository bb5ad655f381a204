"""The package's layers, read from its imports with `ast` (nothing is imported or run).

A lower layer never imports a higher one; no two modules import each other (directly or round
a longer loop); a bevkit module is imported at module top, or says why not. The graph is read
from every import wherever it stands, so a function-level import hides no cycle from this test.
`bench/imports.py` prints the same graph's counts.
"""
from __future__ import annotations

import ast
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "bevkit"

# The layers, lowest first: a module may import its own layer and those below it, never one
# above. A module is placed by its longest matching prefix ("bevkit.stages.slots" is a stage
# although "bevkit.eval" is a library package).
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("base", ("bevkit", "bevkit.schemas", "bevkit.records", "bevkit.executor", "bevkit.progress",
              "bevkit.failures", "bevkit.precision")),
    # the stores know no simulator (what collection writes of one is the collect stage's); the SUMO
    # town cache writes its files through them
    ("stores", ("bevkit.stores",)),
    ("simulation", ("bevkit.backends", "bevkit.metrics", "bevkit.control", "bevkit.episode")),
    ("raster", ("bevkit.raster", "bevkit.viz")),
    ("tokenize", ("bevkit.tokenize",)),
    ("slots", ("bevkit.slots",)),
    ("data", ("bevkit.data", "bevkit.vqvae")),
    ("carformer", ("bevkit.carformer",)),
    ("agent", ("bevkit.agent",)),
    ("eval", ("bevkit.eval",)),
    ("envs", ("bevkit.envs",)),  # the Gymnasium env: the agent's loop and the benchmarks behind gym's API
    ("export", ("bevkit.export",)),
    ("stages", ("bevkit.stages", "bevkit.info", "bevkit.pipeline", "bevkit.pipeline_config")),
    ("cli", ("bevkit.cli", "bevkit.__main__")),
)

# Function-level imports of bevkit modules are allowed here: each CLI command imports the
# library code it runs when it runs, so that `bevkit --help` does not load torch.
LAZY_ALLOWED = ("bevkit.cli", "bevkit.__main__")
# Elsewhere a function-level import says why on its line or the line above, after this mark
# (an optional or heavy dependency that most users of the module never need).
LAZY_MARK = "# lazy:"


class Edge(NamedTuple):
    src: str  # the importing module
    dst: str  # the imported module
    line: int
    in_function: bool
    explained: bool  # a function-level import with its LAZY_MARK reason


def module_name(path: Path, package: Path = PACKAGE) -> str:
    parts = list(path.relative_to(package.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _is_main_block(node: ast.stmt) -> bool:
    """`if __name__ == "__main__":` (what runs only as a script is no import of the module)."""
    t = node.test if isinstance(node, ast.If) else None
    return isinstance(t, ast.Compare) and isinstance(t.left, ast.Name) and t.left.id == "__name__" and \
        any(isinstance(c, ast.Constant) and c.value == "__main__" for c in t.comparators)


def imports_of(source: str, module: str, is_package: bool = False) -> Iterator[tuple[str, int, bool, bool]]:
    """(imported bevkit name, line, in a function, with its LAZY_MARK reason) for every import in
    `source` outside an `if __name__ == "__main__":` block. `from bevkit.x import y` yields both
    bevkit.x and bevkit.x.y: `import_graph` keeps the one that is a module."""
    tree = ast.parse(source)
    lines = source.splitlines()
    skipped = {id(n) for top in tree.body if _is_main_block(top) for n in ast.walk(top)}
    in_function = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
                   for n in ast.walk(f) if n is not f}
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_package, node)
            names = [target] + [f"{target}.{a.name}" for a in node.names]
        else:
            continue
        lazy = id(node) in in_function
        explained = lazy and any(LAZY_MARK in lines[i] for i in (node.lineno - 2, node.lineno - 1) if i >= 0)
        for name in names:
            if name == "bevkit" or name.startswith("bevkit."):
                yield name, node.lineno, lazy, explained


def read_package(package: Path = PACKAGE) -> dict[str, tuple[str, bool]]:
    """module name -> (source, is a package __init__) for every module under `package`."""
    return {module_name(p, package): (p.read_text(), p.name == "__init__.py")
            for p in sorted(package.rglob("*.py"))}


def import_graph(sources: dict[str, tuple[str, bool]]) -> list[Edge]:
    """One edge per imported module and import statement, the imported name resolved to a module
    of `sources` (`from bevkit.x import name` is bevkit.x unless name is a module)."""
    edges = []
    for module, (source, is_package) in sources.items():
        by_line: dict[int, list[tuple[str, bool, bool]]] = {}
        for name, line, lazy, explained in imports_of(source, module, is_package):
            by_line.setdefault(line, []).append((name, lazy, explained))
        for line, names in by_line.items():
            _, lazy, explained = names[0]
            targets = {n for n, _, _ in names if n in sources} or {names[0][0]}  # unknown: kept visible
            for t in sorted(targets):
                # `from a import b`: keep a.b where it is a module, a otherwise
                if not any(o != t and o.startswith(t + ".") for o in targets):
                    edges.append(Edge(module, t, line, lazy, explained))
    return edges


def layer_of(module: str) -> int:
    best, best_len = -1, -1
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best_len:
                best, best_len = i, len(p)
    if best < 0:
        raise KeyError(f"{module} is in no layer of LAYERS: add it to the table")
    return best


def package_of(module: str) -> str:
    """bevkit.x for the modules of a subpackage bevkit/x/ or for bevkit/x.py."""
    return ".".join(module.split(".")[:2])


def layer_violations(edges: Iterable[Edge]) -> list[str]:
    out = []
    for e in edges:
        low, high = layer_of(e.src), layer_of(e.dst)
        if high > low:
            out.append(f"{e.src}:{e.line} imports {e.dst} ({LAYERS[low][0]} -> {LAYERS[high][0]})")
    return out


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components of more than one node, each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:  # a few hundred modules: recursion depth is no concern
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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

    for v in sorted(set(graph) | {w for ws in graph.values() for w in ws}):
        if v not in index:
            visit(v)
    return out


def cycles(edges: Iterable[Edge], unit=lambda m: m) -> list[list[str]]:
    """The import cycles between modules (or between `unit(module)`s, e.g. package_of)."""
    graph: dict[str, set[str]] = {}
    for e in edges:
        a, b = unit(e.src), unit(e.dst)
        if a != b:
            graph.setdefault(a, set()).add(b)
    return strongly_connected(graph)


def lazy_imports(edges: Iterable[Edge]) -> list[str]:
    return [f"{e.src}:{e.line} imports {e.dst} inside a function" for e in edges
            if e.in_function and not e.explained and not any(e.src == p or e.src.startswith(p + ".")
                                                             for p in LAZY_ALLOWED)]


@pytest.fixture(scope="module")
def edges() -> list[Edge]:
    return import_graph(read_package())


def test_every_module_has_a_layer():
    for module in read_package():
        layer_of(module)


def test_no_lower_layer_imports_a_higher_one(edges):
    assert layer_violations(edges) == []


def test_no_import_cycle_between_modules(edges):
    assert cycles(edges) == []


def test_no_import_cycle_between_packages(edges):
    assert cycles(edges, package_of) == []


def test_bevkit_modules_are_imported_at_module_top(edges):
    assert lazy_imports(edges) == []


PLANTED = '''
from bevkit.stores import layout

def build():
    from bevkit import pipeline
    return pipeline
'''


def test_the_checks_report_a_planted_upward_import():
    """A model module that imports the pipeline inside a function: both checks report it."""
    sources = {**read_package(), "bevkit.carformer.planted": (PLANTED, False)}
    edges = import_graph(sources)
    assert layer_violations(edges) == ["bevkit.carformer.planted:5 imports bevkit.pipeline (carformer -> stages)"]
    assert lazy_imports(edges) == ["bevkit.carformer.planted:5 imports bevkit.pipeline inside a function"]


def test_the_checks_report_a_planted_cycle(tmp_path):
    """A package tree on disk whose modules import each other round a loop of three, one of
    them inside a function with its reason: the loop is found, in modules and in packages."""
    pkg = tmp_path / "bevkit"
    for path, text in {"__init__.py": "", "a/__init__.py": "", "a/one.py": "from bevkit.b import two\n",
                       "b/__init__.py": "", "b/two.py": "import bevkit.c\n",
                       "c.py": "def f():\n    # lazy: a heavy dependency\n    from bevkit.a import one\n"}.items():
        (pkg / path).parent.mkdir(parents=True, exist_ok=True)
        (pkg / path).write_text(text)
    edges = import_graph(read_package(pkg))
    assert cycles(edges) == [["bevkit.a.one", "bevkit.b.two", "bevkit.c"]]
    assert cycles(edges, package_of) == [["bevkit.a", "bevkit.b", "bevkit.c"]]
    assert lazy_imports(edges) == []  # explained, yet still an edge of the loop


def test_a_function_level_import_without_its_reason_is_reported():
    src = "def f():\n    from bevkit.records import Route\n\n\ndef g():\n    from bevkit.records import SimState  # lazy: why\n"
    edges = import_graph({"bevkit.stores.x": (src, False), "bevkit.records": ("", False)})
    assert lazy_imports(edges) == ["bevkit.stores.x:2 imports bevkit.records inside a function"]


def test_a_script_block_is_no_import():
    src = 'import bevkit.records\n\nif __name__ == "__main__":\n    from bevkit import cli\n'
    got = [name for name, _, _, _ in imports_of(src, "bevkit.metrics.x")]
    assert got == ["bevkit.records"]


def test_relative_and_aliased_imports_are_read():
    src = "from . import io\nfrom ..raster import store as s\nimport bevkit.cli as c\n"
    got = sorted(name for name, _, _, _ in imports_of(src, "bevkit.stores.dataset"))
    assert got == ["bevkit.cli", "bevkit.raster", "bevkit.raster.store", "bevkit.stores", "bevkit.stores.io"]
