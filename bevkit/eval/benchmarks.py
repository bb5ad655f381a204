"""Named closed-loop benchmarks: which routes, in which towns, under which traffic.

A benchmark names its routes by how to plan them (town, length asked, planning seeds), not by
stored edge lists: `plan_route` is deterministic, so the same name gives the same routes on
every machine, and the planned edges are written into every result for the record.

Held-out towns: the collected datasets use the plain town names (`grid`, `spider`, `random`,
i.e. seed 0 of each kind, see bevkit.backends.sumo.towns); a town `KIND@SEED` with SEED > 0
is another netgenerate draw of shape parameters and another net, which training never saw.
`seen_towns` checks that against a dataset's collect parameters.

Held-out seeds: highway-env has one road layout per scenario, so its benchmarks hold out
traffic instead: a run's traffic seed (`Benchmark.traffic_seed`) is drawn apart from the seeds
collect draws (`bevkit.stages.collect.attempt_seed`), and `seen_seeds` checks it against the
seeds a dataset's episode index recorded.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field, replace

import numpy as np

from bevkit.backends.base import Backend, RouteSpec

LONGEST = 1e5  # [m] asked of plan_route: farther than any route, so its closest pick is the longest


@dataclass(frozen=True)
class BenchmarkRoute:
    town: str
    route_id: str
    length: float = LONGEST  # [m] wanted; LONGEST: the longest routes plan_route finds
    plan_seeds: tuple[int, ...] = (0,)  # several: plan with each, keep the closest (or longest)
    rank: int = 0  # with LONGEST: the rank-th longest of the seeds' routes, none part of another (0: the longest)

    @property
    def pool(self) -> tuple:
        """Routes with the same pool share their candidates."""
        return self.town, self.length, self.plan_seeds

    def candidates(self, backend: Backend) -> list[RouteSpec]:
        """One route per plan seed. plan_route draws from the seed alone, so routes of one
        town with the same seeds and length share these."""
        return [backend.plan_route(self.town, self.route_id, self.length, seed=s) for s in self.plan_seeds]

    def pick(self, specs: list[RouteSpec]) -> RouteSpec:
        if self.length < LONGEST:
            return replace(min(specs, key=lambda r: abs(r.length - self.length)), route_id=self.route_id)
        distinct: dict[tuple[str, ...], RouteSpec] = {}
        for r in specs:
            distinct.setdefault(r.edges, r)
        ranked: list[RouteSpec] = []
        for r in sorted(distinct.values(), key=lambda r: -r.length):  # stable: ties stay in seed order
            # a route along part of a longer one only drives that one again
            if not any(set(r.edges) <= set(longer.edges) for longer in ranked):
                ranked.append(r)
        if self.rank >= len(ranked):
            raise ValueError(f"{self.route_id}: the {len(self.plan_seeds)} plan seeds give {len(ranked)} distinct "
                             f"routes in {self.town}, rank {self.rank} asked")
        return replace(ranked[self.rank], route_id=self.route_id)

    def plan(self, backend: Backend) -> RouteSpec:
        return self.pick(self.candidates(backend))


@dataclass(frozen=True)
class Benchmark:
    name: str
    description: str
    backend: str
    routes: tuple[BenchmarkRoute, ...]
    density: float  # background traffic (backend unit; SUMO: vehicles per km of lane)
    step_length: float = 0.1  # [s]
    radius: float = 50.0  # [m] actors seen around the ego
    fps: float = 2.0  # policy steps (and recorded frames) per second
    seed: int = 0  # base of the per-(route, run) traffic seeds
    options: dict = field(default_factory=dict)  # further backend options
    held_out: str = "towns"  # what training never saw: "towns" (other nets) or "seeds" (other traffic)

    def backend_options(self) -> dict:
        return dict(step_length=self.step_length, radius=self.radius, density=self.density, **self.options)

    def traffic_seed(self, route_id: str, run: int) -> int:
        """Run r of a route always meets the same traffic, whatever the policy."""
        ss = np.random.SeedSequence([self.seed, zlib.crc32(route_id.encode()), run, 2718281])
        return int(ss.generate_state(1)[0] % (2**31 - 1))

    @property
    def towns(self) -> list[str]:
        return sorted({r.town for r in self.routes})

    def plan(self, backend: Backend) -> list[RouteSpec]:
        pools: dict[tuple, list[RouteSpec]] = {}  # a town's routes ranked from one pool plan it once
        for r in self.routes:
            if r.pool not in pools:
                pools[r.pool] = r.candidates(backend)
        return [r.pick(pools[r.pool]) for r in self.routes]

    def to_dict(self) -> dict:
        return {"name": self.name, "description": self.description, "backend": self.backend,
                "density": self.density, "step_length": self.step_length, "radius": self.radius, "fps": self.fps,
                "seed": self.seed, "towns": self.towns,
                "routes": [{"town": r.town, "route_id": r.route_id, "length": r.length,
                            "plan_seeds": list(r.plan_seeds), **({"rank": r.rank} if r.rank else {})}
                           for r in self.routes],
                # only where not the default, so that results stored before it still match
                **({"held_out": self.held_out} if self.held_out != "towns" else {})}


_LONGEST6_TOWNS = ("grid@1", "grid@2", "spider@1", "spider@2", "random@1", "random@2")
# Longest6 (TransFuser, the paper's benchmark) is the six longest routes of each of six towns,
# 36 in all: a run's mean over them varies far less between runs than one over six routes
ROUTES_PER_TOWN = 6
POOL_SEEDS = 30  # each plans 60 routes and keeps its longest; the towns' six longest distinct of those


def _longest_routes(town: str, n: int) -> tuple[BenchmarkRoute, ...]:
    return tuple(BenchmarkRoute(town, f"longest-{town.replace('@', '')}-{k + 1}", LONGEST, tuple(range(POOL_SEEDS)), k)
                 for k in range(n))


HIGHWAY_SCENARIOS = ("highway", "merge", "roundabout", "intersection")
HIGHWAY_ROUTES = 10  # per scenario in highway-4
HIGHWAY_LENGTH = 400.0  # [m] highway: along the start lane (the pipeline's route_length); others end at the exit
# [vehicles / km of lane] twice collect's default (which pipelines/highway.toml keeps), as
# sumo-longest6 is denser than the SUMO collections: on highway-4-lite (one run), constant
# velocity scored 90 at 8 and 85 at 16, the expert 100 at 16
HIGHWAY_DENSITY = 16.0


def _highway_routes(n: int) -> tuple[BenchmarkRoute, ...]:
    """n routes per scenario; hw-SCENARIO-(k+1) is planned with seed k, which picks its start
    lane (highway) and exit (intersection); collect's routes draw theirs from hashed seeds."""
    return tuple(BenchmarkRoute(s, f"hw-{s}-{k + 1:02d}", HIGHWAY_LENGTH, (k,))
                 for s in HIGHWAY_SCENARIOS for k in range(n))


