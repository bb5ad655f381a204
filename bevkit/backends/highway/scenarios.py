"""The four highway-env scenarios bevkit drives, and their road geometry in bevkit's frame.

highway-env draws its world on a screen: x right, y DOWN, headings clockwise-positive as
seen on that screen (which is the picture the designers mean: lane index grows to the
driver's right, roundabouts run counter-clockwise). bevkit is y-up with yaw
counter-clockwise, so every position crosses as (x, -y) and every heading as -heading.
A lane's positive lateral coordinate is the driver's right in both frames.
"""
from __future__ import annotations

import importlib
import math
from dataclasses import dataclass

import numpy as np

LaneIndex = tuple[str, str, int]


@dataclass(frozen=True)
class Scenario:
    name: str
    env_id: str
    destination: str | None  # the node the ego heads for (None: the env draws one per seed)
    junction_nodes: frozenset[str] = frozenset()  # lanes between two of these are junction lanes
    junction_prefixes: tuple[str, str] | None = None  # (from prefix, to prefix) of junction lanes


RING = frozenset({"se", "ex", "ee", "nx", "ne", "wx", "we", "sx"})  # roundabout circle nodes

SCENARIOS: dict[str, Scenario] = {
    # highway-v0, not highway-fast-v0: the fast variant also drops lanes, vehicles and the
    # collision checks between background vehicles; here the traffic size is set per route.
    "highway": Scenario("highway", "highway-v0", destination="1"),
    "merge": Scenario("merge", "merge-v0", destination="d"),
    "roundabout": Scenario("roundabout", "roundabout-v0", destination="nxs", junction_nodes=RING),
    # destination None: the env draws o1..o3 per seed (its own random-destination mode);
    # the planned route then pins it for every traffic seed of that route.
    "intersection": Scenario("intersection", "intersection-v0", destination=None,
                             junction_prefixes=("ir", "il")),
}

# Upstream IDM constants: intersection-v0 overwrites these class attributes of IDMVehicle
# on every reset (DISTANCE_WANTED 7, COMFORT_ACC_MAX 6, COMFORT_ACC_MIN -3) and never puts
# them back, so any later episode in the same process would inherit them. Restored before
# every reset, so an episode depends on its seed only, not on what ran before.
IDM_DEFAULTS = {"DISTANCE_WANTED": 10.0, "COMFORT_ACC_MAX": 3.0, "COMFORT_ACC_MIN": -5.0}

# Traffic density unit: vehicles per km of lane (as for SUMO). What the scenarios' own
# defaults amount to in that unit (see `traffic_config`).
HIGHWAY_LANE_SPEED = 22.5  # [m/s] mean initial speed highway-env gives background cars
INTERSECTION_APPROACH_KM = 0.4  # 4 incoming lanes x 100 m
INTERSECTION_DEFAULT = (10, 0.6)  # upstream initial_vehicle_count, spawn_probability [1/s]
INTERSECTION_DEFAULT_DENSITY = INTERSECTION_DEFAULT[0] / INTERSECTION_APPROACH_KM  # = 25


