"""A dataset folder's content as digests, without what differs between two identical runs
(timestamps, pids, timings, versions): two datasets made the same way, whatever the order,
interruptions or executor, have the same `content`."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

# what differs between two identical runs; "upstream" is a pipeline's token over the earlier
# stages' start and finish stamps (bevkit.pipeline), so it is a timestamp too
VOLATILE = {"time", "wall_time", "started", "finished", "pid", "host", "seconds", "train_seconds_this_run",
            "step_seconds_this_run", "frames_per_second", "versions", "bevkit_version", "version", "upstream"}
BOOKKEEPING = {".locks", ".manifest.lock"}


def _plain(obj):
    """`obj` (JSON or checkpoint contents) without volatile keys, tensors as their bytes' digest."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0])) if k not in VOLATILE}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "detach"):  # a tensor
        t = obj.detach().cpu().contiguous()
        return f"tensor{tuple(t.shape)}:{t.dtype}:{hashlib.sha256(t.numpy().tobytes()).hexdigest()[:16]}"
    return obj


def file_digest(path: Path) -> str:
    """One file's digest: of its decoded content for JSON, JSON lines, Parquet and checkpoints
    (volatile keys and columns left out), of its bytes otherwise."""
    name = path.name
    if name.endswith(".json") and not name.startswith("zarr"):
        data = _plain(json.loads(path.read_text()))
    elif name.endswith(".jsonl"):
        data = [_plain(json.loads(line)) for line in path.read_text().splitlines()]
    elif name.endswith(".parquet"):
        import pyarrow.parquet as pq  # lazy: only where a dataset holds tables
        table = pq.read_table(path)
        data = _plain(table.drop_columns([c for c in table.column_names if c in VOLATILE]).to_pylist())
    elif name.endswith(".pt"):
        import torch  # lazy: only where it holds checkpoints
        data = _plain(torch.load(path, map_location="cpu", weights_only=True))
    else:
        return hashlib.sha256(path.read_bytes()).hexdigest()
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def content(root: Path | str) -> dict[str, str]:
    """Every file's digest, by its path in the folder (lock files aside)."""
    root = Path(root)
    return {str(p.relative_to(root)): file_digest(p) for p in sorted(root.rglob("*"))
            if p.is_file() and not set(p.relative_to(root).parts) & BOOKKEEPING}


def content_hash(files: dict[str, str]) -> str:
    """The digests of `content` as one short hash."""
    return hashlib.sha256(json.dumps(files, sort_keys=True).encode()).hexdigest()[:12]
