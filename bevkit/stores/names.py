"""Names a user gives (runs, DAgger rounds, stores, variants, pipelines) become folders or file
names inside a dataset. Each must be one plain folder name, so that no path built from it can
leave the dataset, and a stage's output is only ever deleted from inside the dataset folder."""
from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

# Letters, digits and . _ - @ + (town names such as `grid@3` appear in run names); not starting
# with a dot (hidden files and bevkit's own `.tmp-` files) or a dash (read as an option).
_PLAIN = re.compile(r"[A-Za-z0-9_@+][A-Za-z0-9._@+-]{0,127}")


class BadName(ValueError):
    """A user-given name that is not one plain folder name."""


def plain_name(name: object, what: str = "name") -> str:
    """`name` itself if it is one plain folder name; BadName (a ValueError) naming `what` otherwise."""
    if not isinstance(name, str) or not _PLAIN.fullmatch(name):
        raise BadName(f"{what} {name!r} is not a plain folder name: use letters, digits and . _ - @ + "
                      f"(at most 128, not starting with . or -), no / or ..")
    return name


# a BEV store sits beside the dataset's other folders and must not take one of their names
_DATASET_FOLDERS = frozenset({"episodes", "index", "maps", "savi", "slots", "carformer", "vqvae", "results", "viz"})


def bev_store_name(name: object) -> str:
    """A BEV store's name: a plain folder name that is not one of the dataset's own folders."""
    plain_name(name, "BEV store name")
    if name in _DATASET_FOLDERS:
        raise BadName(f"BEV store name {name!r} is a folder the dataset uses for something else; choose another")
    return name


def remove_inside(root: Path, path: Path) -> None:
    """Delete the folder or file `path`, which must lie strictly inside the dataset folder `root`
    (compared after `..` is resolved, symbolic links left as they are): a stage clearing its outputs
    never deletes the dataset itself or anything outside it."""
    base = os.path.abspath(root)
    target = os.path.abspath(path)
    if os.path.commonpath([base, target]) != base or target == base:
        raise BadName(f"refusing to delete {path}: it is not inside the dataset folder {root}")
    p = Path(target)
    if p.is_symlink() or p.is_file():
        p.unlink(missing_ok=True)
    else:
        shutil.rmtree(p, ignore_errors=True)


__all__ = ["BadName", "bev_store_name", "plain_name", "remove_inside"]
