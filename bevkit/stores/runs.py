"""The files of a trained run, the same names for every model (SAVi, VQ-VAE, CarFormer):

    RUN/best.pt        the checkpoint to use: CarFormer's best validation epoch, SAVi's and
                       the VQ-VAE's final step
    RUN/last.pt        the resumable checkpoint
    RUN/metrics.jsonl  the training curve, one JSON object a line
    RUN/result.json    the final evaluation
    RUN/loss.png       the curves of metrics.jsonl, drawn when the run ends (bevkit.viz.loss_curves)
    RUN/tensorboard/   the same rows as TensorBoard events, where asked for (`--log tensorboard`)

SAVi and VQ-VAE runs made before these names hold checkpoint.pt, log.jsonl and eval.json:
readers go through `run_file` / `existing`, which find the old name where the new one is missing.
"""
from __future__ import annotations

from pathlib import Path

BEST, LAST, METRICS, RESULT, CURVES = "best.pt", "last.pt", "metrics.jsonl", "result.json", "loss.png"
TENSORBOARD = "tensorboard"
OLD_NAMES = {BEST: "checkpoint.pt", METRICS: "log.jsonl", RESULT: "eval.json"}


def existing(path: str | Path) -> Path:
    """`path` itself, unless it is missing and names a run file (best.pt, ...) whose old name
    beside it exists (a run made before the common names): then that one."""
    path = Path(path)
    old = OLD_NAMES.get(path.name)
    if old is not None and not path.exists() and (path.parent / old).exists():
        return path.parent / old
    return path


def run_file(run: str | Path, name: str) -> Path:
    """RUN/name (BEST, LAST, METRICS, RESULT), or its old name in a run made before them."""
    return existing(Path(run) / name)


def adopt(run: str | Path, name: str) -> Path:
    """RUN/name for a writer that appends to it: a run made before the common names and resumed
    now renames its old file first, so that its curve goes on in one file."""
    path, found = Path(run) / name, run_file(run, name)
    if found != path:
        found.replace(path)
    return path


__all__ = ["BEST", "CURVES", "LAST", "METRICS", "OLD_NAMES", "RESULT", "TENSORBOARD", "adopt", "existing", "run_file"]
