"""Which vehicles do a slot-read model's objects miss while it drives? One route, closed loop.

    python bench/slot_misses.py data/cpu-ref data/cpu-ref/carformer/slot-attributes-cpu-reference/best.pt \
        longest-random1 --run 0 --from 538 --to 547

Drives the route as `bevkit eval drive` does (run `--run`'s traffic seed, the episode's own
name, so the same colours, slots and drive) and, at each policy step between `--from` and
`--to` seconds, prints how many vehicles the BEV shows (instance ids), how many objects the
policy read off SAVi's slots, and each vehicle of the BEV's view (30.4 m ahead, 8 m behind,
19.2 m to either side) with no object within MATCH of its centre, in the ego frame [m].
For a checkpoint trained with `--object-slots` (attributes read off the slots).
"""
import argparse
import sys
from pathlib import Path

import numpy as np

from bevkit.agent.policies import make_policy
from bevkit.data.slot_features import slot_object_vectors
from bevkit.episode import run_episode
from bevkit.records import to_ego_frame

sys.path.insert(0, str(Path(__file__).parent))
from collision_anatomy import WatchingDriver, one_thread, planned_routes  # noqa: E402

MATCH = 2.5  # [m] an object this near a vehicle's centre is that vehicle's
VIEW = (-8.0, 30.4, 19.2)  # [m] the BEV: behind, ahead, to either side


class Done(Exception):
    """The window is over: stop driving."""


class MissWatch(WatchingDriver):
    def __init__(self, *args, window: tuple[float, float], **kwargs):
        super().__init__(*args, **kwargs)
        self.window = window

    def frame(self, state, obs, progress) -> None:
        super().frame(state, obs, progress)
        if state.time > self.window[1]:
            raise Done
        if state.time < self.window[0]:
            return
        policy = self.policy
        slots = policy.inputs._last_scene  # (K, D): this frame's slots
        # places only: the velocities (what the policy adds) do not move an object
        v, n = slot_object_vectors(slots[None], np.zeros((len(slots), 3))[None], policy.cfg.slot_grid, 64, 50.0)
        objects = v[0, :n[0], :2]
        instances = policy.last_raster[2]
        e = state.ego
        rel = to_ego_frame(state.actors[:, :2], e.x, e.y, e.yaw) if len(state.actors) else np.zeros((0, 2))
        in_view = [(i, r) for i, r in zip(state.actor_ids, rel)
                   if VIEW[0] < r[0] < VIEW[1] and abs(r[1]) < VIEW[2]]
        missed = [f"{i} ({r[0]:.1f}, {r[1]:.1f})" for i, r in in_view
                  if not len(objects) or np.min(np.hypot(objects[:, 0] - r[0], objects[:, 1] - r[1])) > MATCH]
        print(f"t {state.time:6.1f} s  ego {e.speed:4.1f} m/s  BEV vehicles {len(np.unique(instances[instances > 0])):2d}  "
              f"objects {int(policy.inputs._history[-1]['scene_mask'].sum()):2d}  in view {len(in_view):2d}  "
              f"no object: {', '.join(missed) or '-'}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("checkpoint")
    ap.add_argument("route")
    ap.add_argument("--run", type=int, default=0, help="which run's traffic seeds (as `bevkit eval drive`'s runs)")
    ap.add_argument("--benchmark", default="sumo-longest6-lite")
    ap.add_argument("--from", dest="t0", type=float, default=0.0, help="[s] simulation time to start printing")
    ap.add_argument("--to", dest="t1", type=float, default=float("inf"), help="[s] ... and to stop driving")
    args = ap.parse_args()
    args.routes = args.route
    bench, backend, specs = planned_routes(args)
    if not specs:
        sys.exit(f"error: no route {args.route!r} in {args.benchmark}")
    policy = make_policy("carformer", dataset=args.dataset, checkpoint=args.checkpoint)
    if policy.cfg.object_slots is None:
        sys.exit("error: the checkpoint does not read its objects off the slots (--object-slots)")
    one_thread()
    spec = specs[0]
    driver = MissWatch(policy, f"{spec.route_id}-run{args.run}", spec.town, window=(args.t0, args.t1))
    try:
        run_episode(backend, spec, bench.traffic_seed(spec.route_id, args.run), fps=bench.fps, driver=driver)
    except Done:
        pass


if __name__ == "__main__":
    main()
