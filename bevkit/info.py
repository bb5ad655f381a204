"""A short human summary of whatever stages a dataset folder holds."""
from __future__ import annotations

import platform
from pathlib import Path

import numpy as np

from bevkit.stores.dataset import COLLECT, Dataset, split_record
from bevkit.stores.lock import alive
from bevkit.stores.io import read_parquet
from bevkit.stores.manifest import Manifest
from bevkit.stores.read import index_attempts


def dataset_info(root: Path) -> list[str]:
    root = Path(root)
    if not Dataset(root).exists():
        raise FileNotFoundError(f"{root} holds no bevkit dataset (no manifest.json)")
    m = Manifest.load(root)
    lines = [f"dataset {root}  (bevkit {m.data.get('bevkit_version', '?')})"]
    for name, st in m.data["stages"].items():
        p = st["params"]
        lines.append(f"  stage {name}: {stage_state(root, name, st)}")
        if name == COLLECT:
            lines.append(f"    backend {p['backend']}, towns {', '.join(p['towns'])}, {p['routes']} routes x "
                         f"{p['seeds']} seeds, route length {p['route_length']:g} m, density {p['density']:g}/km")
            lines += _collect_lines(root)
    return lines


def stage_state(root: Path, name: str, st: dict) -> str:
    """complete (finished when), failed (some items failed: the command exited 1), running, or
    interrupted (begun by a process that is gone); with how far it got where that is countable."""
    if st["status"] == "complete":
        return f"complete, finished {st.get('finished') or '-'}"
    done = progress(root, name, st)  # only where it is shown: it lists the store's folders
    far = f", {done[0]} of {done[1]} {done[2]}s done" if done and done[1] else ""
    if st["status"] == "partial":
        return f"failed{far}; the same command retries what failed"
    running = _alive(st)
    if running:
        return f"running (process {st['pid']}){far}"
    if running is None:  # recorded before stages said who ran them
        return f"not finished: interrupted or still running{far}; rerun the same command to resume"
    return f"interrupted{far}; rerun the same command to resume"


def _alive(st: dict) -> bool | None:
    """Whether the process that began the stage still runs; None where that cannot be told."""
    pid, host = st.get("pid"), st.get("host")
    if pid is None or host != platform.node():
        return None
    return alive(pid)


def progress(root: Path, name: str, st: dict) -> tuple[int, int, str] | None:
    """(done, total, unit) of the stages made of countable items: episodes collected (an
    index entry each), rasterised, or with their slots extracted."""
    p, ds, (stage, store) = st["params"], Dataset(root), split_record(name)
    if stage == COLLECT:
        return len(ds.index_entries()), len(p["towns"]) * p["routes"] * p["seeds"], "episode"
    if stage == "rasterize" and store:
        return len(ds.bev_episodes(store)), len(ds.kept_episodes()), "episode"
    if stage == "slots-extract" and store:
        return len(ds.slots_episodes(store)), len(ds.bev_episodes(p.get("bev", "bev"))), "episode"
    return None


def _attempt_rows(root: Path) -> dict[str, list]:
    """Every recorded attempt: from the per-episode index entries, which a run writes as each
    episode ends (attempts.parquet only gathers them when the run ends)."""
    ds = Dataset(root)
    entries = ds.index_entries()
    if not entries and ds.attempts_path.exists():
        return read_parquet(ds.attempts_path, "attempts").to_pydict()
    rows = [a for p in entries for a in index_attempts(p)]
    keys = ("episode_id", "attempt", "status", "driving_score", "termination", "frames")
    return {k: [r[k] for r in rows] for k in keys}


def _collect_lines(root: Path) -> list[str]:
    t = _attempt_rows(root)
    if not t or not t["status"]:
        return ["    no finished episodes yet"]
    status = np.array(t["status"])
    ds = np.array(t["driving_score"], dtype=float)
    eps = sorted(set(t["episode_id"]))
    kept = status == "kept"
    first = np.array(t["attempt"]) == 0
    frames = int(np.array(t["frames"])[kept].sum())  # as recorded: info reads no episode's tables
    retried = len({e for e, a in zip(t["episode_id"], t["attempt"]) if a > 0})
    out = [f"    episodes {len(eps)}: kept {int(kept.sum())}, retried {retried}, attempts {len(status)} "
           f"(discarded {int((status == 'discarded').sum())}, errors {int((status == 'error').sum())})",
           f"    frames {frames}",
           f"    expert DS: kept episodes {_ms(ds[kept])}; first attempts {_ms(ds[first])}"]
    terms: dict[str, int] = {}
    for s, term in zip(status, t["termination"]):
        if s != "kept":
            terms[term] = terms.get(term, 0) + 1
    if terms:
        out.append("    discarded/failed attempts by cause: " + ", ".join(f"{k} {v}" for k, v in sorted(terms.items())))
    return out


def _ms(x: np.ndarray) -> str:
    return f"{x.mean():.1f} +- {x.std():.1f} (n={len(x)})" if len(x) else "-"
