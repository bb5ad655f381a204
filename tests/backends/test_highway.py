"""The highway-env backend: scenarios, routes, frames, coordinates, external control,
seed-repeat filtering through `collect`, and crashes the metrics must see."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

pytest.importorskip("highway_env")

import bevkit  # noqa: E402
from bevkit.backends import make_backend  # noqa: E402
from bevkit.backends.base import RouteSpec  # noqa: E402
from bevkit.backends.highway import backend as highway_backend  # noqa: E402
from bevkit.stages.collect import CollectConfig, attempt_seed, collect  # noqa: E402
from bevkit.episode import run_episode  # noqa: E402
from bevkit.metrics.driving import DrivingScorer  # noqa: E402
from bevkit.records import to_ego_frame, wrap_angle  # noqa: E402

SCENARIOS = ["highway", "merge", "roundabout", "intersection"]
ROUTE_LENGTH = 150.0  # [m] (highway; the others end at the scenario's destination)
DENSITY = 8.0  # [vehicles / km of lane], CollectConfig's default
FRAME_COLUMNS = set(json.loads((Path(bevkit.__file__).parent / "schemas" / "frames.json").read_text())["columns"])


@pytest.fixture(scope="module")
def backend():
    be = make_backend("highway", step_length=0.1, radius=50.0, density=DENSITY)
    yield be
    be.shutdown()


@pytest.fixture(scope="module")
def episodes(backend):
    """One expert episode per scenario (route seed 11, traffic seed 1), shared below."""
    out = {}
    for town in SCENARIOS:
        spec = backend.plan_route(town, f"{town}-r0", ROUTE_LENGTH, seed=11)
        out[town] = (spec, run_episode(backend, spec, seed=1))
    return out


def test_scenarios_are_the_towns():
    be = make_backend("highway")
    assert be.towns() == SCENARIOS
    for town in SCENARIOS:
        be.check_town(town)
    with pytest.raises(ValueError, match="highway, merge, roundabout, intersection"):
        be.check_town("grid")
    with pytest.raises(ValueError, match="step_length"):
        make_backend("highway", step_length=1.0)
    assert make_backend("highway", step_length=1 / 15).dt == pytest.approx(1 / 15)


@pytest.mark.parametrize("town", SCENARIOS)
def test_plan_route_is_reproducible_and_on_the_map(backend, town):
    a = backend.plan_route(town, "r", ROUTE_LENGTH, seed=5)
    assert backend.plan_route(town, "r", ROUTE_LENGTH, seed=5) == a
    lanes = {lane.id: lane for lane in backend.map_geometry(town).lanes}
    assert all(e in lanes for e in a.edges), (a.edges, sorted(lanes))
    assert all(lane.width > 0 and len(lane.shape) >= 2 for lane in lanes.values())
    if town == "highway":
        assert a.length == pytest.approx(ROUTE_LENGTH) and len(a.edges) == 1
    else:
        assert len(a.edges) >= 3 and a.length > 50
    if town in ("roundabout", "intersection"):
        assert any(lanes[e].in_junction for e in a.edges)
        assert not lanes[a.edges[0]].in_junction


@pytest.mark.parametrize("town", SCENARIOS)
def test_episode_frames_actors_waypoints(episodes, town):
    spec, ep = episodes[town]
    assert ep.result.termination == "completed", ep.result
    assert ep.result.driving_score == pytest.approx(100.0)
    frames = ep.frames.to_pydict()
    assert set(ep.frames.column_names) == FRAME_COLUMNS
    n = ep.frames.num_rows
    assert n >= 8
    for name, values in frames.items():
        assert len(values) == n and all(v is not None for v in values), name
        if isinstance(values[0], float):
            assert np.isfinite(values).all(), name
    assert not any(frames["light_hazard"])
    assert np.all(np.diff(frames["time"]) == pytest.approx(0.5))

    # actors: ego-frame columns are the world pose seen from the recorded ego
    a = ep.actors.to_pydict()
    assert len(a["frame"]) > 0
    assert set(a["cls"]) <= {"car", "truck"}
    ego = np.array([[frames["ego_x"][f], frames["ego_y"][f], frames["ego_yaw"][f]] for f in a["frame"]])
    xy = np.column_stack([a["x"], a["y"]])
    local = np.array([to_ego_frame(p, *e) for p, e in zip(xy, ego)])
    np.testing.assert_allclose(local[:, 0], a["ego_x"], atol=1e-6)
    np.testing.assert_allclose(local[:, 1], a["ego_y"], atol=1e-6)
    np.testing.assert_allclose(wrap_angle(np.array(a["yaw"]) - ego[:, 2]), a["ego_yaw"], atol=1e-6)
    assert np.all(np.hypot(local[:, 0], local[:, 1]) < 50.0)

    # waypoints lie ahead of a moving ego, each further away than the one before
    moving = [i for i in range(n) if frames["ego_speed"][i] > 2.0 and frames["waypoints_valid"][i] == 4]
    assert len(moving) >= 5
    for i in moving:
        wp = np.array([[frames[f"wp{k}_x"][i], frames[f"wp{k}_y"][i]] for k in range(1, 5)])
        assert wp[0, 0] > 0 and np.all(np.diff(np.linalg.norm(wp, axis=1)) > 0), (i, wp)

    # the dense route starts where the ego started (frame 0 is one step later) and is
    # spaced about 1 m
    route = ep.route.to_pydict()
    pts = np.column_stack([route["x"], route["y"]])
    first_step = frames["ego_speed"][0] * 0.1
    assert np.hypot(*(pts[0] - (frames["ego_x"][0], frames["ego_y"][0]))) < first_step + 0.5
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert step.max() < 1.1 and step[:-1].min() > 0.9
    assert route["s"][-1] == pytest.approx(spec.length, abs=15.0)


@pytest.mark.parametrize("town", SCENARIOS)
def test_state_is_the_env_state_in_bevkit_coordinates(backend, town):
    spec = backend.plan_route(town, "r", ROUTE_LENGTH, seed=2)
    route = backend.start(spec, seed=3)
    for _ in range(5):
        st = backend.step()
    env_ego = backend._ego
    assert (st.ego.x, st.ego.y) == pytest.approx((env_ego.position[0], -env_ego.position[1]))
    assert st.ego.yaw == pytest.approx(float(wrap_angle(-env_ego.heading)))
    by_id = {v: k for k, v in backend._ids.items()}
    for i, aid in enumerate(st.actor_ids):
        v = by_id[aid]
        assert st.actors[i, :3] == pytest.approx([v.position[0], -v.position[1], wrap_angle(-v.heading)])
    # the ego heads along its route (y flipped consistently for lanes and vehicles)
    d = route.points[3] - route.points[0]
    assert abs(wrap_angle(st.ego.yaw - math.atan2(d[1], d[0]))) < 0.2
    if town == "highway":  # lane 0 is the leftmost of 4 lanes 4 m wide
        k = int(spec.edges[0].split(":")[2])
        assert route.left[0] == pytest.approx(2 + 4 * k) and route.right[0] == pytest.approx(2 + 4 * (3 - k))
    if town == "roundabout":  # enters from the south heading north, circles counter-clockwise
        assert route.points[0, 1] < -40 and abs(route.points[0, 0]) < 5
        assert route.points[-1, 1] > 30
    backend.close()


def test_same_seed_same_episode_whatever_ran_before(backend, episodes):
    """intersection-v0 overwrites IDMVehicle class constants; the backend restores them."""
    spec, first = episodes["highway"]
    run_episode(backend, episodes["intersection"][0], seed=4)
    again = run_episode(backend, spec, seed=1)
    assert again.frames.equals(first.frames) and again.actors.equals(first.actors)


def test_external_control_follows_the_route(backend):
    """drive_waypoints -> bevkit's vehicle model -> the env; steer left is left."""
    be = make_backend("highway", density=0.0)
    spec = be.plan_route("roundabout", "r", ROUTE_LENGTH, seed=1)
    route = be.start(spec, seed=1, expert=False)
    scorer = DrivingScorer(route)
    st = be._state
    for _ in range(120):
        ahead = route.point_at(scorer.progress + 2.0 + 3.0 * np.arange(1, 5))  # about 6 m/s
        st = be.drive_waypoints(to_ego_frame(ahead, st.ego.x, st.ego.y, st.ego.yaw), st.ego.speed)
        scorer.update(st)
    r = scorer.result()
    assert r.termination == "running" and r.outside_route_distance == 0.0
    assert scorer.progress > 40.0 and st.ego.speed > 3.0
    assert not r.infractions
    be.shutdown()


