"""A short human summary of whatever stages a dataset folder holds."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from bevkit.stores import layout
from bevkit.stores.io import read_parquet
from bevkit.stores.manifest import Manifest


def dataset_info(root: Path) -> list[str]:
    root = Path(root)
    if not Manifest.exists(root):
        raise FileNotFoundError(f"{root} holds no bevkit dataset (no manifest.json)")
    m = Manifest.load(root)
    lines = [f"dataset {root}  (bevkit {m.data.get('bevkit_version', '?')})"]
    for name, st in m.data["stages"].items():
        p = st["params"]
        lines.append(f"  stage {name}: {st['status']}, finished {st.get('finished') or '-'}")
        if name == "collect":
            lines.append(f"    backend {p['backend']}, towns {', '.join(p['towns'])}, {p['routes']} routes x "
                         f"{p['seeds']} seeds, route length {p['route_length']:g} m, density {p['density']:g}/km")
            lines += _collect_lines(root)
    return lines


def _collect_lines(root: Path) -> list[str]:
    path = layout.attempts_path(root)
    if not path.exists():
        return ["    no finished episodes yet"]
    t = read_parquet(path, "attempts").to_pydict()
    status = np.array(t["status"])
    ds = np.array(t["driving_score"], dtype=float)
    eps = sorted(set(t["episode_id"]))
    kept = status == "kept"
    first = np.array(t["attempt"]) == 0
    frames = sum(pq.ParquetFile(layout.episode_dir(root, e) / "frames.parquet").metadata.num_rows
                 for e in layout.kept_episodes(root))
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
