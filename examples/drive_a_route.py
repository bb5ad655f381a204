"""Drive one SUMO route two ways through the Python API and score both.

1. The expert (SUMO's driver model) drives; 2. the ego follows waypoints laid along the route
through the closed-loop controller (it ignores traffic and lights, so it runs reds).

    python examples/drive_a_route.py
"""
import numpy as np

from bevkit.backends import make_backend
from bevkit.episode import run_episode
from bevkit.metrics.driving import DrivingScorer
from bevkit.records import to_ego_frame

backend = make_backend("sumo", density=4.0)
spec = backend.plan_route("grid", "example", length=400.0, seed=0)

ep = run_episode(backend, spec, seed=1)
print("expert:", ep.result.termination, f"DS {ep.result.driving_score:.1f}", ep.result.counts())
print(ep.frames.select(["time", "ego_speed", "target_x", "target_y", "wp1_x", "wp1_y"]).slice(0, 5).to_pandas())

route = backend.start(spec, seed=1, expert=False)
scorer = DrivingScorer(route)
state = backend.step()
while state is not None and not scorer.done:
    scorer.update(state)
    ahead = route.point_at(scorer.progress + 4.0 * np.arange(1, 5))  # 8 m/s, 0.5 s apart
    state = backend.drive_waypoints(to_ego_frame(ahead, state.ego.x, state.ego.y, state.ego.yaw), state.ego.speed)
backend.close()
r = scorer.finish()
print("route follower:", r.termination, f"DS {r.driving_score:.1f}", r.counts())
