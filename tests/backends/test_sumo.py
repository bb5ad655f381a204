"""Backend contract, checked against the real simulator (no mocks).

The checks are written against bevkit.backends.base.Backend, parametrised over
`BACKEND_NAMES`; what is simulator-specific (town names, density units, how to build a
town file, where the simulator itself says a vehicle is) lives in `SPECS`, so another
backend only needs an entry there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from bevkit.backends import make_backend
from bevkit.control import Control
from bevkit.metrics.driving import DrivingScorer
from bevkit.records import ACTOR_CLASSES, SimState, to_ego_frame


# ---- per-backend knowledge ------------------------------------------------------------

def _sumo_town_file(town: str, directory: Path) -> Path:
    from bevkit.backends.sumo.towns import build_town, parse_town

    return build_town(parse_town(town), directory)


def _sumo_native_front(backend, vehicle_id: str) -> tuple[float, float]:
    """SUMO's own position of a vehicle: the middle of its front bumper."""
    import libsumo

    x, y = libsumo.vehicle.getPosition(vehicle_id)
    return float(x), float(y)


def _highway_native_front(backend, vehicle_id: str) -> tuple[float, float]:
    """highway-env's own position of a vehicle is its box centre (screen frame, y down):
    its front bumper is half a length ahead along its heading, then mirrored into bevkit's y-up frame."""
    ids = {v: k for k, v in backend._ids.items()}
    v = backend._ego if vehicle_id == "ego" else ids[vehicle_id]
    x = float(v.position[0] + v.LENGTH / 2 * math.cos(v.heading))
    y = float(v.position[1] + v.LENGTH / 2 * math.sin(v.heading))
    return x, -y


@dataclass(frozen=True)
class Spec:
    town: str  # a valid town
    other_town: str  # another valid town, expected to differ from `town`
    bad_town: str  # not a valid town name
    dense: float  # a traffic density that fills the town (backend units)
    ego_id: str  # the simulator's id of the ego vehicle
    town_file: Callable[[str, Path], Path] | None  # build `town` into a folder, return its file (None: built in code)
    native_front: Callable[[object, str], tuple[float, float]]  # simulator's front-bumper position
    lights: bool = True  # the towns have traffic lights (stop lines in the map and the observation)
    mixed: bool = True  # the background traffic mixes cars with trucks, buses, two-wheelers
    length_town: str | None = None  # a town whose routes are about the length asked (None: `town`)


SPECS: dict[str, Spec] = {
    "sumo": Spec(town="grid", other_town="grid@3", bad_town="nowhere@x", dense=30.0, ego_id="ego",
                 town_file=_sumo_town_file, native_front=_sumo_native_front,),
    # the intersection: the scenario that takes a density and has crossing traffic; routes the
    # length asked only on the highway (the others end at the scenario's exit); cars only
    "highway": Spec(town="intersection", other_town="roundabout", bad_town="nowhere", dense=30.0, ego_id="ego",
                    town_file=None, native_front=_highway_native_front, lights=False, mixed=False,
                    length_town="highway"),
}
BACKEND_NAMES = list(SPECS)
ROUTE_LENGTH = 150.0  # [m]
STEP = 0.1  # [s]


@pytest.fixture(params=BACKEND_NAMES)
def backend_name(request) -> str:
    return request.param


@pytest.fixture
def spec(backend_name) -> Spec:
    return SPECS[backend_name]


@pytest.fixture
def make(backend_name):
    """Backend factory; every backend made is closed after the test."""
    made = []

    def _make(**options):
        options = dict(dict(step_length=STEP, radius=50.0, density=8.0), **options)
        b = make_backend(backend_name, **options)
        made.append(b)
        return b

    yield _make
    for b in made:
        b.close()


# ---- towns ------------------------------------------------------------------------------

def test_town_files_are_byte_identical(spec, tmp_path):
    if spec.town_file is None:
        pytest.skip("the backend builds its towns in code, from no file")
    a = spec.town_file(spec.town, tmp_path / "a").read_bytes()
    b = spec.town_file(spec.town, tmp_path / "b").read_bytes()
    assert a == b


