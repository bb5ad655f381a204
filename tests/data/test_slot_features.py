import numpy as np
import pytest

from bevkit.data.carformer import SampleConfig
from bevkit.data.slot_features import MAX_SLOT_SPEED, VELOCITY_SCALE, slot_velocity

GRID = (0.8, 0.5, 40.0)  # the ego at grid (y 0.8, x 0.5); one grid unit is 40 m


def slots_at(points):
    """Ego-frame (x forward, y left) [m] points -> slots (K, 6) whose last 4 numbers place them."""
    ego_y, ego_x, m = GRID
    s = np.zeros((len(points), 6))
    for k, (x, y) in enumerate(points):
        s[k, -4:] = ego_y - x / m, ego_x - y / m, 0.05, 0.05
    return s


def pose(t, x, y, yaw):
    return np.array([t, x, y, yaw])


def test_a_standing_vehicle_reads_zero_while_the_ego_drives_and_one_keeping_pace_reads_the_egos_speed():
    # the ego drives 5 m north-east in 0.5 s: a standing car 20 m ahead comes 5 m nearer
    yaw = np.pi / 4
    before, now = pose(1.0, 0.0, 0.0, yaw), pose(1.5, 5 * np.cos(yaw), 5 * np.sin(yaw), yaw)
    v = slot_velocity(slots_at([(15, 0), (20, 3)]), slots_at([(20, 0), (20, 3)]), now, before, GRID)
    assert np.allclose(v[0], [0, 0, 1], atol=1e-6)
    assert np.allclose(v[1, :2] / VELOCITY_SCALE, [10, 0], atol=1e-6) and v[1, 2] == 1  # it kept its gap


def test_the_egos_turn_is_taken_out_and_a_frame_paired_with_itself_reads_zero():
    # the ego turns 0.3 rad left on the spot: a standing car 10 m ahead now lies to its right
    before, now = pose(0.0, 2.0, 1.0, 0.1), pose(0.5, 2.0, 1.0, 0.4)
    there = [(10 * np.cos(-0.3), 10 * np.sin(-0.3))]
    assert np.allclose(slot_velocity(slots_at(there), slots_at([(10, 0)]), now, before, GRID), [0, 0, 1], atol=1e-6)
    s = slots_at([(10, 0)])
    assert np.all(slot_velocity(s, s, now, now, GRID) == 0)  # no time passed: not known
    # batched: frames (N, K, D) with poses (N, 4)
    many = slot_velocity(np.stack([s, s]), np.stack([s, s]), np.stack([now, now]), np.stack([before, now]), GRID)
    assert many.shape == (2, 1, 3) and np.all(many[1] == 0) and many[0, 0, 2] == 1


def test_a_slot_that_jumps_or_holds_no_single_vehicle_has_no_known_velocity():
    before, now = pose(0.0, 0.0, 0.0, 0.0), pose(0.5, 0.0, 0.0, 0.0)
    jump = 0.5 * MAX_SLOT_SPEED + 1  # [m] in 0.5 s: its colour went to another vehicle
    assert np.all(slot_velocity(slots_at([(jump, 0)]), slots_at([(0, 0)]), now, before, GRID) == 0)
    wide = slots_at([(10, 0)])
    wide[0, -2:] = 0.3  # attends over much of the view: background
    for a, b in ((wide, slots_at([(10, 0)])), (slots_at([(10, 0)]), wide)):
        assert np.all(slot_velocity(a, b, now, before, GRID) == 0)


