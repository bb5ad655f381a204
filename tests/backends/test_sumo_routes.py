"""The route's lanes as placement hints for the external ego (bevkit.backends.sumo.routes)."""
from __future__ import annotations

import numpy as np

from bevkit.backends.sumo.routes import HINT_DISTANCE, RouteGeometry, RouteLanes, RouteLights
from bevkit.records import Route


def _geometry() -> RouteGeometry:
    """A route east along edge a (30 points), through junction lane :j_0_0, then north along
    b, and back west just beside the start (c): a point there is near two parts of the route."""
    east = np.stack([np.arange(30.0), np.zeros(30)], axis=-1)
    north = np.stack([np.full(20, 30.0), np.arange(1.0, 21.0)], axis=-1)
    west = np.stack([np.arange(29.0, -1.0, -1.0), np.full(30, 2.0)], axis=-1)  # 2 m left of the start
    pts = np.concatenate([east, north[:20], west])
    lanes = [("a", 1)] * 28 + [(":j_0", 0)] * 2 + [("b", 0)] * 20 + [("c", 0)] * 30
    return RouteGeometry(Route(pts, 1.6, 1.6, False), [], 1, lanes)


def test_the_hint_is_the_lane_of_the_nearest_route_point():
    lanes = RouteLanes(_geometry())
    assert lanes.hint(5.0, 0.3) == ("a", 1)
    assert lanes.hint(29.0, 0.2) == (":j_0", 0)
    assert lanes.hint(30.2, 10.0) == ("b", 0)


def test_no_hint_off_the_route():
    lanes = RouteLanes(_geometry())
    assert lanes.hint(15.0, -(HINT_DISTANCE + 0.5)) == ("", -1)
    assert lanes.hint(15.0, 0.0) == ("a", 1)  # and found again once back


def test_the_hint_follows_the_ego_along_the_route_where_the_route_passes_twice():
    """Near the start, the route's first and last edges lie 2 m apart: the hint is the part
    the ego is driving, tracked from where it was last."""
    g = _geometry()
    lanes = RouteLanes(g)
    assert lanes.hint(3.0, 1.1) == ("a", 1)  # though c's line is nearer (0.9 m against 1.1 m)
    for p in g.route.points[:75]:  # drive on to c
        lanes.hint(*p)
    assert lanes.hint(3.0, 0.9) == ("c", 0)  # though a's line is nearer


def _lights(g: RouteGeometry, at: list[int]) -> RouteLights:
    """RouteLights of `g` with a stop line at each of the route points `at`."""
    lights = [(float(g.route.s[k]), "tls", j, None, *g.route.points[k]) for j, k in enumerate(at)]
    return RouteLights(g._replace(lights=lights))


def test_the_light_hazard_holds_until_the_centre_crosses_the_stop_line():
    """A learner that stops with its bumper past the line still sees the light; the next light
    takes over only once the centre is past (the scorer's red light), and only within range."""
    pts = np.stack([np.arange(100.0), np.zeros(100)], axis=-1)  # east, 1 m apart
    g = RouteGeometry(Route(pts, 1.6, 1.6, False), [], 0, [("a", 0)] * 100)
    length = 4.6  # [m]

    def light(x: float, distance: float = 30.0, at: tuple = (10, 60)) -> int | None:
        lights = _lights(g, list(at))
        return lights.next(x, 0.2, length, distance)

    assert light(0.0) == 0
    assert light(8.0) == 0  # bumper 0.3 m past the line, centre 2 m before
    assert light(9.9) == 0  # centre 0.1 m before it (between two route points)
    assert light(10.5) is None  # past it; the next is 47 m from the bumper
    assert light(30.0) == 1
    assert light(0.0, 5.0, (10,)) is None  # out of range
    assert light(70.0) is None  # past the last


def test_the_light_hazard_follows_the_route_where_it_comes_back_past_a_stop_line():
    """The route's last edge (c) runs back west 2 m beside its first (a): driving c, a's stop
    line lies ahead of the ego and near it, but the hazard's light is c's own, the next along
    the route; on a, c's line is out of range."""
    g = _geometry()
    lights = _lights(g, [20, 50 + 19])  # a's line at x = 20; c's at x = 10, y = 2
    assert lights.next(5.0, 0.0, 4.6, 30.0) == 0
    assert lights.next(22.0, 0.0, 4.6, 30.0) is None  # past a's line; c's is 62 m on
    for p in g.route.points[22:55]:  # drive on to c
        lights.next(*p, 4.6, 30.0)
    assert lights.next(25.0, 2.0, 4.6, 30.0) == 1  # not a's line, 5 m ahead
    assert lights.scored(20.0, 1.0) == [1]  # the scorer does not score a's line either


def test_the_scorer_sees_the_next_stop_line_and_the_one_just_passed():
    g = _geometry()
    lights = _lights(g, [20, 50 + 19])
    assert lights.scored(15.0, 0.0) == [0]
    assert lights.scored(21.5, 0.0) == [0, 1]  # the step that crossed a's line
    assert lights.scored(29.0, 0.0) == [0, 1]  # 9 m past it
    assert lights.scored(30.0, 5.0) == [1]  # 14 m past it
    assert lights.scored(5.0, 2.0) == [1]  # 5 m past c's line, the last
