"""Reading what bevkit wrote: every decode error becomes one line naming the file and its fix.

A file can be truncated (a copy cut short, a full disk), overwritten or simply the wrong one
(`--checkpoint split.json`). Whatever library fails to decode it (json, Arrow, Zarr, zstd,
torch), the command says `PATH: WHAT IS WRONG - HOW TO REMAKE IT` and exits 2 (`Unreadable`
is a SchemaError, which the CLI reports as bad input), never a traceback.
"""
from __future__ import annotations

import contextlib
import json
import logging
from pathlib import Path
from typing import Iterator

from bevkit.stores.schema import SchemaError


class Unreadable(SchemaError):
    """A file that cannot be decoded, or is not what it should be; the message says how to fix it."""


def dataset_of(path: Path) -> Path | None:
    """The dataset folder holding `path` (the nearest parent with a manifest.json, at any depth:
    a Zarr chunk lies deeper than schema.dataset_of looks), if any."""
    for parent in Path(path).absolute().parents:
        if (parent / "manifest.json").is_file():
            return parent
    return None


def remedy(path: Path) -> str:
    """How to get a good copy of `path` back, from where it lives inside a dataset."""
    path = Path(path)
    root = dataset_of(path)
    if path.name == "manifest.json":
        return "restore it from a copy, or start the stages again in a new folder"
    if root is None:
        return "pass another file"
    parts = path.absolute().relative_to(root).parts
    if not parts or (parts[0] in ("savi", "carformer", "vqvae", "slots") and len(parts) < 3):
        return "pass another file"  # the dataset folder or a run's folder itself
    top = parts[0]
    if top == "index" or top == "episodes":
        ep = parts[1].removesuffix(".json")
        return (f"delete {root / 'episodes' / ep} and {root / 'index' / (ep + '.json')}, "
                f"then rerun `bevkit collect` to collect that episode again")
    if top in ("attempts.parquet", "routes.parquet"):
        return "rerun `bevkit collect` (it rewrites the file from DATASET/index)"
    if top == "maps":
        return f"delete {root / 'maps'} and rerun `bevkit collect` (it writes the maps again)"
    if top in ("split.json", "tokenizers.json"):
        return "rerun `bevkit fit-tokenizers --force`"
    if top == "slots":
        return f"delete {root.joinpath(*parts[:3])} and rerun `bevkit slots extract` (it extracts what is missing)"
    if path.name == "last.pt":
        return "delete it: the same command then trains from the start"
    if top == "savi":
        return f"rerun `bevkit slots train --force --name {parts[1]}`"
    if top == "carformer":
        return f"rerun `bevkit train --force --name {parts[1]}`"
    if top == "vqvae":
        return f"rerun `bevkit vqvae train --force --name {parts[1]}`"
    if len(parts) > 1 and parts[1].endswith(".zarr"):  # a BEV store: DATASET/NAME/EPISODE.zarr
        return f"delete {root.joinpath(*parts[:2])} and rerun `bevkit rasterize` (it rasterises what is missing)"
    return "remake it with the command that wrote it, with --force"


def unreadable(path: Path, what: str) -> Unreadable:
    return Unreadable(f"{path}: {what} - {remedy(path)}")


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:200]


@contextlib.contextmanager
def decoding(path: Path, kind: str) -> Iterator[None]:
    """Whatever decoding `path` raises below becomes `Unreadable` ("not a readable KIND
    (truncated?)"). Only around the read itself: the errors caught are broad."""
    try:
        yield
    except SchemaError:  # already says what is wrong with which file (Unreadable, a schema mismatch)
        raise
    except (OSError, ValueError, RuntimeError, KeyError, TypeError, EOFError, UnicodeDecodeError) as e:
        # a failed Zarr read leaves its chunk tasks pending; asyncio would list each at exit
        logging.getLogger("asyncio").setLevel(logging.CRITICAL)
        if isinstance(e, FileNotFoundError) and not Path(path).exists():
            raise unreadable(path, f"missing (expected {kind})") from None
        raise unreadable(path, f"not a readable {kind} (truncated?): {_first_line(e)}") from None


def read_json(path: Path, shape: type = dict) -> dict | list:
    """A JSON file whose top level is a `shape` (dict or list)."""
    path = Path(path)
    with decoding(path, "JSON file"):
        data = json.loads(path.read_bytes())
    if not isinstance(data, shape):
        names = {dict: "object", list: "array", str: "string", int: "number", float: "number"}
        raise unreadable(path, f"holds a JSON {names.get(type(data), 'value')}, not the "
                               f"{names.get(shape, shape.__name__)} bevkit writes there")
    return data


