"""Versioned data contracts: the JSON files in `schemas/` name each table's columns and types."""
from __future__ import annotations

import json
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


@lru_cache(maxsize=None)
def load_schema(name: str) -> dict:
    path = SCHEMA_DIR / f"{name}.json"
    if not path.exists():
        raise SchemaError(f"no schema named {name!r} in {SCHEMA_DIR}")
    return json.loads(path.read_text())


def schema_tag(name: str) -> str:
    return f"{name}/v{load_schema(name)['version']}"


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
