"""experiments/residual_headroom.py: the demo action's gap to the base's, against the residual's bound."""

import numpy as np
import pytest
from experiment_modules import load_experiment


def test_gaps_against_the_bound_by_hand():
    headroom = load_experiment("residual_headroom").headroom
    a_base = np.zeros((4, 10))
    a_demo = np.zeros((4, 10))
    a_demo[0, 0] = 0.05  # inside the bound 0.1
    a_demo[1, 1] = -0.3  # outside, on a position axis
    a_demo[2, 5] = 0.5  # outside, but on a constant rotation entry the residual does not move
    a_demo[3, 9] = 2.0  # the gripper, which the residual does not move either
    episode = np.array([0, 0, 1, 1])
    residual_dims = [0, 1, 2, 3, 4, 6, 7]
    mm = np.array([100.0, 200.0, 300.0])
    row = headroom(a_demo, a_base, episode, mm, residual_dims, action_scale=0.1)

    assert row["frames"] == 4 and row["episodes"] == 2
    assert row["parts"]["pos"]["within_bound"] == pytest.approx(11 / 12)
    assert row["parts"]["rot_constant"]["within_bound"] == pytest.approx(7 / 8)
    assert row["parts"]["grip"]["within_bound"] == pytest.approx(3 / 4)
    assert row["parts"]["rot_moving"]["within_bound"] == 1.0
    # Only frame 1's gap exceeds the bound on a dimension the residual moves.
    assert row["frames_within_bound_on_residual_dims"] == pytest.approx(3 / 4)
    assert row["position_gap_mm"]["mean"] == pytest.approx((0.05 * 100 + 0.3 * 200) / 4)
    assert row["position_bound_mm_per_axis"] == pytest.approx([10.0, 20.0, 30.0])
    # Frames 0 and 2 open their episodes (tenth 0), frames 1 and 3 close them (tenth 9).
    assert row["position_gap_mm_by_tenth"][0] == pytest.approx(2.5)
    assert row["position_gap_mm_by_tenth"][9] == pytest.approx(30.0)
    assert row["within_bound_by_tenth"][0] == 1.0 and row["within_bound_by_tenth"][9] == 0.5
    assert row["within_bound_by_tenth"][1:9] == [None] * 8


def test_rotation_gap_is_the_angle_between_the_targets():
    from lerobot_korr.envs.rotations import rot6d_from_matrix, yaw_matrix

    gap = load_experiment("residual_headroom").rotation_gap_deg
    a = np.zeros((2, 10))
    b = np.zeros((2, 10))
    a[:, 3:9] = rot6d_from_matrix(yaw_matrix(0.0))
    b[0, 3:9] = rot6d_from_matrix(yaw_matrix(np.radians(30.0)))
    b[1, 3:9] = 2.0 * rot6d_from_matrix(yaw_matrix(0.0))  # unnormalized columns: the same rotation
    assert gap(a, b) == pytest.approx([30.0, 0.0], abs=1e-6)
