"""One expert episode: drive, score every step, record frames at 2 fps.

Backend-agnostic: the same loop serves SUMO and highway-env.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pyarrow as pa

from bevkit.backends.base import Backend, Observation, RouteSpec
from bevkit.control import Control, VehicleConfig
from bevkit.metrics.driving import DrivingResult, DrivingScorer, MetricsConfig
from bevkit.records import ACTOR_CLASSES, Route, SimState, wrap_angle

_CLASS_NAMES = np.asarray(ACTOR_CLASSES + ("static",))  # class id -1: static objects / layout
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


def route_segments(route: Route, progress: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """The two PlanT route vectors ahead of each `progress` (F,): (F, 2, 6) x, y, yaw, id,
    width, length in the ego frame of `pose` (F, 3). Past the route end a segment shrinks
    to length 0 at the end point."""
    progress = np.asarray(progress, dtype=np.float64)
    out = np.zeros((len(progress), 2, 6))
    for k in range(2):
        a = np.minimum(progress + k * ROUTE_SEGMENT, route.length)
        b = np.minimum(a + ROUTE_SEGMENT, route.length)
        pa_, pb = route.point_at(a), route.point_at(b)
        mid = (pa_ + pb) / 2
        d = pb - pa_
        yaw = np.where(np.hypot(d[:, 0], d[:, 1]) > 1e-6, np.arctan2(d[:, 1], d[:, 0]), pose[:, 2])
        i = np.minimum(np.searchsorted(route.s, (a + b) / 2), len(route.s) - 1)
        out[:, k, 0:2] = _to_ego_many(mid, pose)
        out[:, k, 2] = wrap_angle(yaw - pose[:, 2])
        out[:, k, 3] = k
        out[:, k, 4] = route.left[i] + route.right[i]
        out[:, k, 5] = b - a
    return out


def target_points(route: Route, progress: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """The next sparse route point at least TARGET_MIN_AHEAD metres ahead, (F, 2) ego frame."""
    s_targets = np.append(np.arange(TARGET_SPACING, route.length, TARGET_SPACING), route.length)
    j = np.minimum(np.searchsorted(s_targets, np.asarray(progress) + TARGET_MIN_AHEAD), len(s_targets) - 1)
    return _to_ego_many(route.point_at(s_targets[j]), pose)


def _to_ego_many(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (F, 2) each into its own ego frame pose (F, 3)."""
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    dx, dy = xy[:, 0] - pose[:, 0], xy[:, 1] - pose[:, 1]
    return np.stack([dx * c + dy * s, -dx * s + dy * c], axis=-1)


RECORDED_MAX_STEER = 0.7  # [rad] road-wheel angle that steer 1 stands for in recorded frames


