"""The route's lanes as placement hints for the external ego (bevkit.backends.sumo.routes)."""
from __future__ import annotations

import numpy as np

from bevkit.backends.sumo.routes import HINT_DISTANCE, RouteGeometry, RouteLanes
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


def test_the_light_hazard_holds_until_the_centre_crosses_the_stop_line():
    """A learner that stops with its bumper past the line still sees the light; the next light
    takes over only once the centre is past (the scorer's red light), and only within range."""
    from bevkit.backends.sumo.backend import first_light_ahead
    from bevkit.records import EgoState

    lights = [(10.0, 0.0), (60.0, 0.0)]  # stop line middles along +x, in route order [m]

    def ego(x: float) -> EgoState:
        return EgoState(x=x, y=0.0, yaw=0.0, speed=0.0, length=4.6, width=1.8)

    assert first_light_ahead(ego(0.0), lights, 30.0) == 0
    assert first_light_ahead(ego(8.0), lights, 30.0) == 0  # bumper 0.3 m past the line, centre 2 m before
    assert first_light_ahead(ego(10.5), lights, 30.0) is None  # past it; the next is 47 m from the bumper
    assert first_light_ahead(ego(30.0), lights, 30.0) == 1
    assert first_light_ahead(ego(0.0), [(10.0, 0.0)], 5.0) is None  # out of range
