"""One expert episode: drive, score every step, record frames at 2 fps.

Backend-agnostic: the same loop serves SUMO and highway-env.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from bevkit.backends.base import Backend, Observation, RouteSpec
from bevkit.control import Control, VehicleConfig
from bevkit.metrics.driving import DrivingResult, DrivingScorer, MetricsConfig
from bevkit.records import ACTOR_CLASSES, Route, SimState, to_ego_frame, wrap_angle

N_WAYPOINTS = 4  # W future waypoints, one frame (0.5 s) apart
ROUTE_SEGMENT = 10.0  # [m] PlanT route segment length
TARGET_SPACING = 25.0  # [m] spacing of the sparse route target points
TARGET_MIN_AHEAD = 7.5  # [m] a target point closer than this is considered reached


@dataclass
class EpisodeData:
    frames: pa.Table
    actors: pa.Table
    lights: pa.Table
    route: pa.Table
    result: DrivingResult
    steps: int


@dataclass
class _Buffers:
    frames: list[dict] = field(default_factory=list)
    actors: list[pa.Table] = field(default_factory=list)
    lights: list[dict] = field(default_factory=list)


def route_segments(route: Route, progress: float, ego: tuple[float, float, float]) -> np.ndarray:
    """The two PlanT route vectors ahead of `progress`: (2, 6) x, y, yaw, id, width, length
    in the ego frame. A segment past the route end has length 0 at the end point."""
    out = np.zeros((2, 6))
    for k in range(2):
        a = min(progress + k * ROUTE_SEGMENT, route.length)
        b = min(a + ROUTE_SEGMENT, route.length)
        pa_, pb = route.point_at(a), route.point_at(b)
        centre = to_ego_frame((pa_ + pb) / 2, *ego)
        d = pb - pa_
        yaw = math.atan2(d[1], d[0]) if np.hypot(*d) > 1e-6 else ego[2]
        i = min(np.searchsorted(route.s, (a + b) / 2), len(route.s) - 1)
        out[k] = (centre[0], centre[1], wrap_angle(yaw - ego[2]), k, route.left[i] + route.right[i], b - a)
    return out


def target_point(route: Route, progress: float, ego: tuple[float, float, float]) -> np.ndarray:
    """The next sparse route point at least TARGET_MIN_AHEAD metres ahead, ego frame."""
    s_targets = np.append(np.arange(TARGET_SPACING, route.length, TARGET_SPACING), route.length)
    ahead = s_targets[s_targets >= progress + TARGET_MIN_AHEAD]
    s = ahead[0] if len(ahead) else route.length
    return to_ego_frame(route.point_at(s), *ego)


class Recorder:
    """Collects frame rows; the future waypoints are filled in when the episode ends."""

    def __init__(self, route: Route, dt: float, vehicle: VehicleConfig | None = None):
        self.route, self.dt = route, dt
        self.vehicle = vehicle or VehicleConfig()
        self.buf = _Buffers()

    def record(self, state: SimState, prev: SimState | None, obs: Observation, progress: float) -> None:
        ego = state.ego
        pose = (ego.x, ego.y, ego.yaw)
        f = len(self.buf.frames)
        row = dict(frame=f, time=state.time, ego_x=ego.x, ego_y=ego.y, ego_yaw=ego.yaw,
                   ego_speed=ego.speed, ego_length=ego.length, ego_width=ego.width,
                   progress=progress, light_hazard=bool(obs.light_hazard))
        tx, ty = target_point(self.route, progress, pose)
        row.update(target_x=tx, target_y=ty)
        for k, seg in enumerate(route_segments(self.route, progress, pose), start=1):
            for name, v in zip(("x", "y", "yaw", "id", "width", "length"), seg):
                row[f"route{k}_{name}"] = float(v)
        row.update(self._control(state, prev))
        self.buf.frames.append(row)
        if len(state.actor_ids):
            a = state.actors
            local = to_ego_frame(a[:, :2], *pose)
            self.buf.actors.append(pa.table({
                "frame": pa.array(np.full(len(a), f, dtype=np.int32)),
                "actor_id": pa.array(state.actor_ids, pa.string()),
                "cls": pa.array(np.asarray(ACTOR_CLASSES)[state.actor_classes], pa.string()),
                "x": a[:, 0], "y": a[:, 1], "yaw": a[:, 2], "length": a[:, 3], "width": a[:, 4],
                "speed": a[:, 5], "ego_x": local[:, 0], "ego_y": local[:, 1],
                "ego_yaw": wrap_angle(a[:, 2] - ego.yaw)}))
        for s in obs.stop_lines:
            self.buf.lights.append(dict(frame=f, id=s.id, x1=s.x1, y1=s.y1, x2=s.x2, y2=s.y2, state=s.state))

    def _control(self, state: SimState, prev: SimState | None) -> dict:
        """The expert's control, read back from its motion through the vehicle model."""
        if prev is None:
            return dict(accel=0.0, steer=0.0, throttle=0.0, brake=0.0)
        accel = (state.ego.speed - prev.ego.speed) / self.dt
        yaw_rate = wrap_angle(state.ego.yaw - prev.ego.yaw) / self.dt
        v = max(state.ego.speed, 0.5)
        steer = math.atan(self.vehicle.wheelbase * yaw_rate / v) / self.vehicle.max_steer
        return dict(accel=accel, steer=float(np.clip(steer, -1, 1)),
                    throttle=float(np.clip(accel / self.vehicle.max_accel, 0, 1)),
                    brake=float(np.clip(-accel / self.vehicle.max_decel, 0, 1)))

    def finish(self) -> tuple[pa.Table, pa.Table, pa.Table]:
        frames = self.buf.frames
        xy = np.array([[r["ego_x"], r["ego_y"]] for r in frames]).reshape(-1, 2)
        n = len(frames)
        for i, r in enumerate(frames):
            idx = np.minimum(np.arange(i + 1, i + 1 + N_WAYPOINTS), n - 1)  # past the end: hold
            wp = to_ego_frame(xy[idx], r["ego_x"], r["ego_y"], r["ego_yaw"])
            r["waypoints_valid"] = int(min(N_WAYPOINTS, n - 1 - i))
            for k in range(N_WAYPOINTS):
                r[f"wp{k + 1}_x"], r[f"wp{k + 1}_y"] = float(wp[k, 0]), float(wp[k, 1])
        frames_t = pa.Table.from_pylist(frames)
        actors_t = pa.concat_tables(self.buf.actors) if self.buf.actors else pa.table(
            {"frame": pa.array([], pa.int32()), "actor_id": pa.array([], pa.string())})
        lights_t = pa.Table.from_pylist(self.buf.lights) if self.buf.lights else pa.table(
            {"frame": pa.array([], pa.int64()), "id": pa.array([], pa.string())})
        return frames_t, actors_t, lights_t


