"""Where SUMO's programs (netgenerate, netconvert, sumo, ...) are: found one way for all of them.

libsumo runs inside Python and needs none; the town builder and the expert's fork do. The
eclipse-sumo wheel that brings libsumo also brings its programs, of the same SUMO version, so
they come first: a virtual environment that is not activated has none of them on PATH, and
another SUMO on PATH may build other networks than the one the town cache keys on.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path


class MissingTool(FileNotFoundError):
    """No such SUMO program anywhere bevkit looks."""


def _wheel_bin() -> Path | None:
    try:
        import sumo  # the eclipse-sumo wheel
    except ImportError:
        return None
    return Path(sumo.SUMO_HOME) / "bin"


def sumo_tool(name: str) -> str:
    """The executable of SUMO program `name`: the eclipse-sumo wheel's, else $SUMO_HOME/bin's,
    else the first on PATH; MissingTool (one line, naming the places tried) when none is."""
    tried = []
    home = os.environ.get("SUMO_HOME")
    for folder in (_wheel_bin(), Path(home) / "bin" if home else None):
        if folder is None:
            continue
        path = folder / name
        if path.is_file() and os.access(path, os.X_OK):
            return str(path)
        tried.append(str(folder))
    found = shutil.which(name)
    if found:
        return found
    raise MissingTool(f"no SUMO program {name!r} in {', '.join(tried + ['PATH'])} "
                      f"(install eclipse-sumo or set SUMO_HOME)")


__all__ = ["MissingTool", "sumo_tool"]
