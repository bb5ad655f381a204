"""The closed-loop control: a policy at 2 Hz, the controller at the simulator's rate.

`AgentDriver` plugs into the shared episode loop (`bevkit.episode.run_episode(driver=...)`):
at each recorded frame (2 Hz) the policy predicts ego-frame waypoints; they are anchored in
the world, and at every simulation step in between they are re-expressed in the ego's
current frame and fed with the current speed to the PlanT `WaypointController`, whose
control the backend applies through its vehicle model. So the steering keeps tracking the
same path while the car moves between two predictions, instead of replaying a stale angle.

The controller reads its waypoints as 0.5 s apart with the first 0.5 s from now. A step
taken tau [s] after a prediction gets the predicted path (the ego's place then, and the
waypoints) sampled at tau + 0.5, tau + 1.0, ..., not the stale points: those would put the
aim point ever closer to the car (at 3 m/s, 1 m ahead by the end of the interval), where a
small lateral offset is a large angle and the turn PID over-steers, then under-steers.

Creeping (CarFormer's agent, DESIGN.md): after 12.5 s standing (speed < 0.1 m/s) with no red
light and a free 2 m x 8 m box ahead, drive crawl waypoints (4 m/s) for 0.5 s.
"""
from __future__ import annotations

import math
import time

import numpy as np

from bevkit.agent.frames import AgentFrame, DrivingPolicy, EpisodeInfo
from bevkit.backends.base import Backend, Observation
from bevkit.control import Control, ControllerConfig, Creeper, WaypointController
from bevkit.metrics.geometry import overlapping_indices
from bevkit.records import EgoState, Route, SimState, to_ego_frame, to_world_frame

CREEP_BOX = (8.0, 2.0)  # [m] length ahead of the front bumper x width, checked before creeping


def box_ahead(ego: EgoState, length: float = CREEP_BOX[0], width: float = CREEP_BOX[1]) -> tuple:
    """(x, y, yaw, length, width) of the box just in front of the ego's front bumper."""
    d = 0.5 * ego.length + 0.5 * length  # [m] from the ego's centre to the box's centre
    return (ego.x + d * math.cos(ego.yaw), ego.y + d * math.sin(ego.yaw), ego.yaw, length, width)


def blocked_ahead(state: SimState) -> bool:
    """Does any actor overlap the creep box ahead of the ego?"""
    return bool(len(state.actors)) and bool(overlapping_indices(box_ahead(state.ego), state.actors))


def path_ahead(path: np.ndarray, since: float, waypoint_dt: float) -> np.ndarray:
    """The predicted path (W + 1, 2) [m] (the ego when predicted, then W waypoints waypoint_dt
    apart) sampled at since + waypoint_dt * (1 .. W) [s]: W waypoints starting one waypoint_dt
    from now. Held at the last waypoint past the path's end."""
    times = waypoint_dt * np.arange(len(path))  # [s]
    at = since + waypoint_dt * np.arange(1, len(path))
    return np.stack([np.interp(at, times, path[:, 0]), np.interp(at, times, path[:, 1])], axis=-1)


class AgentDriver:
    """One per episode; see the module docstring. Counts what it did for the report."""

    def __init__(self, policy: DrivingPolicy, episode: str, town: str, controller: ControllerConfig | None = None,
                 creep: bool = True):
        self.policy, self.episode, self.town = policy, episode, town
        self.config = controller or ControllerConfig()
        self.creep = creep
        self.expert = policy.expert
        self.policy_steps = 0
        self.creep_steps = 0  # simulation steps driven by a forced crawl
        self.creeps = 0  # crawls started
        self.policy_seconds = 0.0  # [s] wall time inside the policy

    def begin(self, backend: Backend, route: Route) -> None:
        self.backend, self.route, self.dt = backend, route, backend.dt
        self.controller = WaypointController(self.config)
        self.creeper = Creeper(self.config) if self.creep else None
        self._world_path: np.ndarray | None = None  # (W + 1, 2) world [m]: the ego, then the waypoints
        self._since = 0.0  # [s] since the latest prediction
        self._light = False  # the latest frame's light hazard (red / yellow ahead)
        self._crawling = False
        self.policy.reset(EpisodeInfo(episode=self.episode, town=self.town, route=route,
                                      backend=backend, sim_dt=backend.dt))

    def frame(self, state: SimState, obs: Observation, progress: float) -> None:
        if self.expert:
            return
        frame = self.agent_frame(state, obs, progress)
        t0 = time.perf_counter()
        wp = self.policy.act(frame)
        self.policy_seconds += time.perf_counter() - t0
        self.drive(wp, frame)

    def agent_frame(self, state: SimState, obs: Observation, progress: float) -> AgentFrame:
        """What the policy sees at this recorded frame."""
        return AgentFrame(index=self.policy_steps, state=state, obs=obs, progress=progress, route=self.route,
                          sim_dt=self.dt)

    def drive(self, waypoints, frame: AgentFrame) -> None:
        """Follow the waypoints (W, 2) [m, ego frame] predicted at `frame` until the next one:
        the policy's (`frame`), or an action given from outside (bevkit.envs)."""
        wp = np.asarray(waypoints, dtype=np.float64)
        if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) < 2 or not np.all(np.isfinite(wp)):
            raise ValueError(f"policy {self.policy.name} returned waypoints of shape {wp.shape} (or non-finite)")
        e = frame.state.ego
        self.follow(to_world_frame(wp, e.x, e.y, e.yaw), e)
        self._light = bool(frame.obs.light_hazard)
        self.policy_steps += 1

    def follow(self, world_wp: np.ndarray, ego: EgoState) -> None:
        """Drive towards these world waypoints (W, 2) [m], predicted now from the ego's place."""
        self._world_path = np.concatenate([[[ego.x, ego.y]], world_wp])
        self._since = 0.0

    def control(self, state: SimState) -> Control | None:
        if self.expert:
            return None
        e = state.ego
        if self._world_path is None:  # no frame seen yet
            return Control(0.0, 0.0, 1.0)
        wp = to_ego_frame(path_ahead(self._world_path, self._since, self.config.waypoint_dt), e.x, e.y, e.yaw)
        self._since += self.dt
        if self.creeper is not None:
            # the box check only matters while the creeper is counting or crawling: skip it at speed
            counting = e.speed < self.config.stand_speed or self.creeper.crawl_left > 0
            crawl = self.creeper.update(self.dt, e.speed, self._light, counting and blocked_ahead(state))
            if crawl:
                self.creeps += not self._crawling
                self.creep_steps += 1
                wp = self.creeper.crawl_waypoints()
            self._crawling = crawl
        return self.controller.control(wp, e.speed)

    def stats(self) -> dict:
        return {"policy_steps": self.policy_steps, "creeps": self.creeps, "creep_steps": self.creep_steps,
                "policy_ms_per_step": 1000.0 * self.policy_seconds / max(self.policy_steps, 1)}
