"""pyproject.toml declares every package that bevkit imports, pins SUMO to one release line and
names its licence."""
import ast
import re
import sys
from importlib.metadata import packages_distributions
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python < 3.11
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent


def project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def requirement_name(req: str) -> str:
    return re.split(r"[<>=~!;\[ ]", req, maxsplit=1)[0].strip().lower().replace("_", "-")


def imported_top_level(folder: Path, module_level_only: bool = False) -> set[str]:
    """Top-level names of the packages imported under `folder`; with `module_level_only`, only
    the imports outside functions (what importing the module needs)."""
    names = set()
    for f in folder.rglob("*.py"):
        tree = ast.parse(f.read_text(), str(f))
        in_function = {id(n) for fn in ast.walk(tree) if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef))
                       for n in ast.walk(fn)}
        for node in ast.walk(tree):
            if module_level_only and id(node) in in_function:
                continue
            if isinstance(node, ast.Import):
                names |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names - set(sys.stdlib_module_names) - {"bevkit"}


def undeclared(imports: set[str], declared: set[str]) -> list[str]:
    dists = packages_distributions()
    out = []
    for name in sorted(imports):
        # a module of no installed distribution (tomli on Python 3.11+) is looked for by its own name
        candidates = {d.lower().replace("_", "-") for d in dists.get(name, [name])}
        if not candidates & declared:
            out.append(f"{name} ({', '.join(sorted(candidates))})")
    return out


def test_every_imported_package_is_declared():
    """A module-level import is a dependency; one inside a function may instead be an optional
    extra's (the code that needs it says how to install it)."""
    declared = {requirement_name(r) for r in project()["dependencies"]}
    extras = {requirement_name(r) for reqs in project()["optional-dependencies"].values() for r in reqs}
    assert undeclared(imported_top_level(ROOT / "bevkit", module_level_only=True), declared) == []
    assert "datasets" in imported_top_level(ROOT / "bevkit") - imported_top_level(ROOT / "bevkit", True)
    assert undeclared(imported_top_level(ROOT / "bevkit"), declared | extras) == []
    imports = imported_top_level(ROOT / "bevkit")
    assert {"scipy", "gymnasium", "tomli", "safetensors", "traci", "sumo"} <= imports  # the scan sees them
    extra_only = ["datasets (datasets)", "ray (ray)"]  # the `hf` and `ray` extras', imported where used
    assert undeclared(imports, declared) == extra_only
    # the scan would tell: without scipy and gymnasium declared, as before
    assert undeclared(imports, declared - {"scipy", "gymnasium"}) == sorted(
        extra_only + ["gymnasium (gymnasium)", "scipy (scipy)"])
    assert "tomli>=2.0; python_version < '3.11'" in project()["dependencies"]


def test_sumo_packages_are_one_release_line():
    sumo = {requirement_name(r): r for r in project()["dependencies"]
            if requirement_name(r) in ("libsumo", "eclipse-sumo", "sumolib", "traci", "sumo-data")}
    assert len(sumo) == 5
    lines = {re.search(r"~=\s*(\d+\.\d+)\.0$", r).group(1) for r in sumo.values()}
    assert len(lines) == 1, sumo


def test_licence_file_and_field():
    assert project()["license"] == "MIT" and project()["license-files"] == ["LICENSE"]
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