# two scenarios, one of each kind of route end (a length on the highway, the scenario's
# destination at the intersection): the collection loop is shared, and every scenario's
# episodes are checked by test_episode_frames_actors_waypoints
@pytest.mark.parametrize("town", ["highway", "intersection"])
def test_collect_discards_sabotaged_attempt_and_keeps_retry(tmp_path, town, sabotage):
    cfg = CollectConfig(backend="highway", towns=(town,), routes=1, route_length=ROUTE_LENGTH, max_attempts=3)
    sabotage(1)
    summary = collect(tmp_path, cfg, progress=False)
    assert not summary.errors
    assert (summary.counts["kept"], summary.counts["retried"], summary.counts["failed"]) == (1, 1, 0)
    attempts = pq.read_table(tmp_path / "attempts.parquet").to_pylist()
    assert [a["status"] for a in attempts] == ["discarded", "kept"]
    assert attempts[0]["driving_score"] < 50 and attempts[1]["driving_score"] >= 50
    ep = tmp_path / "episodes" / attempts[1]["episode_id"]
    assert pq.read_table(ep / "frames.parquet").num_rows == attempts[1]["frames"] > 0
    assert (tmp_path / "maps" / f"{town}.lanes.parquet").exists()


def _first_crash(backend, town: str, tries: int = 40):
    """A collect base seed whose first attempt on route 0 is an expert crash."""
    rid = f"{town}-r000"
    for base in range(tries):
        seed = attempt_seed(base, rid, 0, 0)  # plan_route and attempt 0 both use it
        spec = backend.plan_route(town, rid, ROUTE_LENGTH, seed=seed)
        ep = run_episode(backend, spec, seed)
        if ep.result.counts()["collision_vehicle"]:
            return base, spec, ep
    pytest.fail(f"no expert crash in {tries} {town} seeds")


