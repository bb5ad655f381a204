"""Agent pieces: policy registry, the constant-velocity baseline, the control loop and its
creeping rule, the input builder's context."""
from __future__ import annotations

import numpy as np
import pytest

from bevkit.agent.loop import AgentDriver, blocked_ahead, box_ahead, path_ahead
from bevkit.agent.policies import (POLICIES, AgentFrame, ConstantVelocityPolicy, DrivingPolicy, ExpertPolicy,
                                   make_policy, register_policy)
from bevkit.backends.base import Observation
from bevkit.records import EgoState, Route, SimState, to_ego_frame


def _state(x=0.0, speed=0.0, actors=(), t=0.0) -> SimState:
    arr = np.array(actors, dtype=np.float64).reshape(-1, 6)
    return SimState(time=t, ego=EgoState(x, 0.0, 0.0, speed, 4.9, 2.12), actor_ids=[f"a{i}" for i in range(len(arr))],
                    actor_classes=np.zeros(len(arr), np.int8), actors=arr)


class _Backend:
    dt = 0.1

    def map_geometry(self, town):  # pragma: no cover - no raster in these tests
        raise AssertionError


class Standing(DrivingPolicy):
    """Always asks to stand still (all waypoints at the ego)."""
    name = "standing"

    def act(self, frame):
        return np.zeros((4, 2))


def test_registry_names_policies_and_refuses_unknown_ones():
    assert {"expert", "constant-velocity", "carformer"} <= set(POLICIES)
    assert isinstance(make_policy("expert"), ExpertPolicy) and make_policy("expert").expert
    cv = make_policy("constant-velocity", min_speed=3.0)
    assert isinstance(cv, ConstantVelocityPolicy) and not cv.expert and cv.min_speed == 3.0
    with pytest.raises(ValueError, match="unknown policy 'nope'.*expert.*constant-velocity.*carformer"):
        make_policy("nope")
    with pytest.raises(ValueError, match="checkpoint"):
        make_policy("carformer", dataset="/nonexistent")
    register_policy("standing-test", Standing)
    try:
        assert make_policy("standing-test").name == "standing"
    finally:
        POLICIES.pop("standing-test")


def test_constant_velocity_follows_the_route_at_the_current_speed():
    # an L-shaped route: 20 m east, then north
    pts = np.array([[float(x), 0.0] for x in range(21)] + [[20.0, float(y)] for y in range(1, 30)])
    route = Route(pts, 2.0, 2.0, False)
    policy = ConstantVelocityPolicy(min_speed=2.0)
    frame = AgentFrame(index=0, state=_state(x=10.0, speed=8.0), obs=Observation([], False), progress=10.0,
                       route=route, sim_dt=0.1)
    wp = policy.act(frame)
    steps = np.linalg.norm(np.diff(np.vstack([[0, 0], wp]), axis=0), axis=1)
    assert steps[0] == pytest.approx(4.0)  # 8 m/s x 0.5 s, straight
    assert wp[-1, 1] > 5.0  # 16 m along the route is round the corner, on the left
    slow = policy.act(AgentFrame(0, _state(x=10.0, speed=0.0), Observation([], False), 10.0, route, 0.1))
    assert slow[0] == pytest.approx([1.0, 0.0])  # at rest: the 2 m/s floor
    end = policy.act(AgentFrame(0, _state(x=49.0), Observation([], False), route.length, route, 0.1))
    assert np.allclose(end, end[0])  # past the route end the waypoints collapse: it brakes


def _driver(policy, creep=True):
    route = Route(np.array([[0.0, 0.0], [500.0, 0.0]]), 2.0, 2.0, False)
    d = AgentDriver(policy, "ep", "town", creep=creep)
    d.begin(_Backend(), route)
    return d


def _stand(driver, seconds, actors=(), light=False):
    """Feed a standing ego for `seconds`: frames at 2 Hz, controls at 10 Hz; -> the controls."""
    out = []
    for step in range(int(round(seconds / 0.1))):
        s = _state(actors=actors, t=step * 0.1)
        if step % 5 == 0:
            driver.frame(s, Observation([], light), 0.0)
        out.append(driver.control(s))
    return out


def test_creeping_starts_after_12_5_s_standing_and_crawls_for_0_5_s():
    d = _driver(Standing())
    controls = _stand(d, 14.0)
    throttle = np.array([c.throttle for c in controls])
    assert np.all(throttle[:124] == 0) and all(c.brake == 1.0 for c in controls[:124])  # 12.4 s: still standing
    assert np.all(throttle[124:129] > 0)  # the crawl: 0.5 s of throttle
    assert np.all(throttle[130:] == 0)  # and then the policy's standstill again
    assert d.creeps == 1 and d.creep_steps == 5


@pytest.mark.parametrize("why", ["red light", "vehicle ahead", "switched off"])
def test_no_creeping_at_a_red_light_behind_a_vehicle_or_when_off(why):
    ahead = [(2.45 + 3.0, 0.0, 0.0, 4.0, 1.8, 0.0)]  # a car 3 m ahead of the front bumper
    d = _driver(Standing(), creep=why != "switched off")
    controls = _stand(d, 20.0, actors=ahead if why == "vehicle ahead" else (), light=why == "red light")
    assert all(c.throttle == 0 for c in controls) and d.creeps == 0