class Recorder:
    """Keeps the raw per-frame state cheaply during the episode (this runs inside the
    simulation loop) and builds the tables, vectorised, when the episode ends."""

    def __init__(self, route: Route, dt: float, vehicle: VehicleConfig | None = None):
        self.route, self.dt = route, dt
        # the steer column's scale is part of the data format, not the closed-loop vehicle's
        self.vehicle = vehicle or VehicleConfig(max_steer=RECORDED_MAX_STEER)
        # per frame: time, x, y, yaw, speed, length, width, progress, hazard, prev speed, prev yaw
        self._rows: list[tuple] = []
        self._actors: list[tuple[int, list[str], np.ndarray, np.ndarray]] = []
        self._lights: list[tuple] = []

    def record(self, state: SimState, prev: SimState | None, obs: Observation, progress: float) -> None:
        e = state.ego
        p = prev.ego if prev is not None else e
        f = len(self._rows)
        self._rows.append((state.time, e.x, e.y, e.yaw, e.speed, e.length, e.width, progress,
                           bool(obs.light_hazard), p.speed, p.yaw))
        if state.actor_ids:
            self._actors.append((f, state.actor_ids, state.actor_classes, state.actors))
        for sl in obs.stop_lines:
            self._lights.append((f, sl.id, sl.x1, sl.y1, sl.x2, sl.y2, sl.state))

    def finish(self) -> tuple[pa.Table, pa.Table, pa.Table]:
        return self._frames(), self._actor_table(), self._light_table()

    def _frames(self) -> pa.Table:
        r = np.array([row[:8] + (float(row[8]),) + row[9:] for row in self._rows], dtype=np.float64).reshape(-1, 11)
        n = len(r)
        pose = r[:, 1:4]
        cols: dict[str, np.ndarray] = {
            "frame": np.arange(n, dtype=np.int32), "time": r[:, 0], "ego_x": r[:, 1], "ego_y": r[:, 2],
            "ego_yaw": r[:, 3], "ego_speed": r[:, 4], "ego_length": r[:, 5], "ego_width": r[:, 6],
            "progress": r[:, 7], "light_hazard": r[:, 8].astype(bool)}
        tp = target_points(self.route, r[:, 7], pose)
        cols["target_x"], cols["target_y"] = tp[:, 0], tp[:, 1]
        seg = route_segments(self.route, r[:, 7], pose)
        for k in range(2):
            for j, name in enumerate(("x", "y", "yaw", "id", "width", "length")):
                cols[f"route{k + 1}_{name}"] = seg[:, k, j]
        # The expert's control, read back from its motion through the vehicle model.
        accel = (r[:, 4] - r[:, 9]) / self.dt
        yaw_rate = wrap_angle(r[:, 3] - r[:, 10]) / self.dt
        steer = np.arctan(self.vehicle.wheelbase * yaw_rate / np.maximum(r[:, 4], 0.5)) / self.vehicle.max_steer
        cols.update(accel=accel, steer=np.clip(steer, -1, 1),
                    throttle=np.clip(accel / self.vehicle.max_accel, 0, 1),
                    brake=np.clip(-accel / self.vehicle.max_decel, 0, 1))
        # Future waypoints: the ego's own positions 1..W frames later; past the end, hold.
        for k in range(1, N_WAYPOINTS + 1):
            idx = np.minimum(np.arange(n) + k, n - 1)
            wp = _to_ego_many(r[idx, 1:3], pose)
            cols[f"wp{k}_x"], cols[f"wp{k}_y"] = wp[:, 0], wp[:, 1]
        cols["waypoints_valid"] = np.minimum(N_WAYPOINTS, n - 1 - np.arange(n)).astype(np.int32)
        return pa.table(cols)

    def _actor_table(self) -> pa.Table:
        if not self._actors:
            return pa.table({"frame": pa.array([], pa.int32()), "actor_id": pa.array([], pa.string())})
        counts = np.array([len(ids) for _, ids, _, _ in self._actors])
        frame = np.repeat(np.array([f for f, *_ in self._actors], dtype=np.int32), counts)
        a = np.concatenate([arr for *_, arr in self._actors])
        cls = np.concatenate([c for _, _, c, _ in self._actors])
        ids = [i for _, chunk, _, _ in self._actors for i in chunk]
        ego = np.array([row[1:4] for row in self._rows], dtype=np.float64)[frame]
        local = _to_ego_many(a[:, :2], ego)
        return pa.table({
            "frame": frame, "actor_id": pa.array(ids, pa.string()),
            "cls": pa.array(_CLASS_NAMES[np.where(cls < 0, len(ACTOR_CLASSES), cls)], pa.string()),
            "x": a[:, 0], "y": a[:, 1], "yaw": a[:, 2], "length": a[:, 3], "width": a[:, 4], "speed": a[:, 5],
            "ego_x": local[:, 0], "ego_y": local[:, 1], "ego_yaw": wrap_angle(a[:, 2] - ego[:, 2])})

    def _light_table(self) -> pa.Table:
        if not self._lights:
            return pa.table({"frame": pa.array([], pa.int32()), "id": pa.array([], pa.string())})
        cols = list(zip(*self._lights))
        return pa.table({"frame": pa.array(cols[0], pa.int32()), "id": pa.array(cols[1], pa.string()),
                         **{k: pa.array(v, pa.float64()) for k, v in zip(("x1", "y1", "x2", "y2"), cols[2:6])},
                         "state": pa.array(cols[6], pa.string())})


def route_table(route: Route) -> pa.Table:
    return pa.table({"x": route.points[:, 0], "y": route.points[:, 1], "s": route.s,
                     "left": route.left, "right": route.right, "in_junction": route.in_junction})


