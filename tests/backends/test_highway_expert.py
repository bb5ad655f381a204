"""The highway-env expert's speed planner and wreck passing (bevkit.backends.highway.planner,
.bypass) on the episodes the plain IDM expert got wrong, and their small pieces."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("highway_env")

from bevkit.backends import make_backend  # noqa: E402
from bevkit.backends.highway import backend as highway_backend  # noqa: E402
from bevkit.backends.highway.bypass import Pass, _free_offset, offset_at  # noqa: E402
from bevkit.backends.highway.planner import SpeedPlanner, profile_arcs  # noqa: E402
from bevkit.episode import run_episode  # noqa: E402
from bevkit.metrics.driving import DrivingScorer  # noqa: E402

# First attempts of `bevkit collect --backend highway --routes 16 --min-ds 0 --max-attempts 1`
# (base seed 0, density 8) that the IDM expert drove badly: (town, route index, seed, what
# went wrong). The seed is both the route's and the traffic's (bevkit.stages.collect.attempt_seed).
WRONG = [
    ("roundabout", 5, 950852025, "entered the circle into a car on it"),
    ("roundabout", 0, 1735328375, "a car merging from the east entry drove into its side"),
    ("roundabout", 3, 261994845, "stood behind a wreck in the circle until the timeout, reversing"),
    ("roundabout", 15, 707263277, "stood behind a wreck on its exit until the timeout"),
    ("intersection", 6, 2110637441, "turned left into a car crossing from the east"),
    # and three that earlier planners got wrong (base seeds 3 and 1): two wrecks, one in each
    # lane of the circle just before the exit, one of them beside the ego's tail; four wrecks
    # piled up in the intersection's middle, wider than the turning lane
    ("roundabout", 8, 1733294699, "stood between two wrecks by its exit until the timeout"),
    ("intersection", 1, 45006405, "stood behind a pile of wrecks in the junction until the timeout"),
    # base seed 5: yielding by the least braking that keeps clear, it crept into the junction
    # beside a left-turner that the priority rules held for it, which crept on into it
    ("intersection", 9, 1292533207, "crept into the junction and was hit by a car held for it"),
]


@pytest.fixture(scope="module")
def backend():
    be = make_backend("highway", step_length=0.1, radius=50.0, density=8.0)
    yield be
    be.shutdown()


def _drive(backend, town, index, seed):
    """Step the expert through the episode; (result, min ego speed [m/s], passes seen)."""
    spec = backend.plan_route(town, f"{town}-r{index:03d}", 400.0, seed=seed)
    scorer = DrivingScorer(backend.start(spec, seed))
    min_speed, passed = np.inf, False
    while (st := backend.step()) is not None and not scorer.done:
        scorer.update(st)
        min_speed = min(min_speed, float(backend._ego.speed))
        passed = passed or bool(backend._ego._passes)
    backend.close()
    return scorer.result(), min_speed, passed


@pytest.mark.parametrize("town,index,seed,wrong", WRONG, ids=[f"{w[0]}-r{w[1]}" for w in WRONG])
def test_expert_now_drives_what_it_got_wrong(backend, town, index, seed, wrong):
    result, min_speed, passed = _drive(backend, town, index, seed)
    assert result.termination == "completed", (wrong, result)
    assert not result.counts()["collision_vehicle"], (wrong, result.infractions)
    assert result.driving_score > 95.0, wrong
    assert min_speed >= 0.0, "the expert drove backwards"
    if "wreck" in wrong:
        assert passed, "it should have driven around the wreck"


def test_without_the_planner_those_episodes_fail(backend, monkeypatch):
    """The same seeds with the IDM expert alone: the cases above are real failures."""
    monkeypatch.setattr(highway_backend, "PLANNED", ())
    town, index, seed, _ = WRONG[0]
    spec = backend.plan_route(town, f"{town}-r{index:03d}", 400.0, seed=seed)
    assert run_episode(backend, spec, seed).result.counts()["collision_vehicle"] == 1


def test_profile_arcs_brake_to_a_stop_and_cap_the_speed():
    t = np.array([1.0, 2.0, 4.0])
    d = profile_arcs(8.0, np.array([0.0, -4.0, 2.0]), 10.0, t)
    np.testing.assert_allclose(d[0], 8.0 * t)
    np.testing.assert_allclose(d[1], [6.0, 8.0, 8.0])  # stops after 2 s, 8 m
    np.testing.assert_allclose(d[2], [9.0, 19.0, 39.0])  # 10 m/s after 1 s, then held


def test_free_offset_and_ramps():
    # a wreck blocking -1..2.5 (with clearance): pass on its left, the nearer side
    assert _free_offset([(-1.0, 2.5)], -7.5, 3.5) == -1.0
    # two wrecks side by side leave only beyond the road's band: blocked
    assert _free_offset([(-6.0, 0.5), (0.0, 4.0)], -3.5, 3.5) is None
    # a pass keeps its side while that side is free, as the wrecks' boxes settle
    assert _free_offset([(-1.0, 2.5)], -7.5, 3.5, prefer=2.4) == 2.5
    assert _free_offset([(-1.0, 2.5), (2.0, 6.0)], -7.5, 3.5, prefer=2.4) == -1.0
    p = Pass(s0=20.0, s1=30.0, offset=-2.0, ids=())
    np.testing.assert_allclose(offset_at([p], [0.0, 8.0, 14.0, 25.0, 36.0, 42.0]),
                               [0.0, 0.0, -1.0, -2.0, -1.0, 0.0])


class _Ego:
    LENGTH = 5.0  # [m]

    def __init__(self, speed):
        self.speed = speed  # [m/s]


def test_stop_at_line_yields_at_the_junction_entry():
    stop = SpeedPlanner.stop_at_line
    assert stop(_Ego(8.0), 0.0, None) is None  # no junction on the route
    assert stop(_Ego(8.0), 0.0, 18.5) == pytest.approx(-2.0)  # 16 m to the line at 8 m/s
    assert stop(_Ego(8.0), 0.0, 6.5) is None  # 4 m: too late to stop there
    assert stop(_Ego(0.2), 15.6, 18.5) == 0.0  # standing at the line: hold
    assert stop(_Ego(6.0), 20.0, 18.5) is None  # past it