def route_table(route: Route) -> pa.Table:
    return pa.table({"x": route.points[:, 0], "y": route.points[:, 1], "s": route.s,
                     "left": route.left, "right": route.right, "in_junction": route.in_junction})


def run_episode(backend: Backend, spec: RouteSpec, seed: int, fps: float = 2.0,
                metrics: MetricsConfig | None = None, sabotage: bool = False) -> EpisodeData:
    """Run the expert on `spec` with traffic `seed` until the route ends, fails or times out.

    `sabotage` makes the ego stand still under external control (full brake) instead:
    a deliberately bad attempt, used to exercise seed-repeat filtering.
    """
    route = backend.start(spec, seed, expert=not sabotage)
    scorer = DrivingScorer(route, metrics or MetricsConfig())
    every = max(int(round(1.0 / (fps * backend.dt))), 1)
    rec = Recorder(route, backend.dt)
    prev: SimState | None = None
    brake = Control(steer=0.0, throttle=0.0, brake=1.0)
    step = 0
    try:
        while True:
            state = backend.step(brake if sabotage else None)
            if state is None:  # the simulator removed the ego (arrived, or teleported away)
                break
            scorer.update(state)
            if step % every == 0:
                rec.record(state, prev, backend.observe(), scorer.progress)
            prev = state
            step += 1
            if scorer.done:
                break
    finally:
        backend.close()
    result = scorer.finish("ended")
    frames, actors, lights = rec.finish()
    return EpisodeData(frames, actors, lights, route_table(route), result, step)
