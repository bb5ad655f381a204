import json
import math

import numpy as np
import pytest

from bevkit.metrics import PENALTY, DrivingScorer, MetricsConfig
from bevkit.records import CLASS_ID, EgoState, Route, SimState, StopLine

DT = 0.1  # [s] simulation step
EGO_LENGTH, EGO_WIDTH = 4.5, 2.0  # [m]
HALF_LANES = 2.0  # [m] route lanes reach this far either side of the polyline


def straight_route(length: float = 100.0, in_junction=False) -> Route:
    xs = np.arange(0.0, length + 0.5, 1.0)  # a point every 1 m
    pts = np.column_stack([xs, np.zeros_like(xs)])
    junction = in_junction(xs) if callable(in_junction) else in_junction
    return Route(points=pts, left=HALF_LANES, right=HALF_LANES, in_junction=junction)


def u_route(leg: float, radius: float) -> Route:
    """East `leg` m at y=0, a left half circle of `radius`, back west at y=2*radius."""
    east = np.column_stack([np.arange(0.0, leg, 1.0), np.zeros(int(math.ceil(leg)))])
    n_arc = int(math.ceil(math.pi * radius))
    a = np.linspace(-math.pi / 2, math.pi / 2, n_arc + 1)
    arc = np.column_stack([leg + radius * np.cos(a), radius + radius * np.sin(a)])
    west = np.column_stack([np.arange(leg - 1.0, -0.5, -1.0), np.full(int(leg), 2 * radius)])
    pts = np.vstack([east, arc, west])
    return Route(points=pts, left=HALF_LANES, right=HALF_LANES, in_junction=False)


def make_state(t, x, y=0.0, speed=10.0, yaw=0.0, actors=(), stop_lines=()) -> SimState:
    """actors: tuples (id, class id, x, y, yaw, length, width, speed)."""
    rows = np.array([a[2:] for a in actors], dtype=np.float64).reshape(-1, 6)
    return SimState(
        time=t,
        ego=EgoState(x=x, y=y, yaw=yaw, speed=speed, length=EGO_LENGTH, width=EGO_WIDTH),
        actor_ids=[a[0] for a in actors],
        actor_classes=np.array([a[1] for a in actors], dtype=np.int8),
        actors=rows,
        stop_lines=list(stop_lines),
    )


def drive(scorer: DrivingScorer, steps) -> int:
    """Feed states until the scorer is done; returns the number of updates made."""
    n = 0
    for state in steps:
        scorer.update(state)
        n += 1
        if scorer.done:
            break
    return n


def driven(steps, route: Route | None = None) -> DrivingScorer:
    """A scorer of `route` (the straight one by default) fed `steps` until it is done."""
    scorer = DrivingScorer(straight_route() if route is None else route)
    drive(scorer, steps)
    return scorer


def cruise(speed=10.0, x0=0.0, y=0.0, n=5000, **kw):
    for k in range(n):
        yield make_state(k * DT, x0 + speed * k * DT, y, speed=speed, **kw)


# -- clean run ---------------------------------------------------------------------------

def test_clean_run_completes_with_full_score():
    scorer = DrivingScorer(straight_route())
    drive(scorer, cruise())
    r = scorer.result()
    assert scorer.done and r.termination == "completed"
    assert r.route_completion == pytest.approx(100.0)
    assert r.infraction_score == 1.0 and r.driving_score == pytest.approx(100.0)
    assert r.infractions == [] and r.outside_route_distance == 0.0
    # completed within completion_tolerance (2 m) of the end
    assert r.distance_driven == pytest.approx(98.0, abs=1.0)
    assert r.duration == pytest.approx(9.8, abs=0.15)


def test_far_actors_are_no_collision():
    rng = np.random.default_rng(0)
    far = [(f"v{i}", 0, float(x), float(y), 0.0, 4.5, 1.8, 5.0)
           for i, (x, y) in enumerate(zip(rng.uniform(0, 100, 30), rng.uniform(6, 40, 30)))]
    scorer = DrivingScorer(straight_route())
    drive(scorer, cruise(actors=far))
    assert scorer.result().termination == "completed" and scorer.result().infractions == []


# -- collisions --------------------------------------------------------------------------