class Driver(Protocol):
    """A closed-loop driver plugged into `run_episode` (the evaluation agent, bevkit.agent).

    `frame` sees every recorded frame (`fps`, the policy rate) with its observation;
    `control` is asked after every simulation step for the next step's control."""

    expert: bool  # True: the backend's own expert drives (`control` returns None)

    def begin(self, backend: Backend, route: Route) -> None: ...

    def frame(self, state: SimState, obs: Observation, progress: float) -> None: ...

    def control(self, state: SimState) -> Control | None: ...


@dataclass
class EpisodeFrame:
    """A recorded frame (the policy rate), as the driver sees it."""

    state: SimState
    obs: Observation
    progress: float  # [m] along the route, as the scorer measures it


class EpisodeRun:
    """One episode advanced a recorded frame at a time: the loop behind `run_episode`, and
    what a caller that drives step by step (the Gymnasium env, bevkit.envs) runs, so both
    share every per-step line (scoring, recording, the driver's controls).

    `next_frame()` steps the simulation (the driver's control at every step) up to the next
    recorded frame and returns it, or None once the episode is over; between two calls the
    caller gives the driver that frame (`Driver.frame`). `close()` ends the simulation;
    `finish()` returns the episode's data. See `run_episode` for the arguments.
    """

    def __init__(self, backend: Backend, spec: RouteSpec, seed: int, fps: float = 2.0,
                 metrics: MetricsConfig | None = None, sabotage: bool = False, driver: Driver | None = None):
        if sabotage and driver is not None:
            raise ValueError("sabotage and driver exclude each other")
        self.backend, self.driver = backend, driver
        self.external = sabotage or (driver is not None and not driver.expert)
        self.route = backend.start(spec, seed, expert=not self.external)
        self.scorer = DrivingScorer(self.route, metrics or MetricsConfig())
        self.every = max(int(round(1.0 / (fps * backend.dt))), 1)  # simulation steps per recorded frame
        self.recorder = Recorder(self.route, backend.dt)
        self.steps = 0
        self.over = False
        self._closed = False
        self._prev: SimState | None = None
        self._state: SimState | None = None  # the latest step's, its control not yet asked for
        if driver is not None:
            driver.begin(backend, self.route)
        # An external driver has seen no state before the first step: the ego, inserted at rest,
        # holds still for that one step.
        self._control = Control(steer=0.0, throttle=0.0, brake=1.0) if self.external else None

    def next_frame(self) -> EpisodeFrame | None:
        """Simulate up to the next recorded frame (None: the episode has ended)."""
        while not self.over:
            if self._state is not None:  # finish the previous step: its control, the end check
                if self.driver is not None:
                    self._control = self.driver.control(self._state)
                self._prev, self._state = self._state, None
                self.steps += 1
                if self.scorer.done:
                    break
            state = self.backend.step(self._control)
            if state is None:  # the simulator removed the ego (arrived, or teleported away)
                break
            self.scorer.update(state)
            self._state = state
            if self.steps % self.every == 0:
                obs = self.backend.observe()
                self.recorder.record(state, self._prev, obs, self.scorer.progress)
                return EpisodeFrame(state, obs, self.scorer.progress)
        self.over = True
        return None

    def close(self) -> None:
        """End the simulation; only the first call closes the backend."""
        self.over = True
        if not self._closed:
            self._closed = True
            self.backend.close()

    def finish(self) -> EpisodeData:
        """Close the simulation and return the episode as recorded and scored."""
        self.close()
        result = self.scorer.finish("ended")
        frames, actors, lights = self.recorder.finish()
        return EpisodeData(frames, actors, lights, route_table(self.route), result, self.steps)


def run_episode(backend: Backend, spec: RouteSpec, seed: int, fps: float = 2.0,
                metrics: MetricsConfig | None = None, sabotage: bool = False,
                driver: Driver | None = None) -> EpisodeData:
    """Run the expert on `spec` with traffic `seed` until the route ends, fails or times out.

    `sabotage` makes the ego stand still under external control (full brake) instead:
    a deliberately bad attempt, used to exercise seed-repeat filtering. `driver` drives the
    ego instead of the expert (closed-loop evaluation): the same loop, scorer and recorder.
    """
    run = EpisodeRun(backend, spec, seed, fps, metrics, sabotage, driver)
    try:
        while (frame := run.next_frame()) is not None:
            if driver is not None:
                driver.frame(frame.state, frame.obs, frame.progress)
    finally:
        run.close()
    return run.finish()
