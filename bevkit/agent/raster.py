"""Live rasterisation: the simulator's state at a policy step -> the BEV, SAVi image and
instance ids, through the very per-frame function the `rasterize` stage uses
(`bevkit.raster.render.FrameRasterizer`), with its colour memory carried across frames.

The raster parameters (BEV geometry, enlargement, colour seed) come from what the dataset's
BEV store recorded, never from defaults: the agent must see what the model was trained on.
"""
from __future__ import annotations

import numpy as np

from bevkit.backends.base import MapGeometry, Observation
from bevkit.raster.bev import FrameObjects, MapRaster
from bevkit.raster.render import FrameRasterizer, RasterConfig, colour_seed, route_window
from bevkit.records import PEDESTRIAN, Route, SimState


def live_frame_objects(state: SimState, obs: Observation, route: Route, progress: float,
                       reach: float) -> FrameObjects:
    """What is drawn for one live frame, built from the same fields the recorder stores
    (all actors of the state, the observation's stop lines, the route near `progress` [m])."""
    e = state.ego
    return FrameObjects(ego=(e.x, e.y, e.yaw), boxes=np.asarray(state.actors, np.float64).reshape(-1, 6)[:, :5],
                        is_pedestrian=np.asarray(state.actor_classes) == PEDESTRIAN,
                        route=route_window(route.points, route.s, progress, reach),
                        stop_lines=[(s.x1, s.y1, s.x2, s.y2, s.state) for s in obs.stop_lines])


class LiveRasterizer:
    """One per episode: `frame()` at every policy step, in order (the colours depend on the
    previous frame). Reusable across episodes of a town through `reset()`."""

    def __init__(self, cfg: RasterConfig, geometry: MapGeometry):
        self.cfg = cfg
        self.town = geometry.town
        self.map_raster = MapRaster(geometry, cfg.bev)
        self._frame: FrameRasterizer | None = None

    def reset(self, episode: str) -> None:
        """Start an episode: fresh colour memory, seeded as the rasterize stage seeds it."""
        self._frame = FrameRasterizer(self.cfg, self.map_raster, colour_seed(self.cfg, episode))

    def frame(self, state: SimState, obs: Observation, route: Route, progress: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """-> bev (8, H, W), savi (H, W), instances (H, W), uint8."""
        if self._frame is None:
            raise RuntimeError("LiveRasterizer.reset(episode) must be called before the first frame")
        return self._frame.render(live_frame_objects(state, obs, route, progress, self.cfg.bev.reach))