def _rear_end_steps(t_end: float, back_off: tuple[float, float] | None = None):
    """Ego at 10 m/s catches up with a car doing 2 m/s, then sticks to its bumper
    (overlapping by 0.5 m); during `back_off` = (t0, t1) it keeps 10 m behind instead."""
    for k in range(int(round(t_end / DT))):
        t = k * DT
        lead_x = 30.0 + 2.0 * t
        gap = 4.0  # [m] centre distance: the 4.5 m long boxes overlap by 0.5 m
        if back_off and back_off[0] <= t < back_off[1]:
            gap = 10.0
        x = min(10.0 * t, lead_x - gap)
        yield make_state(t, x, speed=2.0, actors=[("lead", CLASS_ID["car"], lead_x, 0.0, 0.0, 4.5, 1.8, 2.0)])


def test_rear_end_collision_counts_once_while_overlapping():
    scorer = DrivingScorer(straight_route())
    # Stuck to the bumper for ~9 s and ~17 m: longer and farther than the debounce, so
    # only the onset logic keeps this one event.
    drive(scorer, _rear_end_steps(12.5))
    r = scorer.result()
    assert r.counts()["collision_vehicle"] == 1
    assert len(r.infractions) == 1 and r.infractions[0].actor_id == "lead"
    assert r.infractions[0].time == pytest.approx(3.2, abs=0.05)  # 10 t > 30 + 2 t - 4.5
    assert r.infraction_score == pytest.approx(0.6)


def test_second_collision_with_same_actor_later_and_elsewhere_counts_again():
    scorer = DrivingScorer(straight_route())
    # First contact at ~3.3 s (x ~ 32.6 m), apart from 5 s to 11.5 s, contact again at
    # 11.5 s (x ~ 49 m): 8 s and 16 m later.
    drive(scorer, _rear_end_steps(14.0, back_off=(5.0, 11.5)))
    r = scorer.result()
    assert r.counts()["collision_vehicle"] == 2
    assert r.infractions[1].time == pytest.approx(11.5, abs=0.11)
    assert r.infraction_score == pytest.approx(0.36)


def _bump_steps(contacts: list[float], t_end: float, move: float = 0.0):
    """Ego touching a standing car at the given contact times (0.5 s each); between
    contacts it waits 2 m behind. `move` shifts the car forward per contact [m]."""
    for k in range(int(round(t_end / DT))):
        t = k * DT
        n_before = sum(1 for c in contacts if c <= t)
        car_x = 20.0 + move * max(0, n_before - 1)
        touching = any(c <= t < c + 0.5 for c in contacts)
        x = car_x - (4.0 if touching else 6.5)
        yield make_state(t, x, speed=0.5, actors=[("car", CLASS_ID["car"], car_x, 0.0, 0.0, 4.5, 1.8, 0.0)])


def test_collision_debounce_by_time():
    scorer = DrivingScorer(straight_route())
    drive(scorer, _bump_steps([1.0, 3.0], 5.0, move=10.0))  # 2 s later, 10 m away
    assert scorer.result().counts()["collision_vehicle"] == 1


def test_collision_debounce_by_distance():
    scorer = DrivingScorer(straight_route())
    drive(scorer, _bump_steps([1.0, 8.0], 10.0, move=1.0))  # 7 s later, 1 m away
    assert scorer.result().counts()["collision_vehicle"] == 1
    scorer = DrivingScorer(straight_route())
    drive(scorer, _bump_steps([1.0, 8.0], 10.0, move=5.0))  # 7 s later, 5 m away
    assert scorer.result().counts()["collision_vehicle"] == 2


