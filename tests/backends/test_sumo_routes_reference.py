"""The route trackers (bevkit.backends.sumo.routes) and the SUMO backend's stop lines against
straightforward numpy references: the same answers, bit for bit, along many random drives."""
from __future__ import annotations

import numpy as np
import pytest

from bevkit.backends.sumo.routes import (HINT_DISTANCE, JUST_PASSED, SEARCH_AHEAD, SEARCH_BACK, RouteGeometry,
                                         RouteLanes, RouteLights)
from bevkit.records import Route


class ReferenceTrack:
    """RouteLanes.hint with numpy over the search window, the full route when lost."""

    def __init__(self, points: np.ndarray):
        self.points, self.at = points, 0

    def hint(self, x: float, y: float) -> int:
        lo, hi = max(self.at - SEARCH_BACK, 0), min(self.at + SEARCH_AHEAD, len(self.points))
        d2 = np.sum((self.points[lo:hi] - (x, y)) ** 2, axis=1)
        k = int(np.argmin(d2))
        if d2[k] > HINT_DISTANCE ** 2:
            d2 = np.sum((self.points - (x, y)) ** 2, axis=1)
            lo, k = 0, int(np.argmin(d2))
            if d2[k] > HINT_DISTANCE ** 2:
                return -1
        self.at = lo + k
        return self.at


def reference_progress(track: ReferenceTrack, s: np.ndarray, x: float, y: float) -> float:
    """RouteLights.progress with numpy vectors: the foot on the two segments around the point tracked."""
    track.hint(x, y)
    pts, k = track.points, track.at
    best = (np.inf, float(s[k]))
    for a in (k - 1, k):
        if 0 <= a < len(pts) - 1:
            seg = pts[a + 1] - pts[a]
            t = float(np.clip(np.dot((x, y) - pts[a], seg) / max(np.dot(seg, seg), 1e-12), 0.0, 1.0))
            d = float(np.hypot(*(pts[a] + t * seg - (x, y))))
            if d < best[0]:
                best = (d, float(s[a] + t * (s[a + 1] - s[a])))
    return best[1]


def reference_scored(light_s: list[float], s: float) -> list[int]:
    i = next((i for i, at in enumerate(light_s) if at > s), len(light_s))
    return [j for j in (i - 1, i) if 0 <= j < len(light_s) and (j == i or s - light_s[j] <= JUST_PASSED)]


def _random_geometry(rng: np.random.Generator) -> tuple[RouteGeometry, list[float]]:
    """A winding route about 1 m between points (some closer, as where lanes meet), which can
    come back near itself, with stop lines at random points along it."""
    n = int(rng.integers(80, 300))
    heading = np.cumsum(rng.normal(0.0, 0.15, n))
    step = rng.choice([1.0, 0.999, 0.3, 1e-3], size=n, p=[0.85, 0.1, 0.04, 0.01])
    pts = np.cumsum(np.stack([np.cos(heading) * step, np.sin(heading) * step], axis=-1), axis=0) * rng.uniform(0.5, 30)
    route = Route(pts, 1.6, 1.6, False)
    at = np.sort(rng.choice(len(route.points), size=int(rng.integers(0, 6)), replace=False))
    lights = [(float(route.s[k]), "tls", j, None, *route.points[k]) for j, k in enumerate(at)]
    lanes = [("e", 0)] * len(route.points)
    return RouteGeometry(route, lights, 0, lanes), [light[0] for light in lights]


def _drive(rng: np.random.Generator, points: np.ndarray) -> np.ndarray:
    """Positions [m] along the route with lateral noise, hesitations, jumps and points far off."""
    k = np.clip(np.cumsum(rng.choice([0, 1, 2, -1, 15], size=400, p=[0.2, 0.5, 0.2, 0.05, 0.05])), 0, len(points) - 1)
    xy = points[k] + rng.normal(0.0, rng.choice([0.3, 2.0, 8.0]), size=(len(k), 2))
    xy[rng.random(len(k)) < 0.02] += 50.0  # lost for a step
    return xy


@pytest.mark.parametrize("seed", range(40))
def test_route_trackers_match_the_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    g, light_s = _random_geometry(rng)
    lanes, lights = RouteLanes(g), RouteLights(g)
    ref_lanes, ref_lights = ReferenceTrack(g.route.points), ReferenceTrack(g.route.points)
    for x, y in _drive(rng, g.route.points).tolist():
        k = ref_lanes.hint(x, y)
        assert lanes.hint(x, y) == (("e", 0) if k >= 0 else ("", -1))
        assert lanes.at == ref_lanes.at
        s = reference_progress(ref_lights, g.route.s, x, y)
        assert lights.progress(x, y) == s  # bit for bit
        assert lights.track.at == ref_lights.at
        assert lights.scored_at(s) == reference_scored(light_s, s)
        assert lights.foot(x, y) == s  # asked again at the same point: the same answer


def test_the_two_segments_around_a_corner_are_compared_as_numpy_does():
    """Points on the bisector inside a corner are equally near both segments around it, up to
    rounding: which foot wins (the progress differs by metres) matches the numpy reference."""
    pts = np.array([[0.0, 0.0], [10.0, 0.0], [17.0, 7.0], [17.0, 17.0]])
    g = RouteGeometry(Route(pts, 1.6, 1.6, False), [], 0, [("e", 0)] * 4)
    a, b = (pts[0] - pts[1]) / 10.0, (pts[2] - pts[1]) / np.hypot(7.0, 7.0)
    bisector = (a + b) / np.hypot(*(a + b))
    wins = set()
    for h in np.linspace(0.01, 3.0, 3000):
        x, y = (pts[1] + h * bisector).tolist()
        ref = ReferenceTrack(g.route.points)
        ref.at = 1
        expected = reference_progress(ref, g.route.s, x, y)
        lights = RouteLights(g)
        lights.track.at = 1
        assert lights.progress(x, y) == expected
        wins.add(expected < g.route.s[1])
    assert wins == {True, False}  # both segments win somewhere: the comparison is exercised


def test_sumo_stop_lines_match_the_route_lights_asked_every_step():
    """The backend looks a route line up only when the ego is near one: the lines (and their
    states) are those the route's lights name when asked at every step, as before."""
    libsumo = pytest.importorskip("libsumo")
    from bevkit.backends.sumo.backend import _STATE, SumoBackend

    backend = SumoBackend(density=2.0)
    spec = backend.plan_route("grid", "ref", 500.0, seed=3)
    backend.start(spec, seed=11)
    try:
        route_lights = backend._route_lights
        ref = ReferenceTrack(backend._lights_ahead.track.points)
        s_along = np.asarray(backend._lights_ahead.s)
        light_s = [light[0] for light in route_lights]
        seen = 0
        for step in range(1500):
            state = backend.step()
            if state is None:
                break
            ego = state.ego
            expected = []
            for i in reference_scored(light_s, reference_progress(ref, s_along, ego.x, ego.y)):
                _s, tls, link, line, mx, my = route_lights[i]
                if abs(mx - ego.x) < 20.0 and abs(my - ego.y) < 20.0:
                    expected.append((line.id, _STATE.get(libsumo.trafficlight.getRedYellowGreenState(tls)[link], "g")))
            assert [(sl.id, sl.state) for sl in state.stop_lines] == expected
            seen += bool(expected)
            if step % 5 == 0:  # a recorded frame: the light hazard asks the same tracker
                backend.observe()
                ref.hint(ego.x, ego.y)
        assert seen > 0  # the route's lines were crossed
    finally:
        backend.close()
