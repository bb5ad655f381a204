"""Why a policy's episode on one `sumo-longest6-lite` route ended as it did: where it stood, where
it left the route, what it hit. Written for `expert-waypoints` (the ceiling the controller
leaves): it shows, for instance, a fork turning back where SUMO has mapped the ego onto the
other direction's lane, or an ego standing still off the network.

    python bench/expert_waypoints_trace.py longest-grid1 [--policy expert-waypoints] [--run 0]

The same harness as `bevkit eval drive` (the route's run-R traffic seed), one process. Printed:
the result and its infractions (each with the ego's distance to the route polyline); every
stand of 5 s or more (speed < 0.1 m/s), with what the policy asked for (desired speed of its
waypoints, how many waypoints the expert's fork returned), the nearest vehicle ahead in the
ego's lane corridor, and the light hazard; the largest distances from the polyline; and for a
route deviation, the last 20 s before it; and the 10 s before the first look-ahead where the
expert stood still (SUMO's lane and route of the ego, and what the fork's ego did).
"""
import argparse

import libsumo
import numpy as np

from bevkit.agent.loop import AgentDriver
from bevkit.agent.policies import make_policy
from bevkit.backends import make_backend
from bevkit.backends.sumo import fork
from bevkit.backends.sumo.backend import EGO
from bevkit.control import desired_speed
from bevkit.episode import run_episode
from bevkit.eval.benchmarks import get_benchmark
from bevkit.records import to_ego_frame

STAND = 0.1  # [m/s]
LONG_STAND = 5.0  # [s]
CORRIDOR = 2.0  # [m] half-width ahead of the ego in which a vehicle counts as "ahead in lane"


FORK_LOG: list[dict] = []  # per look-ahead: what the fork's ego did


def _look_ahead_logged(self, state_file, ego, steps, every, ego_setup, ego_length):
    """ExpertFork.look_ahead, noting the fork's ego's lane, route and speed at its end."""
    out = _look_ahead(self, state_file, ego, steps, every, ego_setup, ego_length)
    c, note = self.conn, {"rows": len(out)}
    if ego in c.vehicle.getIDList():
        note.update(lane=c.vehicle.getLaneID(ego), pos=round(c.vehicle.getLanePosition(ego), 1),
                    speed=round(c.vehicle.getSpeed(ego), 2), route=c.vehicle.getRoute(ego)[c.vehicle.getRouteIndex(ego):][:3])
    else:
        note["gone"] = "arrived" if ego in c.simulation.getArrivedIDList() else "removed"
    FORK_LOG.append(note)
    return out


_look_ahead = fork.ExpertFork.look_ahead
fork.ExpertFork.look_ahead = _look_ahead_logged


class Enough(Exception):
    pass


class TracingDriver(AgentDriver):
    until = float("inf")  # [s]

    def begin(self, backend, route) -> None:
        super().begin(backend, route)
        self.rows: list[tuple] = []  # per sim step: t, x, y, speed, offset [m], lead gap [m], lead speed, lead id
        self.asks: list[tuple] = []  # per policy step: t, desired speed [m/s], waypoints returned, light hazard
        self.sumo: list[tuple] = []  # per policy step: t, SUMO lane, lane position, route ahead, the fork's note

    def frame(self, state, obs, progress) -> None:
        super().frame(state, obs, progress)
        if self._world_path is None:
            return
        e = state.ego
        wp = to_ego_frame(self._world_path[1:], e.x, e.y, e.yaw)
        distinct = len(np.unique(np.round(self._world_path[1:], 3), axis=0))
        self.asks.append((state.time, float(desired_speed(wp)), distinct, bool(obs.light_hazard)))
        v = libsumo.vehicle
        self.sumo.append((state.time, v.getLaneID(EGO), round(v.getLanePosition(EGO), 1),
                          v.getRoute(EGO)[v.getRouteIndex(EGO):][:3], FORK_LOG[-1] if FORK_LOG else {}))

    def control(self, state):
        if state.time > self.until:
            raise Enough
        e = state.ego
        offset = float(np.min(np.hypot(self.route.points[:, 0] - e.x, self.route.points[:, 1] - e.y)))
        gap, lead_v, lead = np.inf, np.nan, ""
        if len(state.actors):
            rel = to_ego_frame(state.actors[:, :2], e.x, e.y, e.yaw)
            ahead = (rel[:, 0] > 0) & (np.abs(rel[:, 1]) < CORRIDOR)
            if ahead.any():
                i = np.flatnonzero(ahead)[np.argmin(rel[ahead, 0])]
                gap, lead_v, lead = float(rel[i, 0]), float(state.actors[i, 5]), state.actor_ids[i]
        self.rows.append((state.time, e.x, e.y, e.speed, offset, gap, lead_v, lead))
        return super().control(state)


