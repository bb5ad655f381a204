"""The SUMO ego under external control stays in the simulation wherever the agent drives it:
off the lanes, or onto an edge off its route (SUMO would otherwise drop it)."""
from __future__ import annotations

import numpy as np

from bevkit.control import Control


def test_an_external_ego_driven_off_its_lane_and_route_is_kept_and_tracked():
    from bevkit.backends import make_backend

    backend = make_backend("sumo", density=4.0)
    spec = backend.plan_route("grid", "off", 300.0, seed=2)
    route = backend.start(spec, seed=3, expert=False)
    try:
        states = [backend.step(Control(0.0, 0.6, 0.0)) for _ in range(40)]  # get going
        # a hard left for 3 s, then straight on: across the other lane and off the road
        states += [backend.step(Control(0.8 if k < 30 else 0.0, 0.5, 0.0)) for k in range(150)]
        assert all(s is not None for s in states)
        xy = np.array([[s.ego.x, s.ego.y] for s in states])
        assert np.all(np.linalg.norm(np.diff(xy, axis=0), axis=1) < 3.0)  # a continuous track, no jumps
        dist = np.min(np.linalg.norm(route.points - xy[-1], axis=1))  # [m]
        assert dist > 5.0  # it really left the route
        assert np.linalg.norm(xy[-1] - xy[40]) > 30.0
    finally:
        backend.close()
