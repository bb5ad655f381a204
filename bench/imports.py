"""How bevkit's modules import each other, counted from the source with `ast` by the very
reader of `tests/test_layers.py` (nothing is imported or run):

    internal imports   import statements of a bevkit module, and how many stand inside a function
    cycles             the strongly connected groups of modules (and of packages) that import
                       each other, wherever the import stands; their members are listed
    lines              lines of bevkit/*.py

`--package DIR` counts another checkout's bevkit/ (e.g. `git archive REV bevkit | tar -x -C /tmp/rev`
to compare with an earlier revision).

    python bench/imports.py [--package DIR]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_layers import PACKAGE, cycles, import_graph, package_of, read_package  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--package", type=Path, default=PACKAGE, help="a bevkit/ folder [default: this checkout's]")
    package = ap.parse_args().package.resolve()
    sources = read_package(package)
    edges = import_graph(sources)
    statements = {(e.src, e.line): e.in_function for e in edges}  # one per import statement
    lazy = sum(statements.values())
    print(f"{package}: {len(sources)} modules, {sum(s.count(chr(10)) for s, _ in sources.values())} lines")
    print(f"internal imports: {len(statements)} statements, {lazy} inside a function, "
          f"{len(statements) - lazy} at module level")
    for unit, name in ((lambda m: m, "modules"), (package_of, "packages")):
        found = cycles(edges, unit)
        print(f"import cycles between {name}: {len(found)}")
        for c in found:
            print(f"  {len(c)}: {' '.join(c)}")


if __name__ == "__main__":
    main()
