"""`DrivingEnv`: a bevkit simulator as a Gymnasium env, stepped at the policy rate (2 Hz).

One `env.step` is one policy step of `bevkit eval drive`: the episode (`bevkit.episode.
EpisodeRun`) simulates up to the next recorded frame, scoring every simulation step with the
leaderboard `DrivingScorer`, while the agent's `AgentDriver` turns the action's waypoints into
controls through the PID controller (creeping included) at every step in between. The
evaluation runs the same two objects with a policy in the driver's place, so a policy driven
through `env.step` scores what it scores there.

Observation (a Dict; the ego frame is x forward, y left):
  bev           (8, S, S) uint8 0/1: the BEV channels (bevkit.raster.bev.CHANNELS), heading up
  savi          (S, S, 3) uint8: SAVi's input, the other vehicles each in a palette colour
  speed         (1,) float32 [m/s]
  target_point  (2,) float32 [m]: the next sparse route point at least 7.5 m ahead
  route         (2, 6) float32: the two PlanT route vectors ahead (x, y [m], yaw [rad], id,
                lane width [m], length [m])
  light         0/1: a red or yellow light ahead (the light hazard flag)
Action: `action="waypoints"` (default): (4, 2) ego-frame waypoints [m], 0.5 s apart, first
0.5 s from now; `action="control"`: (steer [-1, 1], throttle [0, 1], brake [0, 1]) held over
the policy step. Reward: the step's change of the running DS [%], so an episode's return is
its DS. `info` holds the step's infractions, their counts so far and the route progress; at
the episode's end also DS, RC, IS and the termination (timeout truncates; every other end
terminates), with the last frame's observation. `env.unwrapped.frame` and `.episode` are what
a bevkit `DrivingPolicy` reads (`act(frame)`, `reset(episode)`), so a CarFormer checkpoint
drives the env as it drives `bevkit eval drive`.
"""
from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from bevkit.agent.frames import N_WAYPOINTS, AgentFrame, DrivingPolicy, EpisodeInfo
from bevkit.agent.loop import AgentDriver
from bevkit.agent.raster import LiveRasterizer
from bevkit.backends import make_backend
from bevkit.backends.base import RouteSpec, SimulationError
from bevkit.control import Control, ControllerConfig
from bevkit.envs.episodes import BenchmarkEpisodes, TownEpisodes
from bevkit.episode import EpisodeFrame, EpisodeRun, route_segments, target_points
from bevkit.metrics.driving import DrivingResult
from bevkit.raster.bev import CHANNELS
from bevkit.raster.instances import PALETTE_WITH_BG
from bevkit.raster.render import RasterConfig
from bevkit.raster.store import recorded_raster_config
from bevkit.viz import colour_bev

REACH = 1000.0  # [m] bound of the ego-frame observation boxes (the scorer ends a route 30 m off it)
MAX_SPEED = 100.0  # [m/s] bound of the speed box
WAYPOINT_REACH = 50.0  # [m] bound of the waypoint action box (40 m is 2 s at 20 m/s)


class _OutsideActions(DrivingPolicy):
    """The driver's policy seat when the actions come through `env.step`."""

    name = "gym-action"

    def act(self, frame: AgentFrame) -> np.ndarray:
        raise RuntimeError("the env's actions come from env.step")


class _ControlDriver(AgentDriver):
    """Holds a direct (steer, throttle, brake) action over the policy step."""

    def drive(self, action, frame: AgentFrame) -> None:
        steer, throttle, brake = (float(v) for v in np.clip(action, [-1.0, 0.0, 0.0], [1.0, 1.0, 1.0]))
        self._held = Control(steer, throttle, brake)
        self.policy_steps += 1

    def control(self, state) -> Control:
        return self._held


