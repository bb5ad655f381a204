import math

import numpy as np
import pytest

from bevkit.metrics.geometry import (box_corners, boxes_overlap, point_segment_distance,
                                     project_to_polyline, segments_intersect)


# -- brute-force reference, independent of the SAT code --------------------------------

def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _ref_seg_intersect(p1, p2, q1, q2) -> bool:
    # Parametric solve; collinear pairs handled by overlap of their 1D projections.
    r = (p2[0] - p1[0], p2[1] - p1[1])
    s = (q2[0] - q1[0], q2[1] - q1[1])
    denom = r[0] * s[1] - r[1] * s[0]
    qp = (q1[0] - p1[0], q1[1] - p1[1])
    if abs(denom) < 1e-12:
        if abs(qp[0] * r[1] - qp[1] * r[0]) > 1e-12:
            return False  # parallel, not collinear
        rr = r[0] ** 2 + r[1] ** 2
        t0 = (qp[0] * r[0] + qp[1] * r[1]) / rr
        t1 = t0 + (s[0] * r[0] + s[1] * r[1]) / rr
        return max(t0, t1) >= 0 and min(t0, t1) <= 1
    t = (qp[0] * s[1] - qp[1] * s[0]) / denom
    u = (qp[0] * r[1] - qp[1] * r[0]) / denom
    return 0 <= t <= 1 and 0 <= u <= 1


def _inside_convex(poly, p) -> bool:
    signs = [_cross(poly[i], poly[(i + 1) % 4], p) for i in range(4)]
    return all(v >= -1e-12 for v in signs) or all(v <= 1e-12 for v in signs)


def _ref_overlap(a, b) -> bool:
    ca, cb = box_corners(np.array([a]))[0], box_corners(np.array([b]))[0]
    if any(_inside_convex(cb, p) for p in ca) or any(_inside_convex(ca, p) for p in cb):
        return True
    return any(_ref_seg_intersect(ca[i], ca[(i + 1) % 4], cb[j], cb[(j + 1) % 4])
               for i in range(4) for j in range(4))


# -- box_corners -------------------------------------------------------------------------

def test_box_corners_axis_aligned_and_rotated():
    c = box_corners(np.array([[1.0, 2.0, 0.0, 4.0, 2.0]]))
    assert c.shape == (1, 4, 2)
    np.testing.assert_allclose(c[0], [[3, 3], [-1, 3], [-1, 1], [3, 1]])
    c = box_corners(np.array([[0.0, 0.0, math.pi / 2, 4.0, 2.0]]))
    # Heading north: the front-left corner is north-west.
    np.testing.assert_allclose(c[0], [[-1, 2], [-1, -2], [1, -2], [1, 2]], atol=1e-12)


# -- boxes_overlap -----------------------------------------------------------------------

def test_overlap_simple_cases():
    ego = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
    others = np.array([
        [3.0, 0.0, 0.0, 4.0, 2.0],  # overlapping ahead
        [4.0, 0.0, 0.0, 4.0, 2.0],  # touching bumper to bumper
        [4.01, 0.0, 0.0, 4.0, 2.0],  # just separated
        [0.0, 2.0, 0.0, 4.0, 2.0],  # touching side by side
        [0.0, 2.5, 0.0, 4.0, 2.0],  # separated sideways
        [100.0, 100.0, 0.3, 4.0, 2.0],  # far away (prefilter)
    ])
    assert boxes_overlap(ego, others).tolist() == [True, True, False, True, False, False]


def test_overlap_rotated_corner_cases():
    ego = np.array([0.0, 0.0, 0.0, 2.0, 2.0])
    # A diamond (square rotated 45 deg): its corner reaches sqrt(2) from its centre.
    r = math.sqrt(2.0)
    diamond_gap = np.array([[1.0 + r + 0.01, 0.0, math.pi / 4, 2.0, 2.0]])
    diamond_hit = np.array([[1.0 + r - 0.01, 0.0, math.pi / 4, 2.0, 2.0]])
    assert not boxes_overlap(ego, diamond_gap)[0]
    assert boxes_overlap(ego, diamond_hit)[0]
    # The bounding circles overlap but the boxes do not: the circle prefilter passes and
    # the SAT must reject (the other's x half-extent is cos 0.1 + sin 0.1 = 1.095 m).
    gap = np.array([[2.1, 0.8, 0.1, 2.0, 2.0]])
    assert np.hypot(2.1, 0.8) < 2 * math.sqrt(2.0)
    assert not boxes_overlap(ego, gap)[0] and not _ref_overlap(ego, gap[0])
    # A thin long box crossing the ego without containing any of its corners.
    cross = np.array([[0.0, 0.0, math.pi / 2, 10.0, 0.2]])
    assert boxes_overlap(ego, cross)[0]


def test_overlap_empty_and_shape():
    ego = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
    assert boxes_overlap(ego, np.zeros((0, 5))).shape == (0,)
    out = boxes_overlap(ego, np.array([[50.0, 0, 0, 4, 2], [60.0, 0, 0, 4, 2]]))
    assert out.dtype == bool and out.shape == (2,) and not out.any()