def stands(rows: list[tuple], dt: float) -> list[tuple[int, int]]:
    """(first, last) row index of every stand of LONG_STAND seconds or more."""
    out, start = [], None
    for i, r in enumerate(rows + [(None, 0, 0, np.inf)]):
        if r[3] < STAND:
            start = i if start is None else start
        elif start is not None:
            if (i - start) * dt >= LONG_STAND:
                out.append((start, i - 1))
            start = None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("route_id")
    ap.add_argument("--policy", default="expert-waypoints")
    ap.add_argument("--run", type=int, default=0)
    ap.add_argument("--until", type=float, default=float("inf"), help="[s] stop the episode here (no result)")
    args = ap.parse_args()
    bench = get_benchmark("sumo-longest6-lite")
    backend = make_backend(bench.backend, **bench.backend_options())
    spec = next(r for r in bench.routes if r.route_id == args.route_id).plan(backend)
    d = TracingDriver(make_policy(args.policy), f"{spec.route_id}-run{args.run}", spec.town)
    d.until = args.until
    try:
        r = run_episode(backend, spec, bench.traffic_seed(spec.route_id, args.run), fps=bench.fps, driver=d).result
    except Enough:
        r = None
    dt = backend.dt
    t = np.array([row[0] for row in d.rows])
    offset = np.array([row[4] for row in d.rows])
    speed = np.array([row[3] for row in d.rows])
    if r is None:
        r = type("Cut", (), dict(termination=f"stopped at {args.until:g} s", driving_score=np.nan,
                                 route_completion=np.nan, infractions=[]))
    print(f"{spec.route_id} run {args.run} ({spec.town}, {spec.length:.0f} m): {r.termination}, "
          f"DS {r.driving_score:.1f}, RC {r.route_completion:.1f}, {t[-1]:.0f} s, mean speed {speed.mean():.2f} m/s")
    for inf in r.infractions:
        k = int(np.abs(t - inf.time).argmin())
        print(f"  {inf.kind} at t {inf.time:.1f} s ({inf.actor_id}), offset {offset[k]:.2f} m, speed {speed[k]:.2f} m/s")
    asks = np.array([a[:3] for a in d.asks]) if d.asks else np.zeros((0, 3))
    lights = np.array([a[3] for a in d.asks], dtype=bool)
    total = 0.0
    print(f"stands of {LONG_STAND:g} s or more:")
    for a, b in stands(d.rows, dt):
        dur = (b - a + 1) * dt
        total += dur
        inside = (asks[:, 0] >= t[a]) & (asks[:, 0] <= t[b])
        asked = asks[inside, 1]
        rows = d.rows[a:b + 1]
        gaps = [row[5] for row in rows]
        lead = rows[int(np.argmin(gaps))]
        print(f"  t {t[a]:.1f}-{t[b]:.1f} s ({dur:.1f} s) at ({rows[0][1]:.1f}, {rows[0][2]:.1f}), offset "
              f"{offset[a]:.2f} m; asked median {np.median(asked) if len(asked) else np.nan:.2f} / max "
              f"{asked.max() if len(asked) else np.nan:.2f} m/s; fork rows min "
              f"{int(asks[inside, 2].min()) if inside.any() else -1}; light hazard {lights[inside].mean() if inside.any() else 0:.0%}; "
              f"nearest ahead {min(gaps):.1f} m ({lead[7] or '-'}, {lead[6]:.2f} m/s)")
    print(f"  standing in long stands: {total:.0f} s of {t[-1]:.0f} s")
    worst = np.argsort(offset)[::-1]
    shown: list[float] = []
    print("largest distances from the polyline:")
    for k in worst:
        if all(abs(t[k] - s) > 5 for s in shown):
            shown.append(t[k])
            print(f"  t {t[k]:.1f} s  offset {offset[k]:.2f} m  speed {speed[k]:.2f} m/s  at ({d.rows[k][1]:.1f}, {d.rows[k][2]:.1f})")
        if len(shown) == 5:
            break
    stuck = [k for k, a in enumerate(d.asks) if a[2] <= 1 and a[1] < 0.05]
    if stuck:
        k0 = stuck[0]
        print(f"first look-ahead where the expert stood still, t {d.asks[k0][0]:.1f} s; the 10 s before it:")
        for k in range(max(k0 - 20, 0), min(k0 + 3, len(d.sumo))):
            ts, lane, pos, ahead, note = d.sumo[k]
            j = int(np.abs(t - ts).argmin())
            print(f"  t {ts:.1f} s  offset {offset[j]:.2f} m  speed {speed[j]:.2f}  asked {d.asks[k][1]:.2f}  "
                  f"lane {lane} @ {pos}  route {list(ahead)}  fork {note}")
    if r.termination == "route_deviation":
        print("last 20 s:")
        for tt in np.arange(t[-1] - 20, t[-1] + 1e-6, 1.0):
            k = int(np.abs(t - tt).argmin())
            j = np.flatnonzero(asks[:, 0] <= t[k])
            ask = asks[j[-1]] if len(j) else (np.nan, np.nan, -1)
            print(f"  t {t[k]:.1f} s  offset {offset[k]:.2f} m  speed {speed[k]:.2f} m/s  asked {ask[1]:.2f} m/s  "
                  f"fork rows {int(ask[2])}")


if __name__ == "__main__":
    main()
