"""Versioned data contracts: the JSON files in `schemas/` name each table's columns and types,
and the command that writes a file of the schema anew ("rebuild")."""
from __future__ import annotations

import json
import shlex
from functools import lru_cache
from pathlib import Path

import pyarrow as pa

SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"

_TYPES = {
    "int": pa.types.is_integer, "float": pa.types.is_floating, "bool": pa.types.is_boolean,
    "string": lambda t: pa.types.is_string(t) or pa.types.is_large_string(t),
    "list<string>": lambda t: pa.types.is_list(t) and pa.types.is_string(t.value_type),
    "list<float>": lambda t: pa.types.is_list(t) and pa.types.is_floating(t.value_type),
}


class SchemaError(ValueError):
    """Data on disk does not match the schema this bevkit version reads."""

    @classmethod
    def mismatch(cls, path: str | Path, found: str | None, name: str, what: str = "") -> "SchemaError":
        """`path` is tagged with another version of schema `name` than this bevkit reads: says
        which, and ends with the command that rebuilds it."""
        return cls(f"{path}: {what}schema {found or 'untagged'!r}, this bevkit reads {schema_tag(name)!r}"
                   + rebuild_hint(path, name))

    @classmethod
    def in_file(cls, path: str | Path, name: str, problem: str) -> "SchemaError":
        """`path`, a file of schema `name`, does not hold what the schema says: the problem, then
        the command that rebuilds it."""
        return cls(f"{path}: {problem}{rebuild_hint(path, name)}")


@lru_cache(maxsize=None)
def load_schema(name: str) -> dict:
    path = SCHEMA_DIR / f"{name}.json"
    if not path.exists():
        raise SchemaError(f"no schema named {name!r} in {SCHEMA_DIR}")
    return json.loads(path.read_text())


def schema_tag(name: str) -> str:
    return f"{name}/v{load_schema(name)['version']}"


def dataset_of(path: str | Path) -> Path | None:
    """The dataset folder that holds `path`: the nearest of the three folders above it (a
    dataset's files lie at most that deep) whose manifest.json is a bevkit dataset's."""
    for folder in Path(path).absolute().parents[:3]:
        try:
            if json.loads((folder / "manifest.json").read_text()).get("format") == "bevkit-dataset":
                return folder
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            continue
    return None


def rebuild_hint(path: str | Path, name: str) -> str:
    """How to write `path` (a file of schema `name`) anew: "; rebuild it, ...: `bevkit ... --force`",
    naming its dataset folder and store; "" for a schema that names no command."""
    command = load_schema(name).get("rebuild")
    if not command:
        return ""
    root = dataset_of(path)
    command = command.format(dataset=shlex.quote(str(root)) if root else "DATASET",
                             store=shlex.quote(Path(path).absolute().parent.name))
    return f"; rebuild it, with the options it was made with: `{command}`"


def check_table(table: pa.Table, name: str) -> None:
    """Every required column present with the declared type kind; extra columns allowed."""
    spec = load_schema(name)
    problems = []
    for col, kind in spec["columns"].items():
        if col not in table.column_names:
            if table.num_rows or spec.get("strict_empty", False):
                problems.append(f"missing column {col!r}")
            continue
        if not _TYPES[kind](table.schema.field(col).type):
            problems.append(f"column {col!r} is {table.schema.field(col).type}, expected {kind}")
    if problems:
        raise SchemaError(f"table does not match schema {schema_tag(name)}: " + "; ".join(problems))