def test_towns_are_distinct(spec, tmp_path):
    if spec.town_file is None:
        pytest.skip("the backend builds its towns in code, from no file")
    a = spec.town_file(spec.town, tmp_path / "a").read_bytes()
    other = spec.town_file(spec.other_town, tmp_path / "a").read_bytes()
    assert len(a) > 1000 and other != a


def test_map_geometry_is_reproducible(spec, make):
    b = make()
    g1, g2 = b.map_geometry(spec.town), make().map_geometry(spec.town)
    assert len(g1.lanes) > 10 and (len(g1.stop_lines) > 0) == spec.lights
    assert [l.id for l in g1.lanes] == [l.id for l in g2.lanes]
    assert all(np.array_equal(p.shape, q.shape) for p, q in zip(g1.lanes, g2.lanes))
    other = b.map_geometry(spec.other_town)
    assert ([l.id for l in other.lanes], [l.shape.tolist() for l in other.lanes]) != \
        ([l.id for l in g1.lanes], [l.shape.tolist() for l in g1.lanes])


def test_unknown_town_is_a_value_error(spec, make):
    b = make()
    b.check_town(spec.town)  # valid: no error
    b.check_town(spec.other_town)
    for bad in (spec.bad_town, "", "no such town"):
        with pytest.raises(ValueError):
            b.check_town(bad)
    with pytest.raises(ValueError):
        b.plan_route(spec.bad_town, "r", ROUTE_LENGTH, seed=0)


# ---- routes -----------------------------------------------------------------------------

def test_plan_route_is_deterministic_and_about_the_length_asked(spec, make):
    b = make()
    r1 = b.plan_route(spec.town, "r0", ROUTE_LENGTH, seed=1)
    assert make().plan_route(spec.town, "r0", ROUTE_LENGTH, seed=1) == r1  # another backend object too
    others = {b.plan_route(spec.town, "r0", ROUTE_LENGTH, seed=s).edges for s in range(2, 6)}
    assert others - {r1.edges}, "other seeds should give other routes"
    assert r1.town == spec.town and r1.route_id == "r0" and len(r1.edges) >= 2
    for length in (300.0, 400.0):
        for s in range(6):
            r = b.plan_route(spec.length_town or spec.town, "r", length, seed=s)
            assert abs(r.length - length) <= 0.5 * length, (length, s, r.length)


def test_plan_route_length_is_unbiased(spec, make):
    b = make()
    for length in (300.0, 400.0):
        got = [b.plan_route(spec.length_town or spec.town, "r", length, seed=s).length for s in range(10)]
        assert abs(np.median(got) - length) <= 0.1 * length, (length, got)


# ---- episodes ---------------------------------------------------------------------------

def test_traffic_lights_switch(spec, make):
    if not spec.lights:
        pytest.skip("no traffic lights in this backend's towns")
    b = make(density=0.0)
    route = b.start(b.plan_route(spec.town, "r0", 300.0, seed=1), seed=5)
    assert route.length > 100
    seen: dict[str, set[str]] = {}
    for _ in range(int(60 / STEP)):
        st = b.step()
        if st is None:
            break
        for line in b.observe().stop_lines:
            assert line.state in ("r", "y", "g", "s")
            seen.setdefault(line.id, set()).add(line.state)
    b.close()
    assert seen, "no traffic-light stop line came within the radius"
    assert any(len(states) > 1 for states in seen.values()), seen


def test_background_traffic_is_mixed(spec, make):
    if not spec.mixed:
        pytest.skip("this backend's traffic is cars (and trucks by length) only")
    b = make(density=spec.dense)
    b.start(b.plan_route(spec.town, "r0", 300.0, seed=1), seed=5)
    classes: set[str] = set()
    for _ in range(int(30 / STEP)):
        st = b.step()
        if st is None:
            break
        classes |= {ACTOR_CLASSES[c] for c in st.actor_classes.tolist()}
    b.close()
    assert "car" in classes, classes
    assert len(classes & {"truck", "bus", "motorcycle", "bicycle"}) >= 2, classes