def test_overlap_matches_brute_force_on_random_pairs():
    rng = np.random.default_rng(0)
    n = 500
    a = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(0.5, 5, n), rng.uniform(0.3, 3, n)])
    b = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(0.5, 5, n), rng.uniform(0.3, 3, n)])
    got = np.array([boxes_overlap(a[i], b[i:i + 1])[0] for i in range(n)])
    want = np.array([_ref_overlap(a[i], b[i]) for i in range(n)])
    assert 0.2 < want.mean() < 0.9  # both outcomes well represented
    np.testing.assert_array_equal(got, want)
    # The same answers when one box is tested against all others at once.
    many = boxes_overlap(a[0], b)
    np.testing.assert_array_equal(many, [_ref_overlap(a[0], b[j]) for j in range(n)])


# -- segments ----------------------------------------------------------------------------

@pytest.mark.parametrize("p1,p2,q1,q2,want", [
    ((0, 0), (2, 2), (0, 2), (2, 0), True),  # proper crossing
    ((0, 0), (2, 0), (2, 0), (3, 1), True),  # shared endpoint
    ((0, 0), (2, 0), (1, 0), (1, 5), True),  # T-junction touch
    ((0, 0), (2, 0), (1, 1), (3, 1), False),  # parallel
    ((0, 0), (2, 0), (1, 0), (3, 0), True),  # collinear overlapping
    ((0, 0), (1, 0), (2, 0), (3, 0), False),  # collinear disjoint
    ((0, 0), (1, 1), (2, 0), (1.5, 0.4), False),  # would cross only if extended
])
def test_segments_intersect(p1, p2, q1, q2, want):
    assert segments_intersect(p1, p2, q1, q2) is want
    assert segments_intersect(q1, q2, p1, p2) is want


def test_segments_intersect_random_against_reference():
    rng = np.random.default_rng(1)
    for _ in range(300):
        p1, p2, q1, q2 = rng.uniform(-2, 2, (4, 2))
        assert segments_intersect(p1, p2, q1, q2) == _ref_seg_intersect(p1, p2, q1, q2)


def test_point_segment_distance():
    assert point_segment_distance((1, 2), (0, 0), (4, 0)) == pytest.approx(2.0)
    assert point_segment_distance((7, 4), (0, 0), (4, 0)) == pytest.approx(5.0)
    assert point_segment_distance((1, 1), (0, 0), (0, 0)) == pytest.approx(math.sqrt(2))


# -- polyline projection -----------------------------------------------------------------

def _l_polyline():
    # East 10 m, then north 10 m.
    pts = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [10.0, 5.0], [10.0, 10.0]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return pts, s


def test_project_left_right_and_index():
    pts, s = _l_polyline()
    s_proj, lat, dist, i = project_to_polyline(pts, s, np.array([3.0, 1.5]), 0, 4)
    assert (s_proj, lat, dist, i) == pytest.approx((3.0, 1.5, 1.5, 0))
    s_proj, lat, dist, i = project_to_polyline(pts, s, np.array([11.0, 7.0]), 0, 4)
    # Heading north, east is to the right.
    assert (s_proj, lat, dist, i) == pytest.approx((17.0, -1.0, 1.0, 3))


def test_project_window_limits_segments():
    pts, s = _l_polyline()
    p = np.array([9.0, 8.0])  # near the north leg
    assert project_to_polyline(pts, s, p, 0, 4)[3] == 3
    s_proj, lat, dist, i = project_to_polyline(pts, s, p, 0, 2)  # east leg only
    assert i == 1 and s_proj == pytest.approx(9.0) and dist == pytest.approx(8.0) and lat > 0


def test_project_clamps_at_ends():
    pts, s = _l_polyline()
    # Clamped projections: the distance includes the overshoot, the lateral offset does not.
    s_proj, lat, dist, i = project_to_polyline(pts, s, np.array([-3.0, 0.5]), 0, 4)
    assert (s_proj, lat, i) == pytest.approx((0.0, 0.5, 0)) and dist == pytest.approx(math.hypot(3, 0.5))
    s_proj, lat, dist, i = project_to_polyline(pts, s, np.array([9.0, 12.0]), 0, 4)
    assert (s_proj, lat, i) == pytest.approx((20.0, 1.0, 3)) and dist == pytest.approx(math.hypot(1, 2))


@pytest.mark.parametrize("n", [0, 1, 7, 32, 200])
def test_overlapping_indices_agrees_with_boxes_overlap(n):
    from bevkit.metrics.geometry import overlapping_indices

    rng = np.random.default_rng(n)
    for _ in range(40):
        box = (rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi), 4.9, 2.1)
        others = np.column_stack([rng.uniform(-8, 8, n), rng.uniform(-8, 8, n), rng.uniform(-np.pi, np.pi, n),
                                  rng.uniform(0.5, 12, n), rng.uniform(0.5, 2.6, n), rng.uniform(0, 10, n)])
        expected = np.flatnonzero(boxes_overlap(np.array(box), others[:, :5])).tolist()
        assert overlapping_indices(box, others) == expected