def test_collision_near_an_earlier_one_is_ignored_whichever_actor():
    """CollisionTest ignores a collision within 3 m of where the ego was at an earlier counted
    one, whichever actor either is: a pedestrian steps into the waiting ego's front 7 s after
    it bumped a car, the ego 2 m behind where it bumped it (3.5 m behind: that one counts)."""
    car = ("car", CLASS_ID["car"], 20.0, 0.0, 0.0, 4.5, 1.8, 0.0)

    def steps(wait_x: float):
        ped = ("ped", CLASS_ID["pedestrian"], wait_x + 2.0, 0.0, 0.0, 0.5, 0.5, 1.0)  # at the front bumper
        for k in range(100):
            t = k * DT
            x = 16.0 if 1.0 <= t < 1.5 else wait_x  # the ego's front touches the car at 16 m
            yield make_state(t, x, speed=0.5, actors=[car] + ([ped] if t >= 8.0 else []))

    scorer = DrivingScorer(straight_route())
    drive(scorer, steps(wait_x=14.0))
    r = scorer.result()
    assert [i.actor_id for i in r.infractions] == ["car"]
    assert r.infraction_score == pytest.approx(PENALTY["collision_vehicle"])
    scorer = DrivingScorer(straight_route())
    drive(scorer, steps(wait_x=12.5))
    assert [i.actor_id for i in scorer.result().infractions] == ["car", "ped"]


def test_collision_place_is_forgotten_once_the_ego_is_5_m_away():
    """CollisionTest forgets a collision's place once the ego is more than 5 m from it: a
    second bump of the same car at the same place, 7 s later, after backing off 6 m, counts."""
    car = ("car", CLASS_ID["car"], 20.0, 0.0, 0.0, 4.5, 1.8, 0.0)

    def steps(back: float):
        for k in range(100):
            t = k * DT
            touching = 1.0 <= t < 1.5 or 8.0 <= t < 8.5
            x = 16.0 if touching else 16.0 - back if 3.0 <= t < 6.0 else 13.5
            yield make_state(t, x, speed=0.5, actors=[car])

    scorer = DrivingScorer(straight_route())
    drive(scorer, steps(back=6.0))
    assert scorer.result().counts()["collision_vehicle"] == 2
    scorer = DrivingScorer(straight_route())
    drive(scorer, steps(back=4.0))  # never more than 5 m away: the place is remembered
    assert scorer.result().counts()["collision_vehicle"] == 1


def test_collision_id_rule_is_for_the_last_collided_actor_only():
    """CollisionTest remembers only the last collided actor for 5 s: car A, then car B 10 m on,
    then A again 10 m further, all within 5 s, counts three times."""
    def steps():
        for k in range(60):
            t = k * DT
            x = 5.0 * t  # 0.5 m per step
            actors = []
            for name, t0 in (("A", 1.0), ("B", 3.0), ("A", 5.0)):
                if t0 <= t < t0 + 0.3:  # the car sits on the ego's front for 0.3 s
                    actors.append((name, CLASS_ID["car"], x + 4.0, 0.0, 0.0, 4.5, 1.8, 5.0))
            yield make_state(t, x, speed=5.0, actors=actors)

    scorer = DrivingScorer(straight_route())
    drive(scorer, steps())
    assert [i.actor_id for i in scorer.result().infractions] == ["A", "B", "A"]


@pytest.mark.parametrize("cls,kind", [(CLASS_ID["pedestrian"], "collision_pedestrian"),
                                      (CLASS_ID["bicycle"], "collision_vehicle"),
                                      (-1, "collision_static")])
def test_collision_kind_by_class(cls, kind):
    scorer = DrivingScorer(straight_route())
    drive(scorer, cruise(actors=[("x", cls, 40.0, 0.0, 0.0, 0.5, 0.5, 0.0)]))
    r = scorer.result()
    assert [i.kind for i in r.infractions] == [kind]
    assert r.infraction_score == pytest.approx(PENALTY[kind])
    assert r.driving_score == pytest.approx(100.0 * PENALTY[kind])


# -- traffic lights and stop signs ---------------------------------------------------------

def _line(state: str, x: float = 50.0) -> StopLine:
    return StopLine(id="tls:0", x1=x, y1=-3.0, x2=x, y2=3.0, state=state)


def test_red_light_run():
    scorer = DrivingScorer(straight_route())
    drive(scorer, cruise(stop_lines=[_line("r")]))
    r = scorer.result()
    assert r.termination == "completed"
    assert [i.kind for i in r.infractions] == ["red_light"]
    assert r.infractions[0].x == pytest.approx(50.0, abs=1.0)
    assert r.infraction_score == pytest.approx(0.7) and r.driving_score == pytest.approx(70.0)