def _check_frame(st: SimState) -> None:
    n = len(st.actor_ids)
    assert st.actors.shape == (n, 6) and st.actors.dtype.kind == "f"
    assert st.actor_classes.shape == (n,)
    assert np.all((st.actor_classes >= 0) & (st.actor_classes < len(ACTOR_CLASSES)))
    assert len(set(st.actor_ids)) == n
    assert np.all(np.isfinite(st.actors))
    assert np.all(st.actors[:, 3] > 0) and np.all(st.actors[:, 4] > 0)  # length, width
    assert np.all(np.abs(st.actors[:, 2]) <= math.pi + 1e-6) or n == 0
    assert np.all(st.actors[:, 5] >= 0)
    e = st.ego
    assert all(math.isfinite(v) for v in (e.x, e.y, e.yaw, e.speed))
    assert e.length > e.width > 0 and e.speed >= 0


def test_frame_contract_and_box_centres(spec, make):
    b = make(density=spec.dense, radius=50.0)
    route = b.start(b.plan_route(spec.town, "r0", ROUTE_LENGTH, seed=1), seed=5)
    scorer = DrivingScorer(route)  # ends the route where a backend drives on past its end (highway-env)
    t_prev = None
    checked_actors = 0
    moved = False
    off_route: list[float] = []
    for i in range(300):
        st = b.step()
        if st is None:  # arrived
            break
        scorer.update(st)
        if scorer.done:
            break
        _check_frame(st)
        if t_prev is not None:
            assert st.time == pytest.approx(t_prev + STEP, abs=1e-6)
        t_prev = st.time
        e = st.ego
        # The pose is the box centre: the simulator's front bumper is half a length ahead.
        fx, fy = spec.native_front(b, spec.ego_id)
        assert math.hypot(fx - e.x, fy - e.y) == pytest.approx(e.length / 2, abs=1e-3)
        assert (fx, fy) == pytest.approx((e.x + e.length / 2 * math.cos(e.yaw),
                                          e.y + e.length / 2 * math.sin(e.yaw)), abs=1e-3)
        moved |= e.speed > 1.0
        off_route.append(float(np.min(np.hypot(route.points[:, 0] - e.x, route.points[:, 1] - e.y))))
        if i % 20 == 0:
            for vid, row in zip(st.actor_ids[:5], st.actors[:5]):
                ax, ay = spec.native_front(b, vid)
                assert (ax, ay) == pytest.approx((row[0] + row[3] / 2 * math.cos(row[2]),
                                                  row[1] + row[3] / 2 * math.sin(row[2])), abs=1e-3)
                assert math.hypot(row[0] - e.x, row[1] - e.y) <= 50.0 + row[3]  # within the radius
                checked_actors += 1
    b.close()
    assert i > 50 and moved, "the expert never drove"
    assert checked_actors > 0, "no actor near the ego in 30 s of dense traffic"
    assert max(off_route) < 6.0, "the expert's box centre left the route lanes"


def test_observation_contract(spec, make):
    b = make(density=0.0)
    b.start(b.plan_route(spec.town, "r0", 300.0, seed=1), seed=5)
    n_lines = 0
    for _ in range(300):
        if b.step() is None:
            break
        obs = b.observe()
        assert isinstance(obs.light_hazard, (bool, np.bool_))
        assert len({line.id for line in obs.stop_lines}) == len(obs.stop_lines)
        n_lines += len(obs.stop_lines)
        for line in obs.stop_lines:
            assert all(math.isfinite(v) for v in (line.x1, line.y1, line.x2, line.y2))
            assert math.hypot(line.x2 - line.x1, line.y2 - line.y1) > 1.0
    b.close()
    assert (n_lines > 0) == spec.lights


# ---- closed-loop entry point ------------------------------------------------------------

def _route_waypoints(route, progress: float, ego) -> np.ndarray:
    ahead = route.point_at(progress + 4.0 * np.arange(1, 5))  # 4 m per 0.5 s: 8 m/s
    return to_ego_frame(ahead, ego.x, ego.y, ego.yaw)


