"""Where a Gymnasium episode comes from: a benchmark's routes, or routes drawn in towns.

Each reset draws its episode from the env's `np_random` only, so `reset(seed=s)` and every
unseeded reset after it repeat exactly. A benchmark episode is one of `bevkit eval drive`'s
(route, run) pairs, with that run's traffic seed and episode name: the same route, traffic
and raster colours, which is what lets an env rollout score as the evaluation does.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bevkit.backends.base import Backend, RouteSpec
from bevkit.eval.benchmarks import get_benchmark

SEED_RANGE = 2**31 - 1  # plan and traffic seeds are drawn below this
RUN_RANGE = 1000  # an unseeded benchmark reset draws its run (traffic) among this many


@dataclass(frozen=True)
class Episode:
    spec: RouteSpec
    traffic_seed: int
    name: str  # the rollout's id: seeds the raster colours as in `bevkit eval drive`


@dataclass
class BenchmarkEpisodes:
    """A named benchmark's routes. reset options: `route` (index or route id) and `run` (the
    eval drive run whose traffic seed is used); what is not given is drawn."""

    benchmark: str
    _specs: list[RouteSpec] = field(default_factory=list, repr=False)

    @property
    def backend(self) -> str:
        return get_benchmark(self.benchmark).backend

    def backend_options(self) -> dict:
        return get_benchmark(self.benchmark).backend_options()

    @property
    def fps(self) -> float:
        return get_benchmark(self.benchmark).fps

    def specs(self, backend: Backend) -> list[RouteSpec]:
        """The benchmark's routes, planned once (deterministic, as eval drive plans them)."""
        if not self._specs:
            self._specs = get_benchmark(self.benchmark).plan(backend)
        return self._specs

    def draw(self, backend: Backend, rng: np.random.Generator, options: dict) -> Episode:
        specs = self.specs(backend)
        # both draws always happen, so the generator advances alike whatever the options
        index, run = int(rng.integers(len(specs))), int(rng.integers(RUN_RANGE))
        route = options.get("route", index)
        if isinstance(route, str):
            ids = [s.route_id for s in specs]
            if route not in ids:
                raise ValueError(f"{self.benchmark} has no route {route!r}: use one of {', '.join(ids)}")
            route = ids.index(route)
        if not 0 <= int(route) < len(specs):
            raise ValueError(f"route index {route} out of range: {self.benchmark} has {len(specs)} routes")
        spec, run = specs[int(route)], int(options.get("run", run))
        return Episode(spec, get_benchmark(self.benchmark).traffic_seed(spec.route_id, run), f"{spec.route_id}-run{run}")


@dataclass
class TownEpisodes:
    """Routes of about `route_length` [m] planned in `towns` (SUMO towns or highway-env
    scenarios) with drawn plan and traffic seeds. reset options: `town`, `route_seed`,
    `traffic_seed`; what is not given is drawn."""

    backend: str
    towns: tuple[str, ...]
    route_length: float = 400.0  # [m] (highway: along the start lane; other scenarios end at their exit)
    density: float | None = None  # background traffic (None: the backend's default)
    step_length: float = 0.1  # [s]
    radius: float = 50.0  # [m] actors seen around the ego
    fps: float = 2.0  # policy steps per second

    def backend_options(self) -> dict:
        options = dict(step_length=self.step_length, radius=self.radius)
        return options if self.density is None else {**options, "density": self.density}

    def draw(self, backend: Backend, rng: np.random.Generator, options: dict) -> Episode:
        town = self.towns[int(rng.integers(len(self.towns)))]
        plan, traffic = (int(s) for s in rng.integers(SEED_RANGE, size=2))
        town = options.get("town", town)
        plan, traffic = int(options.get("route_seed", plan)), int(options.get("traffic_seed", traffic))
        spec = backend.plan_route(town, f"{town}-r{plan}", self.route_length, seed=plan)
        return Episode(spec, traffic, f"{spec.route_id}-s{traffic}")