@pytest.mark.parametrize("state", ["g", "y"])
def test_green_or_yellow_is_no_infraction(state):
    scorer = DrivingScorer(straight_route())
    drive(scorer, cruise(stop_lines=[_line(state)]))
    assert scorer.result().infractions == [] and scorer.result().infraction_score == 1.0


def test_red_light_stopped_before_line_and_repeat_limit():
    scorer = DrivingScorer(straight_route())
    drive(scorer, (make_state(k * DT, min(45.0, k * 1.0), stop_lines=[_line("r")]) for k in range(100)))
    assert scorer.result().infractions == []
    # Rocking across the same red line within 10 s counts once.
    scorer = DrivingScorer(straight_route())
    drive(scorer, (make_state(k * DT, 49.0 + 2.0 * (k % 2), stop_lines=[_line("r")]) for k in range(50)))
    assert scorer.result().counts()["red_light"] == 1


def test_stop_sign_run_and_stop():
    scorer = DrivingScorer(straight_route())
    drive(scorer, cruise(stop_lines=[_line("s")]))
    r = scorer.result()
    assert [i.kind for i in r.infractions] == ["stop_sign"]
    assert r.infraction_score == pytest.approx(0.8)

    def stop_then_go():
        # 10 m/s to x=47 (3 m before the line), stand 2 s, then go on.
        t, x = 0.0, 0.0
        while x < 47.0:
            yield make_state(t, x, speed=10.0, stop_lines=[_line("s")])
            t, x = t + DT, x + 1.0
        for _ in range(20):
            yield make_state(t, 47.0, speed=0.0, stop_lines=[_line("s")])
            t += DT
        while True:
            yield make_state(t, x, speed=10.0, stop_lines=[_line("s")])
            t, x = t + DT, x + 1.0

    scorer = DrivingScorer(straight_route())
    drive(scorer, stop_then_go())
    assert scorer.result().termination == "completed" and scorer.result().infractions == []


def test_stop_far_before_stop_sign_does_not_count():
    def steps():
        t = 0.0
        for x in range(0, 101):
            speed = 0.0 if x == 40 else 10.0  # stopped 10 m before the line: too early
            yield make_state(t, float(x), speed=speed, stop_lines=[_line("s")])
            t += DT
    scorer = DrivingScorer(straight_route())
    drive(scorer, steps())
    assert scorer.result().counts()["stop_sign"] == 1


# -- failures: blocked, deviation, timeout -----------------------------------------------

def test_blocked_when_standing_still():
    route = straight_route(300.0)  # long enough that the timeout (245 s) comes later
    scorer = DrivingScorer(route)
    drive(scorer, (make_state(k * DT, 10.0, speed=0.0) for k in range(5000)))
    r = scorer.result()
    assert r.termination == "blocked"
    assert r.duration == pytest.approx(180.0, abs=0.15)
    assert r.route_completion == pytest.approx(100.0 * 10.0 / 300.0, abs=0.5)
    assert r.driving_score == pytest.approx(r.route_completion)


def test_blocked_timer_resets_when_moving():
    scorer = DrivingScorer(straight_route(500.0))

    def steps():
        for k in range(6000):
            t = k * DT
            moving = 100.0 <= t < 101.0
            yield make_state(t, 10.0 + max(0.0, min(t, 101.0) - 100.0), speed=1.0 if moving else 0.0)

    drive(scorer, steps())
    assert scorer.result().termination == "blocked"
    assert scorer.result().duration == pytest.approx(281.0, abs=0.15)


def test_route_deviation():
    def steps():
        for k in range(200):  # along the route to x=20, then sideways 1 m per step
            x, y = (float(k), 0.0) if k <= 20 else (20.0, float(k - 20))
            yield make_state(k * DT, x, y)
    scorer = DrivingScorer(straight_route())
    drive(scorer, steps())
    r = scorer.result()
    assert r.termination == "route_deviation"
    assert r.duration == pytest.approx((20 + 31) * DT)  # first step beyond 30 m: y = 31
    assert r.route_completion == pytest.approx(20.0, abs=0.5)