_HIGHWAY = ("traffic seeds training never drew (the scenarios' roads are the collected ones), "
            f"{HIGHWAY_DENSITY:g} vehicles / lane-km where the scenario takes a density (highway, intersection)")

_DENSE = "dense mixed traffic (15 vehicles / lane-km: cars, trucks, buses, motorcycles, bicycles)"

BENCHMARKS: dict[str, Benchmark] = {b.name: b for b in (
    Benchmark(
        name="sumo-longest6",
        description=f"the six longest distinct routes (of 30 x 60 planned) in each of six SUMO towns training "
                    f"never saw ({', '.join(_LONGEST6_TOWNS)}), 36 in all as in Longest6, {_DENSE}",
        backend="sumo",
        routes=tuple(r for t in _LONGEST6_TOWNS for r in _longest_routes(t, ROUTES_PER_TOWN)),
        density=15.0),
    Benchmark(
        name="sumo-longest6-lite",
        description=f"the longest route (of 3 x 60 planned) in each of sumo-longest6's six towns: a sixth of its "
                    f"time, its std over runs far larger (the expert: 7.7 against 0.8, reports/cpu-reference.md), {_DENSE}",
        backend="sumo",
        # each the longest of seeds 0 to 2's, one route per town
        routes=tuple(BenchmarkRoute(t, f"longest-{t.replace('@', '')}", LONGEST, (0, 1, 2)) for t in _LONGEST6_TOWNS),
        density=15.0),
    Benchmark(
        name="sumo-smoke",
        description="two short routes (about 150 m) in a held-out grid town, light traffic: tests and quickstart",
        backend="sumo",
        routes=(BenchmarkRoute("grid@1", "smoke-a", 150.0, (0,)), BenchmarkRoute("grid@1", "smoke-b", 150.0, (1,))),
        density=8.0),
    Benchmark(
        name="highway-4",
        description=f"{HIGHWAY_ROUTES} routes in each of the four highway-env scenarios "
                    f"({', '.join(HIGHWAY_SCENARIOS)}), {4 * HIGHWAY_ROUTES} in all, {_HIGHWAY}",
        backend="highway",
        routes=_highway_routes(HIGHWAY_ROUTES),
        density=HIGHWAY_DENSITY, held_out="seeds"),
    Benchmark(
        name="highway-4-lite",
        description=f"the first two routes of each scenario of highway-4, 8 in all: screening, {_HIGHWAY}",
        backend="highway",
        routes=_highway_routes(2),
        density=HIGHWAY_DENSITY, held_out="seeds"),
)}


def get_benchmark(name: str) -> Benchmark:
    """A benchmark by name; ValueError listing the known names otherwise."""
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}: use one of {', '.join(sorted(BENCHMARKS))}")
    return BENCHMARKS[name]


def seen_towns(benchmark: Benchmark, dataset_towns: list[str]) -> list[str]:
    """The benchmark's towns that the dataset also collected in (empty: all held out).
    `grid` and `grid@0` are the same town. A benchmark that holds out seeds drives the
    collected towns by design (`seen_seeds` checks it)."""
    def norm(t: str) -> str:
        return t[:-2] if t.endswith("@0") else t
    if benchmark.held_out != "towns":
        return []
    seen = {norm(t) for t in dataset_towns}
    return [t for t in benchmark.towns if norm(t) in seen]


def seen_seeds(benchmark: Benchmark, runs: int, dataset_seeds: set[int]) -> list[str]:
    """The benchmark's (route, run) episodes whose traffic seed the dataset also drove, as
    ROUTE-runN (empty: all held out). Only for benchmarks that hold out seeds."""
    if benchmark.held_out != "seeds":
        return []
    return [f"{r.route_id}-run{k}" for r in benchmark.routes for k in range(runs)
            if benchmark.traffic_seed(r.route_id, k) in dataset_seeds]