def test_the_creep_box_is_2_by_8_m_in_front_of_the_bumper():
    ego = EgoState(0.0, 0.0, np.pi / 2, 0.0, 4.9, 2.12)  # heading north
    x, y, yaw, length, width = box_ahead(ego)
    assert (x, y, length, width) == pytest.approx((0.0, 2.45 + 4.0, 8.0, 2.0))
    north = SimState(0.0, ego, ["a"], np.zeros(1, np.int8), np.array([[0.0, 9.0, 0.0, 1.0, 1.0, 0.0]]))
    side = SimState(0.0, ego, ["a"], np.zeros(1, np.int8), np.array([[2.5, 9.0, 0.0, 1.0, 1.0, 0.0]]))
    far = SimState(0.0, ego, ["a"], np.zeros(1, np.int8), np.array([[0.0, 12.0, 0.0, 1.0, 1.0, 0.0]]))
    assert blocked_ahead(north) and not blocked_ahead(side) and not blocked_ahead(far)


def test_waypoints_stay_anchored_in_the_world_between_policy_steps():
    class Ahead(DrivingPolicy):
        name = "ahead"

        def act(self, frame):
            return np.array([[2.0, 1.0], [4.0, 2.0], [6.0, 3.0], [8.0, 4.0]])

    d = _driver(Ahead())
    d.frame(_state(), Observation([], False), 0.0)
    d.control(_state())
    world = d._world_path.copy()
    d.control(_state(x=1.0, speed=4.0))  # the ego moved on: the same points, seen from where it is now
    assert np.allclose(d._world_path, world)
    assert np.allclose(to_ego_frame(world[1:], 1.0, 0.0, 0.0)[0], [1.0, 1.0])


def test_between_policy_steps_the_controller_gets_the_path_from_now_on():
    path = np.array([[0.0, 0.0], [2.0, 1.0], [4.0, 2.0], [6.0, 3.0], [8.0, 4.0]])  # ego, then 4 waypoints
    assert np.allclose(path_ahead(path, 0.0, 0.5), path[1:])
    # 0.25 s on, each waypoint is half-way to the next; past the end the last one is held
    assert np.allclose(path_ahead(path, 0.25, 0.5), [[3.0, 1.5], [5.0, 2.5], [7.0, 3.5], [8.0, 4.0]])

    class Fixed(DrivingPolicy):
        name = "fixed"

        def act(self, frame):
            return path[1:]

    # each control step advances the sampling by the simulation step; a prediction restarts it
    d = _driver(Fixed())
    d.frame(_state(), Observation([], False), 0.0)
    for _ in range(3):
        d.control(_state())
    assert d._since == pytest.approx(3 * d.dt)
    d.frame(_state(), Observation([], False), 0.0)
    assert d._since == 0.0


def test_the_expert_gets_no_control_and_bad_waypoints_are_refused():
    d = _driver(ExpertPolicy())
    d.frame(_state(), Observation([], False), 0.0)
    assert d.expert and d.control(_state()) is None

    class Broken(DrivingPolicy):
        name = "broken"

        def act(self, frame):
            return np.full((4, 2), np.nan)

    with pytest.raises(ValueError, match="broken"):
        _driver(Broken()).frame(_state(), Observation([], False), 0.0)


def test_input_builder_pads_the_context_and_tokenises_its_own_predictions(pipeline_dataset):
    import pyarrow as pa

    from bevkit.agent.inputs import FRAME_COLUMNS, InputBuilder
    from bevkit.data.carformer import SampleConfig
    from bevkit.stores.dataset import Dataset
    from bevkit.tokenize.kmeans import TokenizerSet

    tk = TokenizerSet.load(Dataset(pipeline_dataset).tokenizers_path)
    b = InputBuilder(tk, SampleConfig(representation="bev", context=3))

    def push(speed):
        b.push(pa.table({c: [speed if c == "ego_speed" else 0.0] for c in FRAME_COLUMNS}),
               np.zeros((8, 4, 4), np.uint8))

    push(0.0)
    batch = b.batch()
    assert batch["speed_value"].shape == (1, 3) and batch["scene"].shape == (1, 3, 8, 4, 4)
    rest = tk["waypoints"].encode(np.zeros((1, 4, 2), np.float32)).reshape(-1)
    assert np.array_equal(batch["waypoint_tokens"][0].numpy(), np.stack([rest] * 3))
    moving = np.stack([np.arange(1, 5) * 3.0, np.zeros(4)], axis=-1)
    b.record_prediction(moving)
    push(6.0)
    batch = b.batch()
    assert batch["speed_value"][0].tolist() == [0.0, 0.0, 6.0]  # oldest first, the first frame repeated
    toks = batch["waypoint_tokens"][0].numpy()
    assert np.array_equal(toks[0], rest)  # padding stood still
    assert np.array_equal(toks[1], tk["waypoints"].encode(moving[None].astype(np.float32)).reshape(-1))
    with pytest.raises(ValueError, match="scene_mask"):
        b.push(pa.table({c: [0.0] for c in FRAME_COLUMNS}), np.zeros((8, 4, 4), np.uint8), np.ones(4, bool))