def test_route_deviation_after_30_percent_of_the_route_passed_15_m_beside_it():
    """InRouteTest also ends the route once more than 30 % of its length has been passed 15 m
    or more beside it: 16 m beside the route from x = 10 to 60, the run ends at x = 40 (31 m
    passed so); 14 m beside, the ego comes back and completes the route."""
    def beside(offset: float):
        return (make_state(k * DT, float(k), offset if 10 <= k < 60 else 0.0) for k in range(101))

    r = driven(beside(16.0)).result()
    assert r.termination == "route_deviation" and r.route_completion == pytest.approx(40.0)
    assert driven(beside(14.0)).result().termination == "completed"


def test_no_deviation_when_far_from_window_but_near_route():
    # U-turn route with legs 40 m apart: cutting straight across from the outbound leg
    # towards the return leg is far from the local window but close to the route.
    route = u_route(100.0, 20.0)
    scorer = DrivingScorer(route)

    def steps():
        k = 0
        for x in range(0, 51):
            yield make_state(k * DT, float(x), 0.0)
            k += 1
        for y in range(1, 39):
            yield make_state(k * DT, 50.0, float(y), yaw=math.pi / 2)
            k += 1

    drive(scorer, steps())
    assert not scorer.done
    assert scorer.result().route_completion == pytest.approx(100.0 * 50.0 / route.length, abs=0.5)


def test_timeout_when_crawling():
    scorer = DrivingScorer(straight_route())
    drive(scorer, cruise(speed=0.5, n=3000))
    r = scorer.result()
    assert r.termination == "timeout"
    assert r.duration == pytest.approx(85.0, abs=0.15)  # 0.8 s/m * 100 m + 5 s
    assert r.route_completion == pytest.approx(0.5 * 85.0, abs=0.5)


# -- outside route lanes -----------------------------------------------------------------

def _half_left(offset: float):
    for k in range(200):
        x = float(k)
        yield make_state(k * DT, x, offset if x < 50.0 else 0.0)


@pytest.mark.parametrize("offset", [5.0, -5.0])
def test_outside_route_lanes_half_the_route(offset):
    scorer = DrivingScorer(straight_route())
    drive(scorer, _half_left(offset))
    r = scorer.result()
    assert r.termination == "completed" and r.route_completion == pytest.approx(100.0)
    assert r.outside_route_distance == pytest.approx(50.0, abs=1.5)
    assert r.infraction_score == pytest.approx(0.5, abs=0.02)
    assert r.infractions == []  # reported as a distance, not as events


def test_outside_route_lanes_share_is_of_the_completed_route():
    """OutsideRouteLanesTest's share is of the route completed: 25 m outside of the 50 m
    passed before the episode ends halve IS (not 1 - 25/100)."""
    scorer = DrivingScorer(straight_route())
    drive(scorer, (make_state(k * DT, float(k), 5.0 if k <= 25 else 0.0) for k in range(51)))
    r = scorer.finish()
    assert r.termination == "ended" and r.route_completion == pytest.approx(50.0)
    assert r.outside_route_distance == pytest.approx(25.0)
    assert r.infraction_score == pytest.approx(0.5)
    assert r.driving_score == pytest.approx(25.0)


def test_outside_route_lanes_counts_route_metres_not_metres_driven():
    """OutsideRouteLanesTest adds up the route passed while outside the lanes: weaving out of
    the lanes and back at one place along the route adds nothing."""
    def steps():
        path = [(float(x), 0.0) for x in range(0, 41)]
        path += [(40.0, 5.0 * (j % 2)) for j in range(1, 41)]  # 0 -> 5 m -> 0 ... beside x = 40
        path += [(float(x), 0.0) for x in range(41, 101)]
        return (make_state(k * DT, x, y) for k, (x, y) in enumerate(path))

    scorer = DrivingScorer(straight_route())
    drive(scorer, steps())
    r = scorer.result()
    assert r.termination == "completed" and r.distance_driven > 250.0
    assert r.outside_route_distance == 0.0 and r.infraction_score == 1.0


def test_outside_route_lanes_on_a_detour_beside_the_route():
    """The route passed while 12 m beside it is outside its lanes: x = 30 to 73 of 100 m."""
    scorer = DrivingScorer(straight_route())
    drive(scorer, _detour(12.0))
    r = scorer.result()
    assert r.termination == "completed"
    assert r.outside_route_distance == pytest.approx(43.0)
    assert r.infraction_score == pytest.approx(1.0 - 43.0 / 100.0)


