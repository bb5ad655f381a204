"""The expert's raw driving scores per town: mean and min DS, RC, collisions, timeouts,
other terminations and infractions, and the episodes below 100.

Two ways in:
  python bench/expert_ds.py DATASET [DATASET ...]
      reads each dataset's attempts.parquet (first attempts only, so a collection run with
      `--min-ds 0 --max-attempts 1` is the raw expert);
  python bench/expert_ds.py --drive --backend highway --town roundabout [--town ...] --routes 16
      drives the same routes and seeds `bevkit collect` would (base seed --seed, first
      attempts), records nothing, and prints the same table: for trying expert changes;
      `--no-planner` drives highway-env's IDM/MOBIL expert alone, for comparison.

Read it as: `DS` mean over episodes, `min` the worst one, `RC` mean route completion,
`coll` counted vehicle collisions, `tout` timeouts, `other` every other failed termination
(blocked, route deviation, ended: highway-env's expert ends an episode once it has crashed
and stopped), `infr` every other infraction (red lights, stop signs, static collisions),
`off %` the mean share of the completed route passed outside the route lanes (it multiplies
IS by 1 - share), `time` the mean episode length in simulated seconds.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path


def rows_from_dataset(root: Path) -> list[dict]:
    import pyarrow.parquet as pq

    rows = []
    for a in pq.read_table(root / "attempts.parquet").to_pylist():
        if a["attempt"] != 0:
            continue
        events = json.loads(a["infractions"] or "[]")
        penalties = math.prod(i["penalty"] for i in events)
        rows.append({"town": a["town"], "episode": a["episode_id"], "ds": a["driving_score"],
                     "rc": a["route_completion"], "termination": a["termination"],
                     "kinds": [i["kind"] for i in events], "time": a["sim_time"],
                     # IS = penalties x (1 - share outside the route lanes)
                     "off": 100.0 * (1.0 - a["infraction_score"] / penalties) if penalties > 0 else 0.0})
    return rows


def rows_from_driving(backend_name: str, towns: list[str], routes: int, seed: int, density: float,
                      route_length: float, step_length: float) -> list[dict]:
    from bevkit.backends import make_backend
    from bevkit.stages.collect import attempt_seed
    from bevkit.episode import run_episode

    be = make_backend(backend_name, step_length=step_length, radius=50.0, density=density)
    rows = []
    for town in towns:
        for r in range(routes):
            rid = f"{town}-r{r:03d}"
            s = attempt_seed(seed, rid, 0, 0)  # plan_route and attempt 0 both use it
            spec = be.plan_route(town, rid, route_length, seed=s)
            res = run_episode(be, spec, s).result
            penalties = math.prod(i.penalty for i in res.infractions)
            off = 1.0 - res.infraction_score / penalties if penalties > 0 else 0.0
            rows.append({"town": town, "episode": f"{rid}-s00", "ds": res.driving_score,
                         "rc": res.route_completion, "termination": res.termination,
                         "kinds": [i.kind for i in res.infractions], "time": res.duration,
                         "off": 100.0 * off})
    if hasattr(be, "shutdown"):
        be.shutdown()
    return rows


def table(rows: list[dict]) -> str:
    by_town = defaultdict(list)
    for r in rows:
        by_town[r["town"]].append(r)
    out = ["| town | n | DS | min | RC | coll | tout | other | infr | off % | time [s] |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for town, rs in by_town.items():
        ds = [r["ds"] for r in rs]
        coll = sum(k == "collision_vehicle" for r in rs for k in r["kinds"])
        infr = sum(k != "collision_vehicle" for r in rs for k in r["kinds"])
        tout = sum(r["termination"] == "timeout" for r in rs)
        other = sum(r["termination"] not in ("completed", "timeout") for r in rs)
        out.append(f"| {town} | {len(rs)} | {sum(ds) / len(ds):.1f} | {min(ds):.1f} | "
                   f"{sum(r['rc'] for r in rs) / len(rs):.1f} | {coll} | {tout} | {other} | {infr} | "
                   f"{sum(r['off'] for r in rs) / len(rs):.2f} | {sum(r['time'] for r in rs) / len(rs):.1f} |")
    bad = [r for r in rows if r["ds"] < 100 - 1e-6]
    if bad:
        out.append("")
        out += [f"  {r['episode']}: DS {r['ds']:.1f} RC {r['rc']:.1f} {r['termination']} {r['kinds']} "
            f"off-lane {r['off']:.1f} %" for r in bad]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("datasets", nargs="*", type=Path)
    p.add_argument("--drive", action="store_true", help="drive the routes instead of reading datasets")
    p.add_argument("--backend", default="highway")
    p.add_argument("--town", action="append", help="repeat for several (default: the backend's towns)")
    p.add_argument("--routes", type=int, default=16)
    p.add_argument("--seed", type=int, default=0, help="collect's base seed")
    p.add_argument("--density", type=float, default=8.0, help="[vehicles / km of lane], collect's default")
    p.add_argument("--route-length", type=float, default=400.0, help="[m], collect's default")
    p.add_argument("--step-length", type=float, default=0.1, help="[s]")
    p.add_argument("--no-planner", action="store_true",
                   help="--drive, highway: the IDM/MOBIL expert alone, without its speed planner and wreck passing")
    a = p.parse_args(argv)
    if a.drive:
        from bevkit.backends import make_backend

        if a.no_planner:
            from bevkit.backends.highway import backend as highway_backend

            highway_backend.PLANNED = ()  # the scenarios where the expert plans: none

        towns = a.town or make_backend(a.backend).towns()
        rows = rows_from_driving(a.backend, towns, a.routes, a.seed, a.density, a.route_length, a.step_length)
    elif a.datasets:
        rows = [r for d in a.datasets for r in rows_from_dataset(d)]
    else:
        p.error("give DATASET folders, or --drive")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
