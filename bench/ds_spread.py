"""How much of a driving score's std over runs is the dice of its infractions.

    python bench/ds_spread.py data/cpu-ref/results/drive-sumo-longest6-expert.json \
        data/cpu-ref/results/drive-sumo-longest6-carformer-slot-attributes-br3-d2.json

A route's DS is its completion times 0.6 per vehicle collision (and the other penalties), so
one collision on one of six routes moves a run's mean by 6.7 points. For each drive result
this prints each run's DS and its std over runs (as `bevkit eval drive` does, ddof 1), then
draws runs in which each route's infractions of each kind come at the drive's own rate per km
(Poisson, pooled over its routes) with each route's own mean completion: the std over as many
runs that such a policy would show (median, 90% range) and how often it falls below the
target's 5. Last, the same for vehicle collisions alone at a sweep of rates [1/km], with
full completion on the last result's routes: how rare collisions must be for a std below 5.
"""
import argparse
import json
from pathlib import Path

import numpy as np

from bevkit.metrics.driving import PENALTY

TARGET_STD = 5.0  # [DS points] issue #8: std over 3 runs below 5
DRAWS = 20_000


def runs_ds(result: dict) -> np.ndarray:
    """(R,) each run's mean DS over its routes."""
    by_run: dict[int, list[float]] = {}
    for e in result["episodes"]:
        by_run.setdefault(int(e["run"]), []).append(float(e["driving_score"]))
    return np.array([np.mean(v) for _, v in sorted(by_run.items())])


def route_table(result: dict) -> tuple[np.ndarray, np.ndarray]:
    """(routes,) lengths [km] and mean completions [%] of the result's routes."""
    by_route: dict[str, list[dict]] = {}
    for e in result["episodes"]:
        by_route.setdefault(e["route_id"], []).append(e)
    km = np.array([v[0]["route_length"] / 1000.0 for v in by_route.values()])
    rc = np.array([np.mean([e["route_completion"] for e in v]) for v in by_route.values()])
    return km, rc


def draw_std(km: np.ndarray, rc: np.ndarray, rates: dict[str, float], runs: int,
             rng: np.random.Generator) -> np.ndarray:
    """(DRAWS,) the std over `runs` runs of a policy whose infractions of each kind come at
    rates [1/km] on routes of lengths km and completions rc."""
    score = np.ones((DRAWS, runs, len(km)))
    for kind, rate in rates.items():
        n = rng.poisson(rate * km * rc / 100.0, size=score.shape)  # over the distance driven
        score *= PENALTY[kind] ** n
    ds = (rc * score).mean(axis=2)  # (DRAWS, runs)
    return ds.std(axis=1, ddof=1)


def rates_of(result: dict) -> dict[str, float]:
    per_km = result["per_km"]["per_km"]
    return {k: float(per_km.get(k, 0.0)) for k in PENALTY}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="+", type=Path, help="drive result JSONs (bevkit eval drive)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    print(f"| drive | runs' DS | std | vehicle coll. / km | drawn std: median (5-95%) | drawn std < {TARGET_STD:g} |")
    print("|---|---|---|---|---|---|")
    km = rc = runs = None
    for path in args.results:
        result = json.loads(path.read_text())
        ds = runs_ds(result)
        km, rc = route_table(result)
        runs = len(ds)
        std = draw_std(km, rc, rates_of(result), runs, rng)
        lo, med, hi = np.percentile(std, [5, 50, 95])
        print(f"| {result['variant']} | {', '.join(f'{v:.1f}' for v in ds)} | {ds.std(ddof=1):.1f} | "
              f"{rates_of(result)['collision_vehicle']:.2f} | {med:.1f} ({lo:.1f}-{hi:.1f}) | "
              f"{(std < TARGET_STD).mean():.0%} |")

    # the vehicle collision rate (alone, full completion) below which half the draws meet the target
    full = np.full_like(rc, 100.0)
    for rate in (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0):
        std = draw_std(km, full, {"collision_vehicle": rate}, runs, rng)
        print(f"vehicle collisions {rate:.2f} / km alone, RC 100 on the last result's routes: "
              f"std over {runs} runs < {TARGET_STD:g} in {(std < TARGET_STD).mean():.0%} of draws, "
              f"median {np.median(std):.1f}")


if __name__ == "__main__":
    main()