def test_inside_lane_offset_is_fine_and_junctions_are_lenient():
    scorer = DrivingScorer(straight_route())
    drive(scorer, _half_left(1.5))  # within the 2 m lane extent
    assert scorer.result().infraction_score == 1.0
    scorer = DrivingScorer(straight_route(in_junction=lambda xs: xs <= 55.0))
    drive(scorer, _half_left(5.0))  # outside the lanes, but inside a junction
    assert scorer.result().infraction_score == 1.0


def test_reversing_on_the_route_is_not_outside_the_lanes():
    scorer = DrivingScorer(straight_route())
    xs = list(range(0, 51)) + list(range(49, 19, -1))  # forward to 50 m, back to 20 m
    drive(scorer, (make_state(k * DT, float(x)) for k, x in enumerate(xs)))
    r = scorer.result()
    assert r.outside_route_distance == 0.0 and r.infraction_score == 1.0
    assert r.route_completion == pytest.approx(50.0)


# -- progress ----------------------------------------------------------------------------

def test_progress_does_not_jump_on_route_passing_near_itself():
    route = u_route(50.0, 5.0)  # the return leg runs 10 m beside the outbound leg

    def steps():
        k = 0
        for x in range(0, 41):  # outbound leg to x = 40
            yield make_state(k * DT, float(x), 0.0)
            k += 1
        for y in (3.0, 6.0, 9.0):  # step over next to the return leg
            yield make_state(k * DT, 40.0, y)
            k += 1
        for x in range(40, 0, -1):  # and drive west beside / on the return leg
            yield make_state(k * DT, float(x), 9.0, yaw=math.pi)
            k += 1

    scorer = DrivingScorer(route)
    drive(scorer, steps())
    r = scorer.result()
    assert not scorer.done
    # Matching the return leg would claim ~75 of ~116 m.
    assert r.route_completion == pytest.approx(100.0 * 40.0 / route.length, abs=0.5)


def test_progress_follows_the_ego_where_two_lane_shapes_meet():
    # two lane shapes joined as backends join them: the second starts on the first's last
    # point, and turns left there (a junction's internal lane)
    first = np.column_stack([np.arange(0.0, 21.0), np.zeros(21)])
    a = np.linspace(0.0, math.pi / 2, 16)
    second = np.column_stack([20.0 + 10.0 * np.sin(a), 10.0 - 10.0 * np.cos(a)])
    route = Route(np.vstack([first, second]), HALF_LANES, HALF_LANES, np.r_[np.zeros(21), np.ones(16)] > 0)
    assert np.all(np.diff(route.s) > 0)  # the shared point is kept once
    assert route.in_junction[20]  # with the flags of the lane that starts there
    scorer = DrivingScorer(route)
    for k, s in enumerate(np.arange(0.0, 30.0, 0.5)):
        x, y = route.point_at(s)
        scorer.update(make_state(k * DT, float(x), float(y)))
        assert scorer.progress == pytest.approx(s, abs=0.05)


def _detour(offset: float, back: bool = True):
    """Along the route to x = 30, out to `offset` beside it over 4 m, 40 m parallel at that
    offset, back onto the route over 4 m and (if `back`) on along it to its end."""
    path = [(float(x), 0.0) for x in range(0, 31)]
    path += [(30.0 + j, offset * j / 4.0) for j in range(1, 5)]
    path += [(float(x), offset) for x in range(35, 71)]
    if back:
        path += [(70.0 + j, offset * (1.0 - j / 4.0)) for j in range(1, 5)]
        path += [(float(x), 0.0) for x in range(75, 101)]
    return [make_state(k * DT, x, y) for k, (x, y) in enumerate(path)]


def test_progress_recovers_after_a_detour_beside_the_route():
    """RouteCompletionTest passes the route's points whatever the ego's distance from them:
    a 12 m parallel detour of 40 m, then back on the route to its end, completes the route."""
    scorer = DrivingScorer(straight_route())
    drive(scorer, _detour(12.0))
    r = scorer.result()
    assert r.termination == "completed" and r.route_completion == pytest.approx(100.0)


