"""The driver hook of the shared episode loop (`run_episode(driver=...)`), on a toy backend."""
from __future__ import annotations

import numpy as np
import pytest

from bevkit.backends.base import Backend, Observation, RouteSpec
from bevkit.control import Control
from bevkit.episode import run_episode
from bevkit.records import EgoState, Route, SimState


class LineBackend(Backend):
    """A straight 100 m road; the ego moves at throttle x 10 m/s, or 8 m/s when the expert drives."""

    name, dt = "line", 0.1

    def towns(self):
        return ["line"]

    def check_town(self, town):
        pass

    def map_geometry(self, town):
        raise NotImplementedError

    def plan_route(self, town, route_id, length, seed):
        return RouteSpec(route_id, town, ("e",), 100.0)

    def start(self, route, seed, expert=True):
        self.expert, self.x, self.t, self.controls = expert, 0.0, 0.0, []
        return Route(np.array([[0.0, 0.0], [100.0, 0.0]]), 2.0, 2.0, False)

    def step(self, control=None):
        self.controls.append(control)
        speed = 8.0 if control is None else 10.0 * control.throttle
        self.x += speed * self.dt
        self.t += self.dt
        return SimState(self.t, EgoState(self.x, 0.0, 0.0, speed, 4.9, 2.12), [], np.zeros(0, np.int8), np.zeros((0, 6)))

    def observe(self):
        return Observation(stop_lines=[], light_hazard=self.x > 50.0)

    def close(self):
        pass


class Recording:
    def __init__(self, expert=False):
        self.expert, self.frames, self.controls = expert, [], 0

    def begin(self, backend, route):
        self.route = route

    def frame(self, state, obs, progress):
        self.frames.append((state.time, obs.light_hazard, progress))

    def control(self, state):
        self.controls += 1
        return None if self.expert else Control(0.0, 0.5, 0.0)


def test_a_driver_drives_sees_every_recorded_frame_and_the_scorer_judges_it():
    backend = LineBackend()
    driver = Recording()
    ep = run_episode(backend, backend.plan_route("line", "r", 100, 0), seed=0, driver=driver)
    assert not backend.expert  # external control
    assert backend.controls[0] == Control(0.0, 0.0, 1.0)  # the first step holds still: no state seen yet
    assert all(c == Control(0.0, 0.5, 0.0) for c in backend.controls[1:])  # then the driver's control
    assert len(driver.frames) == ep.frames.num_rows  # one frame call per recorded frame (2 Hz)
    assert np.allclose([t for t, *_ in driver.frames], np.asarray(ep.frames["time"]))
    assert [h for _, h, _ in driver.frames] == np.asarray(ep.frames["light_hazard"]).tolist()  # the same observation
    assert ep.result.termination == "completed" and ep.result.driving_score == 100.0
    assert driver.controls == ep.steps


def test_an_expert_driver_lets_the_backend_drive_and_sabotage_excludes_a_driver():
    backend = LineBackend()
    run_episode(backend, backend.plan_route("line", "r", 100, 0), seed=0, driver=Recording(expert=True))
    assert backend.expert and all(c is None for c in backend.controls)
    with pytest.raises(ValueError, match="exclude"):
        run_episode(backend, backend.plan_route("line", "r", 100, 0), seed=0, sabotage=True, driver=Recording())
