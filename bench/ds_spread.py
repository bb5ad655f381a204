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
from pathlib import Path

import numpy as np

from bevkit.eval.drive import run_means
from bevkit.metrics.driving import PENALTY
from bevkit.stores.io import read_json

TARGET_STD = 5.0  # [DS points] issue #8: std over 3 runs below 5
DRAWS = 20_000


def route_table(result: dict) -> tuple[np.ndarray, np.ndarray]:
    """(routes,) lengths [km] and mean completions [%] of the result's routes."""
    rows = result["per_route"]
    return (np.array([r["length"] / 1000.0 for r in rows]),
            np.array([r["RC"]["mean"] for r in rows]))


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
    for path in args.results:
        result = read_json(path)
        ds = np.array(run_means(result["episodes"], "driving_score"))
        km, rc = route_table(result)
        runs = len(ds)
        rates = rates_of(result)
        std = draw_std(km, rc, rates, runs, rng)
        lo, med, hi = np.percentile(std, [5, 50, 95])
        print(f"| {result['variant']} | {', '.join(f'{v:.1f}' for v in ds)} | {ds.std(ddof=1):.1f} | "
              f"{rates['collision_vehicle']:.2f} | {med:.1f} ({lo:.1f}-{hi:.1f}) | "
              f"{(std < TARGET_STD).mean():.0%} |")

    # vehicle collisions alone, full completion: how rare they must be for the target's std
    full = np.full_like(rc, 100.0)
    for rate in (0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0):
        std = draw_std(km, full, {"collision_vehicle": rate}, runs, rng)
        print(f"vehicle collisions {rate:.2f} / km alone, RC 100 on the last result's routes: "
              f"std over {runs} runs < {TARGET_STD:g} in {(std < TARGET_STD).mean():.0%} of draws, "
              f"median {np.median(std):.1f}")


if __name__ == "__main__":
    main()
