import math

import numpy as np
import pytest

from bevkit.data.augment import PoseShift, move_points, move_vectors


def test_moving_the_ego_moves_points_the_other_way():
    pts = np.array([[[10.0, 1.0], [0.0, 0.0]]])  # (B=1, 2, 2)
    # an ego 1 m to the left sees a point 1 m left of the old ego straight ahead
    assert move_points(pts, np.array([1.0]), np.array([0.0]))[0].tolist() == [[10.0, 0.0], [0.0, -1.0]]
    # turned 90 deg left, what was ahead is on its right
    out = move_points(np.array([[[5.0, 0.0]]]), np.array([0.0]), np.array([math.pi / 2]))
    assert out[0, 0] == pytest.approx([0.0, -5.0], abs=1e-9)


def test_vectors_turn_with_the_ego_and_stay_wrapped():
    v = np.array([[[0.0, 0.0, 3.0, 7.0, 2.0, 4.0]]])  # x, y, yaw, speed, width, length
    out = move_vectors(v, np.array([0.0]), np.array([-0.5]))
    assert out[0, 0, 2] == pytest.approx(3.5 - 2 * math.pi)
    assert out[0, 0, 3:].tolist() == [7.0, 2.0, 4.0]  # speed and size stay


def test_draws_respect_the_limits_and_share():
    aug = PoseShift(shift=0.8, turn=4.0, share=0.5, seed=3)
    dy, dyaw = aug.draw(np.arange(4000))
    assert np.abs(dy).max() <= 0.8 and np.abs(dyaw).max() <= math.radians(4.0)
    assert 0.45 < np.mean(dy != 0) < 0.55
    assert np.array_equal(aug.draw(np.arange(4000))[0], dy)  # the same batch, the same draw
    assert not np.array_equal(aug.draw(np.arange(1, 4001))[0], dy)
    with pytest.raises(ValueError):
        PoseShift(share=1.5)