def test_expert_crash_scores_low_and_is_retried(backend, tmp_path, monkeypatch):
    # the IDM expert without the speed planner still crashes in a share of roundabout
    # episodes; what is tested here is how a crash is scored and retried
    monkeypatch.setattr(highway_backend, "PLANNED", ())
    base, spec, ep = _first_crash(backend, "roundabout")
    assert isinstance(spec, RouteSpec)
    assert ep.result.driving_score < 50
    assert ep.result.route_completion < 100
    cfg = CollectConfig(backend="highway", towns=("roundabout",), routes=1, route_length=ROUTE_LENGTH,
                        seed=base, max_attempts=5)
    summary = collect(tmp_path, cfg, progress=False)
    attempts = pq.read_table(tmp_path / "attempts.parquet").to_pylist()
    assert attempts[0]["status"] == "discarded" and "collision_vehicle" in attempts[0]["infractions"]
    assert attempts[0]["driving_score"] == pytest.approx(ep.result.driving_score)
    assert attempts[-1]["status"] == "kept" and len(attempts) >= 2
    assert (summary.counts["kept"], summary.counts["retried"]) == (1, 1)


class _UpstreamContacts:
    """Stand-in for ContactTracker that leaves upstream's collision handling alone."""

    def __init__(self, ego):
        ego.solid = True

    def update(self, others, boxes_env):
        pass


def _crashes(backend, seeds):
    """(seeds where the env marked the ego crashed, seeds where the metrics saw a collision)."""
    spec = backend.plan_route("roundabout", "r", ROUTE_LENGTH, seed=0)
    crashed, seen = set(), set()
    for seed in seeds:
        scorer = DrivingScorer(backend.start(spec, seed))
        while (st := backend.step()) is not None and not scorer.done:
            scorer.update(st)
            if backend._ego.crashed:
                crashed.add(seed)
        if scorer.result().counts()["collision_vehicle"]:
            seen.add(seed)
    backend.close()
    return crashed, seen


def test_every_expert_crash_is_a_box_overlap(backend, monkeypatch):
    """Upstream pushes a pair apart the step before they would overlap, so a box-overlap
    check misses such crashes; the backend lets the ego's contacts overlap first."""
    # out of seeds 0-11 the IDM expert without the speed planner crashes in 0, 3 and 8, and
    # upstream hides 3's crash: three of them keep the test short and still catch either
    # regression
    monkeypatch.setattr(highway_backend, "PLANNED", ())
    seeds = (1, 3, 8)
    crashed, seen = _crashes(backend, seeds)
    assert crashed and crashed == seen
    monkeypatch.setattr("bevkit.backends.highway.backend.ContactTracker", _UpstreamContacts)
    crashed_up, seen_up = _crashes(backend, seeds)
    assert crashed_up - seen_up, "upstream contact handling no longer hides crashes: simplify"
