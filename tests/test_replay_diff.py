"""The re-run diff compares rotations as rotations: q and -q are the same one."""

import numpy as np
from scipy.spatial.transform import Rotation

from ballpit.log import types as t
from ballpit.replay.diff import diff_topic, rotation_angles_deg


def test_a_small_turn_with_the_sign_flipped_reads_as_the_turn():
    q = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_quat()
    turned = -(Rotation.from_euler("z", 1.79, degrees=True) * Rotation.from_quat(q)).as_quat()  # -q': same rotation as q'
    diff = diff_topic("/grasp/pose", [t.Pose([0.5, 0, 0.1], q)], [t.Pose([0.5, 0, 0.1], turned)])
    assert not diff.identical
    assert "quaternion max |diff|" not in diff.summary()  # it was "1.97" for this 1.79-degree turn
    assert abs(diff.max_deg["quaternion"] - 1.79) < 1e-6 and abs(diff.pose_deg - 1.79) < 1e-6
    assert "quaternion rotated up to 1.79 deg" in diff.summary()


def test_candidates_rotations_and_positions_are_told_apart():
    rng = np.random.default_rng(0)
    quats = Rotation.random(4, random_state=1).as_quat()
    positions = rng.normal(size=(4, 3))
    old = t.PoseSet("grasp", positions, quats, {"energy": np.arange(4.0)})
    new = t.PoseSet("grasp", positions + [0.001, 0, 0], -quats, {"energy": np.arange(4.0)})
    diff = diff_topic("/grasp/candidates", [old], [new])
    assert diff.max_deg["quaternions"] < 1e-6  # only the signs flipped
    assert abs(diff.max_abs["positions"] - 0.001) < 1e-12
    np.testing.assert_allclose(rotation_angles_deg(quats, -quats), 0.0, atol=1e-6)