def env_class(env_id: str):
    """The env class behind a gymnasium id, without gym.make's wrappers and warnings."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the ids)

    module, cls = gym.spec(env_id).entry_point.split(":")
    return getattr(importlib.import_module(module), cls)


def traffic_config(scenario: str, density: float | None, dt: float, route_length: float,
                   lanes: int) -> dict:
    """Env config keys for `density` [vehicles per km of lane]; None keeps the scenario's own.

    - highway: cars are spawned one after another ahead of the ego, in random lanes, at a
      mean gap of (12 + v) exp(-lanes / 8) / vehicles_density metres of road; so
      vehicles_density = density * lanes * that gap, and vehicles_count covers the route
      plus 100 m. (The default, 50 cars at vehicles_density 1, is about 12 per km of lane.)
    - intersection: initial_vehicle_count = density x 0.4 km of approach lanes (the default
      10 is density 25), the spawn rate scales alike from 0.6 per second.
    - merge, roundabout: fixed traffic set by the scenario (4 and 4 cars); density unused.

    The env's own spawn in intersection-v0 runs once per env.step, which bevkit calls every
    simulation step; the per-step probability is the per-second rate times dt.
    """
    cfg: dict = {}
    if scenario == "highway" and density is not None:
        gap = (12.0 + HIGHWAY_LANE_SPEED) * math.exp(-lanes / 8.0)  # [m] at vehicles_density 1
        cfg["vehicles_density"] = max(density * lanes * gap / 1000.0, 1e-6)
        cfg["vehicles_count"] = int(math.ceil(density * lanes * (route_length + 100.0) / 1000.0))
    if scenario == "intersection":
        count, rate = INTERSECTION_DEFAULT
        if density is not None:
            count = int(round(density * INTERSECTION_APPROACH_KM))
            rate = INTERSECTION_DEFAULT[1] * density / INTERSECTION_DEFAULT_DENSITY
        cfg["initial_vehicle_count"] = count
        cfg["spawn_probability"] = min(rate * dt, 1.0)
    return cfg


# ---- lanes ------------------------------------------------------------------------------

def lane_key(index: LaneIndex) -> str:
    return f"{index[0]}:{index[1]}:{int(index[2])}"


def parse_lane_key(key: str) -> LaneIndex:
    parts = key.split(":")
    if len(parts) != 3:
        raise ValueError(f"lane {key!r} is not FROM:TO:INDEX")
    return parts[0], parts[1], int(parts[2])


def is_junction(scenario: Scenario, a: str, b: str) -> bool:
    if a in scenario.junction_nodes and b in scenario.junction_nodes:
        return True
    p = scenario.junction_prefixes
    return p is not None and a.startswith(p[0]) and b.startswith(p[1])


def _is_straight(lane) -> bool:
    from highway_env.road.lane import SineLane, StraightLane

    return isinstance(lane, StraightLane) and not isinstance(lane, SineLane)


def sample_lane(lane, s0: float, s1: float, spacing: float) -> np.ndarray:
    """Centreline points (N, 2) of `lane` from s0 to s1, env frame."""
    if _is_straight(lane):
        s = np.array([s0, s1])
    else:
        s = np.linspace(s0, s1, max(int(math.ceil((s1 - s0) / spacing)), 1) + 1)
    return np.array([lane.position(float(v), 0.0) for v in s])


def to_bevkit(xy: np.ndarray) -> np.ndarray:
    xy = np.array(xy, dtype=np.float64)
    xy[..., 1] = -xy[..., 1]
    return xy


def choose_lanes(network, roads: list[tuple[str, str]], first_id: int) -> list[LaneIndex]:
    """Lane per road along a route, picked as highway-env's `next_lane` does: the same index
    if the next road has as many lanes, else the lane nearest the end of the current one."""
    out = [(roads[0][0], roads[0][1], int(first_id))]
    for a, b in roads[1:]:
        pa, pb, pid = out[-1]
        cur = network.graph[pa][pb]
        nxt = network.graph[a][b]
        if len(cur) == len(nxt):
            out.append((a, b, pid))
            continue
        end = cur[pid].position(cur[pid].length, 0.0)
        out.append((a, b, int(min(range(len(nxt)), key=lambda i: nxt[i].distance(end)))))
    return out


def route_polyline(network, scenario: Scenario, lanes: list[LaneIndex], s_start: float,
                   s_end_last: float, spacing: float = 1.0):
    """Dense route along `lanes` from s_start on the first to s_end_last on the last.

    Returns bevkit-frame points (N, 2) about `spacing` apart, and per point the extent of
    the road's lanes to its left and right [m] and whether it is inside a junction.
    """
    fine_pts, fine_l, fine_r, fine_j = [], [], [], []
    for k, (a, b, i) in enumerate(lanes):
        lane = network.graph[a][b][i]
        s0 = s_start if k == 0 else 0.0
        s1 = s_end_last if k == len(lanes) - 1 else lane.length
        if s1 <= s0:
            continue
        s = np.linspace(s0, s1, max(int(math.ceil((s1 - s0) / (spacing / 4))), 1) + 1)
        pts = np.array([lane.position(float(v), 0.0) for v in s])
        siblings = network.graph[a][b]
        left = np.zeros(len(s))
        right = np.zeros(len(s))
        for j, p in enumerate(pts):
            for other in siblings:
                sj, lat = other.local_coordinates(p)  # lat > 0: p right of that lane's centre
                half = other.width_at(sj) / 2
                right[j] = max(right[j], half - lat)
                left[j] = max(left[j], half + lat)
        fine_pts.append(pts)
        fine_l.append(left)
        fine_r.append(right)
        fine_j.append(np.full(len(s), is_junction(scenario, a, b)))
    pts = to_bevkit(np.concatenate(fine_pts))
    left, right = np.concatenate(fine_l), np.concatenate(fine_r)
    junction = np.concatenate(fine_j).astype(float)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
    pts, left, right, junction = pts[keep], left[keep], right[keep], junction[keep]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    t = np.linspace(0.0, arc[-1], max(int(math.ceil(arc[-1] / spacing)), 1) + 1)
    out = np.stack([np.interp(t, arc, pts[:, 0]), np.interp(t, arc, pts[:, 1])], axis=1)
    return (out, np.interp(t, arc, left), np.interp(t, arc, right), np.interp(t, arc, junction) > 0.5)