def test_progress_counts_the_route_passed_beside_it():
    """An episode that ends out on the detour has passed the route up to abeam of the ego."""
    scorer = DrivingScorer(straight_route())
    drive(scorer, _detour(12.0, back=False))
    r = scorer.finish()
    assert r.termination == "ended" and r.route_completion == pytest.approx(70.0)
    scorer = DrivingScorer(straight_route())
    for k in range(30):
        scorer.update(make_state(k * DT, float(k), 9.0))  # 9 m beside from the start
    assert scorer.result().route_completion == pytest.approx(29.0)


def l_route() -> Route:
    """East to (50, 0), then north to (50, 100): 150 m with a corner."""
    east = np.column_stack([np.arange(0.0, 50.0), np.zeros(50)])
    north = np.column_stack([np.full(101, 50.0), np.arange(0.0, 101.0)])
    return Route(points=np.vstack([east, north]), left=HALF_LANES, right=HALF_LANES, in_junction=False)


def test_progress_follows_a_wide_corner_cut():
    """Cutting the corner from (30, 0) straight to (50, 50), up to 14 m from the route, then on
    along it: the route is passed as the ego gets past its points, as RouteCompletionTest has
    it, and completed."""
    route = l_route()
    path = [(float(x), 0.0) for x in range(0, 31)]
    path += [(30.0 + 0.4 * j, float(j)) for j in range(1, 51)]  # 1 m north, 0.4 m east per step
    path += [(50.0, float(y)) for y in range(51, 101)]
    scorer = DrivingScorer(route)
    drive(scorer, (make_state(k * DT, x, y) for k, (x, y) in enumerate(path)))
    r = scorer.result()
    assert r.termination == "completed" and r.route_completion == pytest.approx(100.0)


def test_completion_needs_the_ego_within_10_m_of_the_route_end():
    """RouteCompletionTest's DISTANCE_THRESHOLD: past the route's end 12 m beside it, the
    route is passed (RC 100) but not completed; 9 m beside, it is."""
    def beside(offset: float):
        return (make_state(k * DT, float(k), offset) for k in range(111))

    r = driven(beside(12.0)).finish()
    assert r.termination == "ended" and r.route_completion == pytest.approx(100.0)
    assert driven(beside(9.0)).result().termination == "completed"


def test_progress_is_monotonic():
    scorer = DrivingScorer(straight_route())
    for k, x in enumerate([0, 10, 20, 30, 25, 15, 10]):  # 10 m steps stay inside the window
        scorer.update(make_state(k * DT, float(x)))
    assert scorer.result().route_completion == pytest.approx(30.0)


# -- API ---------------------------------------------------------------------------------

def test_finish_is_idempotent_and_result_is_json_friendly():
    scorer = DrivingScorer(straight_route())
    drive(scorer, (make_state(k * DT, float(k), stop_lines=[_line("r", 5.0)]) for k in range(10)))
    assert scorer.result().termination == "running" and not scorer.done
    r = scorer.finish()
    assert r.termination == "ended" and scorer.done and scorer.termination == "ended"
    assert scorer.finish("timeout").termination == "ended"
    before = scorer.result().distance_driven
    scorer.update(make_state(2.0, 30.0))  # ignored once done
    assert scorer.result().distance_driven == before
    d = json.loads(json.dumps(r.to_dict()))
    assert d["termination"] == "ended" and d["route_completion"] == pytest.approx(9.0)
    assert d["infractions"][0]["kind"] == "red_light" and d["counts"]["red_light"] == 1
    with pytest.raises(ValueError):
        scorer.finish("crashed")


@pytest.mark.parametrize("name", ["blocked_time", "max_deviation", "debounce_time", "progress_window"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_config_rejects_non_positive(name, value):
    with pytest.raises(ValueError):
        MetricsConfig(**{name: value})


def test_config_rejects_a_collision_place_forgotten_before_it_stops_counting():
    with pytest.raises(ValueError):
        MetricsConfig(debounce_distance=3.0, debounce_forget_distance=2.0)
    MetricsConfig(debounce_distance=3.0, debounce_forget_distance=3.0)
