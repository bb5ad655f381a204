"""Crash-safe writes and schema-checked Parquet: what every stage writes goes through here.

Nothing half-written is ever visible: files and episode folders are written under a hidden
temporary name and renamed into place (rename is atomic on one filesystem).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bevkit.stores import read
from bevkit.stores.schema import SchemaError, check_table, schema_tag

TMP_PREFIX = ".tmp-"


@contextlib.contextmanager
def atomic_file(path: Path, keep_suffix: bool = False, required: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside `path`; once the block succeeds, what was written there
    replaces `path` in one rename. On failure, or where nothing was written, `path` is left as
    it was; with `required` (writers that always write), a temporary file gone by then is an
    OSError. The temporary name ends in random letters, so that globs for `path`'s suffix never
    see it, unless `keep_suffix` (for writers that choose the format by the suffix)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(tmp_name(path) + (path.suffix if keep_suffix else ""))
    try:
        yield tmp
        if tmp.exists():
            os.replace(tmp, path)
        elif required:
            raise _vanished(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _vanished(tmp: Path, path: Path) -> OSError:
    return OSError(f"{tmp} vanished before it could be renamed to {path} (removed by another "
                   f"process?); {path} was not written")


def tmp_name(path: Path) -> str:
    """A hidden temporary name beside `path` holding this process's pid, so that clean-up
    tells a live writer's file from a killed one's (`bevkit.stores.lock.remove_dead_tmp`)."""
    return f"{TMP_PREFIX}{Path(path).name}.{os.getpid()}-{uuid.uuid4().hex[:8]}"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_file(path, required=True) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def atomic_write_json(path: Path, obj: object) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=_jsonable) + "\n").encode())


def atomic_write_png(path: Path, bgr: np.ndarray) -> None:
    """An (H, W, 3) uint8 BGR image (OpenCV's order) as a PNG."""
    import cv2  # only the writers of pictures need it

    ok, png = cv2.imencode(".png", bgr)
    if not ok:
        raise OSError(f"could not encode {path} as PNG")
    atomic_write_bytes(Path(path), png.tobytes())


def _jsonable(o: object) -> object:
    if hasattr(o, "item"):  # numpy scalars
        return o.item()
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_json(path: Path) -> dict:
    """A JSON object, or one line naming the file and its fix (`bevkit.stores.read`)."""
    return read.read_json(path)


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary folder; on success it replaces `path` in one rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(tmp_name(path))
    tmp.mkdir()
    try:
        yield tmp
        if not tmp.is_dir():
            raise _vanished(tmp, path)
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def write_parquet(table: pa.Table, path: Path, schema: str) -> None:
    """Write `table` tagged with its schema (name/version), after checking it conforms."""
    check_table(table, schema)
    meta = dict(table.schema.metadata or {})
    meta[b"bevkit.schema"] = schema_tag(schema).encode()
    table = table.replace_schema_metadata(meta)
    with atomic_file(path, required=True) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_parquet(path: Path, schema: str, columns: list[str] | None = None) -> pa.Table:
    """Read and validate: a file of another schema or version fails with a clear message."""
    path = Path(path)
    if not path.exists():
        raise read.unreadable(path, f"missing (expected a {schema} table)")
    with read.decoding(path, f"{schema} table"):  # truncated or overwritten: say which file
        meta = pq.read_schema(path).metadata or {}
    tag = meta.get(b"bevkit.schema", b"").decode()
    if tag != schema_tag(schema):
        raise SchemaError.mismatch(path, tag, schema)
    with read.decoding(path, f"{schema} table"):  # a footer intact over damaged pages
        table = pq.read_table(path, columns=columns)
    if columns is None:
        try:
            check_table(table, schema)
        except SchemaError as e:  # the tag fits, the columns do not
            raise SchemaError.in_file(path, schema, str(e)) from None
    return table


def file_hash(path: str | Path) -> str:
    """sha256 of a checkpoint file, first 16 hex digits: names what was made with it (slots
    extracted, closed-loop results) so that a retrained file at the same path never passes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:16]
