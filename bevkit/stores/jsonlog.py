"""Training logs (JSON lines, appended as training goes) that agree with their checkpoint.

A run appends a row, then saves `last.pt` some time later; killed in between, it resumes from
the checkpoint and would append those rows again. `trim_log` drops, before a run (re)starts,
every row past what the checkpoint holds, and a last line cut short by the kill.

`MetricsLog` appends the rows; asked to, it also sends every row's numbers to TensorBoard.
"""
from __future__ import annotations

import json
import math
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


TENSORBOARD_INSTALL = "pip install 'bevkit[tensorboard]'  (or: pip install tensorboard)"
BOOKKEEPING = ("step", "epoch", "time")  # columns that place a row, not curves of their own


class MissingTensorBoard(ImportError):
    """TensorBoard logging asked for without the `tensorboard` package."""


def check_tensorboard() -> None:
    """MissingTensorBoard, naming the install line, unless torch's TensorBoard writer can load."""
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401  (it imports tensorboard)
    except ImportError:
        raise MissingTensorBoard(f"--log tensorboard needs the `tensorboard` package: {TENSORBOARD_INSTALL}") from None


def flat_numbers(row: dict, prefix: str = "") -> dict[str, float]:
    """A metrics row's numbers, nested tables flattened ("val/loss"), bookkeeping left out."""
    out = {}
    for k, v in row.items():
        if isinstance(v, dict):
            out.update(flat_numbers(v, f"{prefix}{k}/"))
        elif isinstance(v, (int, float)) and not isinstance(v, bool) and k not in BOOKKEEPING and math.isfinite(v):
            out[f"{prefix}{k}"] = float(v)
    return out


class MetricsLog:
    """RUN/metrics.jsonl opened for appending, one JSON row a `write`; with `tensorboard` (a
    folder), each row's numbers also go to TensorBoard event files there, against the row's
    step. A resumed run (`resume_step` > 0) drops the events past it, as `trim_log` drops rows."""

    def __init__(self, path: Path, tensorboard: Path | None = None, resume_step: int = 0):
        self.file = open(path, "a")
        self.board = None
        if tensorboard is not None:
            check_tensorboard()
            from torch.utils.tensorboard import SummaryWriter  # lazy: an optional extra, heavy to import
            self.board = SummaryWriter(str(tensorboard), purge_step=resume_step or None)

    def write(self, row: dict) -> None:
        self.file.write(json.dumps(row) + "\n")
        if self.board is not None:
            for name, value in flat_numbers(row).items():
                self.board.add_scalar(name, value, int(row.get("step", row.get("epoch", 0))))

    def flush(self) -> None:
        self.file.flush()
        if self.board is not None:
            self.board.flush()

    def close(self) -> None:
        self.file.close()
        if self.board is not None:
            self.board.close()


__all__ = ["MetricsLog", "MissingTensorBoard", "TENSORBOARD_INSTALL", "check_tensorboard", "flat_numbers", "trim_log"]