def test_drive_waypoints_moves_the_ego_along_the_route(spec, make):
    b = make(density=0.0)
    route = b.start(b.plan_route(spec.town, "r0", ROUTE_LENGTH, seed=1), seed=5, expert=False)
    scorer = DrivingScorer(route)
    st = b.step(Control(steer=0.0, throttle=0.0, brake=1.0))
    assert st is not None
    start = (st.ego.x, st.ego.y)
    max_speed = 0.0
    for _ in range(int(60 / STEP)):
        st = b.drive_waypoints(_route_waypoints(route, scorer.progress, st.ego), st.ego.speed)
        assert st is not None, "the externally driven ego vanished"
        scorer.update(st)
        max_speed = max(max_speed, st.ego.speed)
        if scorer.done:
            break
    b.close()
    r = scorer.result()
    assert r.route_completion > 50.0, r
    assert r.termination in ("completed", "running"), r
    assert math.hypot(st.ego.x - start[0], st.ego.y - start[1]) > 0.4 * route.length
    assert 3.0 < max_speed < 12.0  # it followed the 8 m/s waypoints, roughly


def test_braking_waypoints_keep_the_ego_stopped(spec, make):
    b = make(density=0.0)
    route = b.start(b.plan_route(spec.town, "r0", ROUTE_LENGTH, seed=1), seed=5, expert=False)
    st = b.step(Control(steer=0.0, throttle=0.0, brake=1.0))
    for _ in range(int(5 / STEP)):  # an ego that starts moving (highway-env's do) stops first
        if st.ego.speed < 0.1:
            break
        st = b.step(Control(steer=0.0, throttle=0.0, brake=1.0))
    x0, y0 = st.ego.x, st.ego.y
    scorer = DrivingScorer(route)
    for _ in range(int(20 / STEP)):
        st = b.drive_waypoints(np.zeros((4, 2)), st.ego.speed)
        assert st is not None
        scorer.update(st)
        assert st.ego.speed < 0.1
    b.close()
    assert math.hypot(st.ego.x - x0, st.ego.y - y0) < 0.5
    assert scorer.result().route_completion < 5.0



# ---- SUMO only ------------------------------------------------------------------------
def test_sumo_route_lanes_need_the_fewest_lane_changes():
    """The route polyline follows `route_connections`: fewer lane changes than taking each
    edge's rightmost connection, and never more (the expert only changes lane where the
    polyline does, so every change in it is one the expert must make)."""
    from bevkit.backends.sumo.network import read_net
    from bevkit.backends.sumo.routes import route_connections

    def changes(conns) -> int:
        return sum(abs(p.getToLane().getIndex() - c.getFromLane().getIndex()) for p, c in zip(conns, conns[1:]))

    b = make_backend("sumo", step_length=STEP, radius=50.0, density=8.0)
    net = read_net(b._net_path("spider"))
    ours = rightmost = 0
    for seed in range(6):
        edges = [net.getEdge(e) for e in b.plan_route("spider", "r", 400.0, seed=seed).edges]
        conns = route_connections(edges)
        assert [(c.getFrom(), c.getTo()) for c in conns] == list(zip(edges, edges[1:]))
        right = [min(a.getOutgoing()[z], key=lambda c: (c.getFromLane().getIndex(), c.getToLane().getIndex()))
                 for a, z in zip(edges, edges[1:])]
        assert changes(conns) <= changes(right)
        ours, rightmost = ours + changes(conns), rightmost + changes(right)
    assert ours < rightmost


def test_an_ego_gone_in_its_placing_step_in_the_fork_gives_no_waypoints():
    """The fork's ego can vanish in the step that places it (it arrives, or SUMO removes it):
    that look-ahead has no waypoints to give, not a TraCIException for the missing vehicle
    (it once failed a DAgger episode)."""
    from types import SimpleNamespace

    from bevkit.backends.sumo.backend import SumoBackend

    class Gone(Exception):
        pass

    steps = []

    class Vehicle:  # the fork connection's vehicle domain, with the ego gone after a step
        def getIDList(self):
            return [] if steps else ["ego"]

        def __getattr__(self, name):
            def call(*args, **kwargs):
                if steps:
                    raise Gone(f"Vehicle 'ego' is not known ({name})")
            return call

    conn = SimpleNamespace(vehicle=Vehicle(), simulationStep=lambda: steps.append(1))
    backend = object.__new__(SumoBackend)  # only what placing the fork's ego reads
    backend._state = SimpleNamespace(ego=SimpleNamespace(speed=5.0))
    backend._fork = SimpleNamespace(error=Gone)
    assert backend._place_in_fork(conn, "e0", 0, 10.0, 2.0, 0.0) == 1