class DrivingEnv(gym.Env):
    """See the module docstring. `benchmark` names one of bevkit.eval.benchmarks; otherwise
    `backend` and `towns` (SUMO towns `KIND[@SEED]`, or highway-env scenarios) with
    `route_length` [m] and `density`. `dataset` takes the BEV geometry from that dataset's
    BEV store (what a model trained on it saw), `raster` gives it directly; default
    RasterConfig(). `creep`, `lateral`: the agent's creeping and steering (eval drive's)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(self, benchmark: str | None = None, backend: str = "sumo", towns: tuple[str, ...] | list[str] = ("grid",),
                 route_length: float = 400.0, density: float | None = None, action: str = "waypoints",
                 render_mode: str | None = None, dataset: str | Path | None = None, raster: RasterConfig | None = None,
                 creep: bool = True, lateral: str = "pid"):
        if action not in ("waypoints", "control"):
            raise ValueError(f"unknown action {action!r}: use waypoints or control")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"unknown render_mode {render_mode!r}: use rgb_array or None")
        self.source = BenchmarkEpisodes(benchmark) if benchmark else \
            TownEpisodes(backend, tuple(towns), route_length, density)
        self.action_type, self.render_mode, self.creep = action, render_mode, creep
        self.controller = ControllerConfig(lateral=lateral)
        self.raster_config = raster or (recorded_raster_config(Path(dataset)) if dataset else RasterConfig())
        self.backend = make_backend(self.source.backend, **self.source.backend_options())
        self.fps = self.source.fps
        self.metadata = {**self.metadata, "render_fps": self.fps}
        self.observation_space = _observation_space(self.raster_config.bev.size)
        self.action_space = spaces.Box(-WAYPOINT_REACH, WAYPOINT_REACH, (N_WAYPOINTS, 2), np.float32) \
            if action == "waypoints" else spaces.Box(np.array([-1, 0, 0], np.float32), np.ones(3, np.float32))
        self._rasters: dict[str, LiveRasterizer] = {}  # per town: its static layers drawn once
        self._run: EpisodeRun | None = None
        self._driver: AgentDriver | None = None
        self.frame: AgentFrame | None = None  # the latest frame, as a DrivingPolicy sees it
        self.episode: EpisodeInfo | None = None  # the current episode, as a DrivingPolicy is told it
        self._bev: np.ndarray | None = None
        self._obs: dict | None = None
        self._ds = 0.0

    @property
    def routes(self) -> list[RouteSpec]:
        """A benchmark env's routes as planned (reset's `route` option indexes them); [] for
        an env that draws its routes."""
        if isinstance(self.source, BenchmarkEpisodes):
            return list(self.source.specs(self.backend))
        return []

    # ---- gymnasium API -----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self._end_run()
        ep = self.source.draw(self.backend, self.np_random, dict(options or {}))
        cls = AgentDriver if self.action_type == "waypoints" else _ControlDriver
        self._driver = cls(_OutsideActions(), ep.name, ep.spec.town, controller=self.controller, creep=self.creep)
        self._run = EpisodeRun(self.backend, ep.spec, ep.traffic_seed, fps=self.fps, driver=self._driver)
        self.episode = EpisodeInfo(episode=ep.name, town=ep.spec.town, route=self._run.route, backend=self.backend,
                                   sim_dt=self.backend.dt)
        if ep.spec.town not in self._rasters:
            self._rasters[ep.spec.town] = LiveRasterizer(self.raster_config, self.backend.map_geometry(ep.spec.town))
        self._raster = self._rasters[ep.spec.town]
        self._raster.reset(ep.name)
        first = self._run.next_frame()
        if first is None:
            raise SimulationError(f"{ep.name}: the episode ended before its first frame")
        self._see(first)
        self._ds = 0.0  # [%] the DS rewarded so far: the episode's return is its DS
        return self._obs, {"episode": ep.name, "route_length": float(self._run.route.length),
                           **self._progress_info(self._run.scorer.result(), 0)}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        if self._run is None or self.frame is None:
            raise RuntimeError("call reset() before step(), and again once an episode has ended")
        scorer = self._run.scorer
        seen = len(scorer.result().infractions)
        # float64 as the evaluation's policies answer: the same waypoints give the same controls
        self._driver.drive(np.asarray(action, dtype=np.float64), self.frame)
        nxt = self._run.next_frame()
        if nxt is not None:
            self._see(nxt)
        done = nxt is None or scorer.done
        result = scorer.finish("ended") if done else scorer.result()
        info = self._progress_info(result, seen)
        truncated = done and result.termination == "timeout"
        if done:
            info.update(DS=result.driving_score, RC=result.route_completion, IS=result.infraction_score,
                        termination=result.termination, distance_driven=result.distance_driven)
            self._end_run()
        reward, self._ds = result.driving_score - self._ds, result.driving_score
        return self._obs, float(reward), done and not truncated, truncated, info

    def render(self) -> np.ndarray | None:
        """rgb_array: the latest BEV in colour, (S, S, 3) uint8, the ego as a white box."""
        if self.render_mode != "rgb_array" or self._bev is None:
            return None
        return colour_bev(self._bev, self.raster_config.bev)

    def close(self) -> None:
        self._end_run()
        self.backend.shutdown()  # the simulation, and what the backend keeps across episodes

    # ---- internals -----------------------------------------------------------------------
    def _end_run(self) -> None:
        if self._run is not None:
            self._run.close()
        self._run, self.frame = None, None

    def _see(self, f: EpisodeFrame) -> None:
        """The frame the next action answers: as a policy sees it, and as the observation."""
        self.frame = self._driver.agent_frame(f.state, f.obs, f.progress)
        e = f.state.ego
        bev, savi, _ = self._raster.frame(f.state, f.obs, self._run.route, f.progress)
        pose = np.array([[e.x, e.y, e.yaw]])
        progress = np.array([f.progress])
        target = target_points(self._run.route, progress, pose)[0]
        route = route_segments(self._run.route, progress, pose)[0]
        self._bev = bev
        self._obs = {"bev": bev, "savi": PALETTE_WITH_BG[savi],
                     "speed": np.array([min(e.speed, MAX_SPEED)], np.float32),
                     "target_point": np.clip(target, -REACH, REACH).astype(np.float32),
                     "route": np.clip(route, -REACH, REACH).astype(np.float32),
                     "light": int(bool(f.obs.light_hazard))}

    def _progress_info(self, result: DrivingResult, seen: int) -> dict:
        """The infractions counted since `seen` of them were, the counts so far, the progress."""
        return {"infractions": [asdict(i) for i in result.infractions[seen:]], "counts": result.counts(),
                "progress": float(self._run.scorer.progress)}  # [m] along the route


def _observation_space(size: int) -> spaces.Dict:
    return spaces.Dict({
        "bev": spaces.Box(0, 1, (len(CHANNELS), size, size), np.uint8),  # binary channels
        "savi": spaces.Box(0, 255, (size, size, 3), np.uint8),  # RGB
        "speed": spaces.Box(0.0, MAX_SPEED, (1,), np.float32),  # [m/s]
        "target_point": spaces.Box(-REACH, REACH, (2,), np.float32),  # [m] ego frame
        "route": spaces.Box(-REACH, REACH, (2, 6), np.float32),  # [m], [rad] as in the module docstring
        "light": spaces.Discrete(2),  # red / yellow light ahead
    })
