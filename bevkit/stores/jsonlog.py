"""Training logs (JSON lines, appended as training goes) that agree with their checkpoint.

A run appends a row, then saves `last.pt` some time later; killed in between, it resumes from
the checkpoint and would append those rows again. `trim_log` drops, before a run (re)starts,
every row past what the checkpoint holds, and a last line cut short by the kill.
"""
from __future__ import annotations

import json
from pathlib import Path

from bevkit.stores.io import atomic_write_bytes


def trim_log(path: Path, key: str, upto: int) -> int:
    """Keep the rows of `path` whose `key` is <= `upto` (0: a run starting from scratch keeps
    none); returns how many rows were dropped. No file: nothing to do."""
    path = Path(path)
    if not path.exists():
        return 0
    kept, dropped = [], 0
    for line in path.read_text(errors="replace").splitlines():
        try:
            row = json.loads(line)
            ok = isinstance(row, dict) and int(row.get(key, upto + 1)) <= upto
        except (ValueError, TypeError):  # a line the kill cut short
            ok = False
        if ok:
            kept.append(line)
        else:
            dropped += 1
    if dropped:
        atomic_write_bytes(path, "".join(f"{line}\n" for line in kept).encode())
    return dropped


__all__ = ["trim_log"]