def test_a_slot_without_a_known_velocity_can_take_the_nearest_object_slot_before():
    before, now = pose(0.0, 0.0, 0.0, 0.0), pose(0.5, 4.0, 0.0, 0.0)  # the ego drove 8 m/s
    # slot 0 held nothing a frame before (it has just settled on the car 10 m ahead, driving 6
    # m/s, that slot 1 held 4 m further back, before it jumped away); slot 2 keeps a standing car;
    # slot 3 settled on a car far from any before
    wide = slots_at([(0, 0)])[0]
    wide[-2:] = 0.3
    was = np.stack([wide, slots_at([(11, 0)])[0], slots_at([(20, -3)])[0], wide])
    now_slots = slots_at([(10, 0), (-30, 5), (16, -3), (9, 15)])
    plain = slot_velocity(now_slots, was, now, before, GRID)
    assert plain[0, 2] == 0 and plain[3, 2] == 0 and np.allclose(plain[2], [0, 0, 1], atol=1e-6)
    v = slot_velocity(now_slots, was, now, before, GRID, match=True)
    assert np.allclose(v[0, :2] / VELOCITY_SCALE, [6, 0], atol=1e-6) and v[0, 2] == 1
    assert np.allclose(v[2], plain[2]) and np.array_equal(v[1], plain[1])  # known ones keep their own
    assert np.all(v[3] == 0)  # nearest before is 15 m off in 0.5 s: faster than MAX_SLOT_SPEED
    assert np.all(slot_velocity(now_slots, was, before, before, GRID, match=True) == 0)  # no time passed


def test_slot_grid_is_checked():
    with pytest.raises(ValueError, match="slot_grid"):
        SampleConfig(representation="slots", slot_grid=(0.8, 0.5))
    with pytest.raises(ValueError, match="slot_grid"):
        SampleConfig(representation="attributes", slot_grid=GRID)
    with pytest.raises(ValueError, match="velocity_match"):
        SampleConfig(representation="slots", velocity_match=True)


def test_object_vectors_read_off_slots_come_nearest_first_with_speed_heading_and_box_size():
    from bevkit.data.slot_features import slot_object_vectors
    # a car 12 m ahead driving 6 m/s to the left-forward, one standing 5 m behind-right, one
    # holding no single vehicle, one 60 m off (outside the radius)
    s = slots_at([(12, 0), (-5, -2), (3, 0), (60, 0)])
    s[2, -2:] = 0.3
    v = np.zeros((4, 3))
    v[0] = 6 * np.cos(0.5) * VELOCITY_SCALE, 6 * np.sin(0.5) * VELOCITY_SCALE, 1
    v[1, 2] = 1
    vec, count = slot_object_vectors(s[None], v[None], GRID, max_objects=3, radius=50.0)
    assert vec.shape == (1, 3, 6) and count.tolist() == [2]
    near, ahead, pad = vec[0]
    assert np.allclose(near[:4], [-5, -2, 0, 0], atol=1e-4)  # standing: no heading
    assert np.allclose(ahead[:4], [12, 0, 0.5, 6], atol=1e-4)
    side = 0.05 * GRID[2] * np.sqrt(12)  # [m] a box whose spread is the slot's
    assert np.allclose(ahead[4:], [side, side], atol=1e-4) and np.all(pad == 0)
    slow = v.copy()
    slow[0, :2] *= 0.1  # 0.6 m/s: too slow to read a heading off
    assert slot_object_vectors(s[None], slow[None], GRID, 3, 50.0)[0][0, 1, 2] == 0


def test_object_slots_is_checked():
    with pytest.raises(ValueError, match="object_slots"):
        SampleConfig(representation="slots", slot_grid=GRID, object_slots="col32")
    with pytest.raises(ValueError, match="object_slots"):
        SampleConfig(representation="attributes", object_slots="col32")
    assert SampleConfig(representation="attributes", slot_grid=GRID, object_slots="col32").object_slots == "col32"


def test_object_slots_on_one_vehicle_give_one_object_vector():
    from bevkit.data.slot_features import DUPLICATE_GAP, slot_object_vectors
    # a vehicle 8 m ahead held by three slots, a second 5 m behind it
    s = slots_at([(13, 0), (8, 0), (8 + 0.5 * DUPLICATE_GAP, 0.1), (8, 0)])
    vec, count = slot_object_vectors(s[None], np.zeros((1, 4, 3)), GRID, max_objects=4, radius=50.0)
    assert count.tolist() == [2]
    assert np.allclose(vec[0, :2, 0], [8, 13], atol=1e-4)
