"""Deterministic route-level split: every frame of a route lands in the same split."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bevkit.stores.io import atomic_write_json, read_json
from bevkit.stores.schema import SchemaError, schema_tag

SCHEMA = "split"
SPLITS = ("train", "val", "test")


def parse_fractions(text: str) -> tuple[float, float, float]:
    """'94/3/3' -> (0.94, 0.03, 0.03)."""
    try:
        parts = [float(p) for p in text.split("/")]
    except ValueError:
        raise ValueError(f"split {text!r}: expected three numbers like 94/3/3") from None
    if len(parts) != 3 or any(p < 0 for p in parts) or sum(parts) <= 0 or parts[0] == 0:
        raise ValueError(f"split {text!r}: expected three non-negative numbers like 94/3/3, train > 0")
    total = sum(parts)
    return tuple(p / total for p in parts)  # type: ignore[return-value]


def split_routes(route_ids: list[str], fractions: tuple[float, float, float], seed: int = 0) -> dict[str, str]:
    """route id -> split. Reproducible for the same routes, fractions and seed. With at least
    three routes, val and test get one route each when their fraction is non-zero."""
    routes = sorted(set(route_ids))
    order = np.random.default_rng([seed, 7777]).permutation(len(routes))
    n = len(routes)
    n_val = int(round(fractions[1] * n))
    n_test = int(round(fractions[2] * n))
    if n >= 3:
        n_val = max(n_val, 1 if fractions[1] > 0 else 0)
        n_test = max(n_test, 1 if fractions[2] > 0 else 0)
    n_val, n_test = min(n_val, max(n - 1, 0)), min(n_test, max(n - 1 - n_val, 0))
    out = {}
    for rank, i in enumerate(order):
        out[routes[i]] = "val" if rank < n_val else "test" if rank < n_val + n_test else "train"
    return out


def save_split(path: Path, assignment: dict[str, str], fractions, seed: int, dataset: str) -> None:
    atomic_write_json(path, {"schema": schema_tag(SCHEMA), "fractions": list(fractions), "seed": seed,
                             "dataset": dataset, "routes": dict(sorted(assignment.items()))})


def load_split(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise SchemaError(f"{path}: no split (run `bevkit fit-tokenizers` first)")
    d = read_json(path)
    if d.get("schema") != schema_tag(SCHEMA):
        raise SchemaError.mismatch(path, d.get("schema"), SCHEMA, "split ")
    return d