def index_attempts(path: Path) -> list:
    """The attempts of one collect index entry (DATASET/index/EPISODE.json)."""
    return require(path, read_json(path), {"attempts": list}, "a collect index entry")["attempts"]


def require(path: Path, data: dict, keys: dict[str, type], what: str) -> dict:
    """`data` with each of `keys` present and of its type, or Unreadable naming the first one missing."""
    for key, kind in keys.items():
        if not isinstance(data.get(key), kind):
            raise unreadable(path, f"not {what}: {key!r} missing or not a {kind.__name__}")
    return data


TORCH_MAGIC = (b"PK\x03\x04", b"\x80")  # torch.save's zip container; the legacy pickle format


def load_torch(path: Path, kind: str = "torch") -> object:
    """What torch saved in `path` (plain data and tensors only: weights_only). `kind` names
    what the caller wants, for the line refusing a file that is no torch file at all."""
    import pickle

    import torch

    path = Path(path)
    fix = f"pass a {kind} checkpoint ({_where(kind)})" if kind in KINDS else "pass a torch checkpoint"
    if path.is_dir():
        raise Unreadable(f"{path}: a folder, not a checkpoint file - {fix}")
    if not path.exists():
        raise Unreadable(f"{path}: missing - {fix}")
    with open(path, "rb") as f:
        head = f.read(4)
    if not head.startswith(TORCH_MAGIC):  # another kind of file passed where a checkpoint goes
        raise Unreadable(f"{path}: not a torch checkpoint file - {fix}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, OSError, RuntimeError, EOFError, ValueError, KeyError, UnicodeDecodeError):
        # torch's own message (a page about weights_only, or miniz's) says nothing more useful
        raise unreadable(path, "not a readable torch checkpoint (truncated?)") from None


KINDS = ("SAVi", "CarFormer", "VQ-VAE")


def checkpoint_kind(ck: object) -> str | None:
    """Which of KINDS a loaded checkpoint is, told by what only that kind records."""
    if not isinstance(ck, dict) or not isinstance(ck.get("config"), dict) or not isinstance(ck.get("state_dict"), dict):
        return None
    if "sample_config" in ck:
        return "CarFormer"
    if "codebook_size" in ck["config"]:
        return "VQ-VAE"
    if "slot_size" in ck["config"]:
        return "SAVi"
    return None


def read_checkpoint(path: Path, kind: str, needs: tuple[str, ...] = ()) -> dict:
    """A whole checkpoint of `kind` (one of KINDS) holding the keys `needs` (a resume's
    optimizer state, say), or Unreadable saying what it is instead."""
    return check_checkpoint(Path(path), load_torch(path, kind), kind, needs)


def check_checkpoint(path: Path, ck: object, kind: str, needs: tuple[str, ...] = ()) -> dict:
    """`ck` (what `load_torch(path)` gave) if it is a whole `kind` checkpoint with `needs`."""
    found = checkpoint_kind(ck)
    if found != kind:
        what = f"a {found} checkpoint" if found else "not a bevkit checkpoint"
        raise Unreadable(f"{path}: {what}, where a {kind} checkpoint is needed - pass a {kind} checkpoint "
                         f"({_where(kind)})")
    missing = [k for k in needs if k not in ck]
    if missing:
        raise unreadable(path, f"an incomplete {kind} checkpoint (no {', '.join(missing)})")
    return ck


def _where(kind: str) -> str:
    return {"SAVi": "DATASET/savi/NAME/best.pt", "CarFormer": "DATASET/carformer/NAME/best.pt",
            "VQ-VAE": "DATASET/vqvae/NAME/best.pt"}[kind]


def build_model(path: Path, ck: dict, kind: str, from_config):
    """`from_config(ck["config"])` with the checkpoint's weights; a config or weights that do
    not fit each other (a damaged or hand-edited file) are Unreadable too."""
    try:
        model = from_config(ck["config"])
        model.load_state_dict(ck["state_dict"])
    except (ValueError, TypeError, KeyError, RuntimeError) as e:
        raise unreadable(path, f"an incomplete {kind} checkpoint ({_first_line(e)})") from None
    return model


__all__ = ["KINDS", "Unreadable", "build_model", "check_checkpoint", "checkpoint_kind", "dataset_of", "decoding",
           "index_attempts", "load_torch", "read_checkpoint", "read_json", "remedy", "require", "unreadable"]
