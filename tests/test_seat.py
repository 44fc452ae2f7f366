"""Seating the chosen grasp along its approach axis (`ballpit.pipeline.grasping.seat`)."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from ballpit.pipeline.grasping.config import FeasibilityConfig, SeatConfig
from ballpit.pipeline.grasping.seat import facing_surface, seat

# The rules on the points past the tips off: these scenes' bars are dense (4000 points) and start
# ahead of the fingertips, which the rules refuse until the seat has moved them back; these tests are of the
# seat's collision stop and its cap.
GRIPPER = FeasibilityConfig(max_points_beyond=None, max_fraction_beyond=None)
SEAT = SeatConfig()
RADIUS = 0.005


def _top_down(x: float = 0.5, y: float = 0.0, yaw: float = 0.0, height: float = 0.15) -> np.ndarray:
    """world_from_grasp approaching straight down (grasp z = world -z) at `height` above the floor."""
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.diag([1.0, -1.0, -1.0])
    pose[:3, 3] = [x, y, height]
    return pose


def _scene(centre_z: float, pose: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
    """A round bar along the grasp frame's x (across the fingers' width, the closing direction
    across it: a mug handle's top bar), its axis at grasp-frame z `centre_z`, plus `extra` points
    (grasp frame), in the world; and a patch of the container's foot on the floor, well clear of
    the gripper (the floor estimate is the cloud's lowest point)."""
    rng = np.random.default_rng(0)
    phi, x = rng.uniform(0, 2 * np.pi, 4000), rng.uniform(-0.03, 0.03, 4000)
    local = np.column_stack([x, RADIUS * np.cos(phi), centre_z + RADIUS * np.sin(phi)])
    if extra is not None:
        local = np.vstack([local, extra])
    world = local @ pose[:3, :3].T + pose[:3, 3]
    foot = pose[:3, 3] + np.array([0.2, 0.0, 0.0]) @ pose[:3, :3].T * [1, 1, 0] + np.array([0.0, 0.0, -pose[2, 3]])
    return np.vstack([world, foot + rng.uniform(-0.01, 0.01, (50, 3)) * [1, 1, 0]])


def _seat(cloud: np.ndarray, pose: np.ndarray, config: SeatConfig = SEAT) -> float:
    c = torch.from_numpy(cloud.astype(np.float64))
    return seat(c, torch.from_numpy(pose[:3, :3].copy()), torch.from_numpy(pose[:3, 3].copy()), config, GRIPPER)


def _surface(cloud: np.ndarray, pose: np.ndarray) -> float:
    r, t = torch.from_numpy(pose[None, :3, :3].copy()), torch.from_numpy(pose[None, :3, 3].copy())
    return float(facing_surface(torch.from_numpy(cloud), r, t, SEAT, GRIPPER)[0])


def test_a_grasp_short_of_the_bar_is_advanced_until_its_top_face_lies_at_the_target():
    pose = _top_down()
    cloud = _scene(0.015, pose)  # the bar's centre 15 mm ahead of the grasp origin, its top face at +10 mm
    assert _surface(cloud, pose) == pytest.approx(0.010, abs=1e-4)
    advance = _seat(cloud, pose)
    assert advance == pytest.approx(_surface(cloud, pose) - SEAT.surface_z, abs=1e-9)
    # Moved by it, the grasp is seated: the face lies at the target, and seating again does nothing.
    seated = pose.copy()
    seated[:3, 3] += advance * pose[:3, 2]
    assert _surface(cloud, seated) == pytest.approx(SEAT.surface_z, abs=1e-9)
    assert _seat(cloud, seated) == 0.0


def test_a_grasp_that_covers_the_bar_is_left_exactly_as_it_is():
    pose = _top_down()
    for centre in (0.0, 0.004, -0.01):
        assert _seat(_scene(centre, pose), pose) == 0.0
    far = _scene(0.2, pose)  # nothing between the fingers: nothing to seat on
    assert np.isnan(_surface(far, pose)) and _seat(far, pose) == 0.0
    assert _seat(_scene(0.015, pose), pose, SEAT.model_copy(update={"enabled": False})) == 0.0


def test_the_advance_is_capped_and_stops_before_a_finger_would_hit_the_cloud():
    pose = _top_down()
    capped = SEAT.model_copy(update={"max_advance": 0.005})
    assert _seat(_scene(0.012, pose), pose, capped) == pytest.approx(0.005)  # 11 mm wanted
    # A ledge just ahead of one fingertip (finger |y| in [40, 66] mm, z up to 14 mm): advancing 6 mm
    # or more puts it inside the finger, so the largest feasible advance in 1 mm steps is 5 mm.
    g = np.meshgrid(np.linspace(-0.008, 0.008, 9), np.linspace(0.045, 0.06, 8))
    ledge = np.column_stack([g[0].ravel(), g[1].ravel(), np.full(g[0].size, 0.020)])
    assert _seat(_scene(0.015, pose, ledge), pose) == pytest.approx(0.005)


@settings(max_examples=30, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(0.35, 0.7), st.floats(-0.3, 0.3), st.floats(-0.01, 0.03))
def test_the_advance_is_what_the_rule_says_wherever_the_grasp_is(yaw, x, y, centre):
    """Any top-down grasp over a bar `centre` ahead of its origin: no advance while the bar's face
    is at or behind `max_surface_z` or beyond the fingertips (nothing between the fingers), else
    the face moved to `surface_z`, at most `max_advance`."""
    pose = _top_down(x, y, yaw)
    face = centre - RADIUS
    tip = GRIPPER.between_z[1]
    seated = SEAT.max_surface_z < face < tip
    expected = min(face - SEAT.surface_z, SEAT.max_advance) if seated else 0.0
    got = _seat(_scene(centre, pose), pose)
    # The sampled face is within 0.1 mm of the true one: away from the edges of the rule, exact.
    if min(abs(face - SEAT.max_surface_z), abs(face - tip)) > 2e-4:
        assert got == pytest.approx(expected, abs=2e-4)


def test_a_target_ahead_of_the_trigger_is_refused():
    with pytest.raises(ValidationError, match="seat.surface_z"):
        SeatConfig(max_surface_z=-0.005, surface_z=0.0)
