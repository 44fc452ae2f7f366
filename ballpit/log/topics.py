"""Topic names of the episode log: the one place they are spelled.

Topic names are public interface (the README's table is generated from `TOPICS`). Per-camera
and per-stage topics are patterns with one `{name}` part; use the helper functions to build them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ballpit.log import types as t


@dataclass(frozen=True)
class Topic:
    pattern: str
    value_type: type
    description: str

    def matches(self, topic: str) -> bool:
        regex = "^" + re.escape(self.pattern).replace(re.escape("{name}"), "[^/]+") + "$"
        return re.match(regex, topic) is not None


TOPICS: tuple[Topic, ...] = (
    Topic("/camera/{name}/rgb", t.Image, "RGB image of a camera (rgb8)"),
    Topic("/camera/{name}/depth", t.Image, "metric depth in metres (32FC1, NaN where nothing was hit)"),
    Topic("/camera/{name}/calibration", t.CameraIntrinsics, "pinhole intrinsics (depth range in channel metadata)"),
    Topic("/camera/{name}/gt_mask", t.Mask, "simulator instance mask: ground truth, never read by the pipeline"),
    Topic("/tf", t.Transforms, "frames: world_from_camera/<name> (optical), world_from_object, balls, robot links"),
    Topic("/perception/{name}/detections", t.Detections, "boxes with label, score and prompt"),
    Topic("/perception/{name}/mask", t.Mask, "predicted mask of the container"),
    Topic("/perception/{name}/cloud", t.PointCloud, "one camera's cropped cloud (world frame)"),
    Topic("/perception/cloud", t.PointCloud, "merged partial cloud of the container (world frame)"),
    Topic("/perception/sample", t.PointCloud, "the fixed-size sample of the merged cloud handed to grasping"),
    Topic("/perception/outliers", t.Tensor, "per camera: mask points, outliers removed, points cropped, kept, crop box"),
    Topic("/perception/quality", t.Tensor, "against the ground truth: mask_iou (per camera), cloud_precision, cloud_coverage"),
    Topic("/held/{name}/rgb", t.Image, "the second look (`held.enabled`): a camera's RGB image once the container is lifted"),
    Topic("/held/{name}/depth", t.Image, "the second look: metric depth in metres (32FC1, NaN where nothing was hit)"),
    Topic("/held/{name}/calibration", t.CameraIntrinsics, "the second look: pinhole intrinsics"),
    Topic("/held/cloud", t.PointCloud, "the second look's points of the held container: depth above the floor, near the hand, off the robot's own surface (world frame)"),
    Topic("/held/motion", t.Pose, "the held container's motion since the first look as the second look measured it (a world transform; the rigid carry with the hand where not trusted)"),
    Topic("/held/hand", t.Pose, "world_from_hand (panda_hand) at the second look, by the measured joints"),
    Topic("/held/closed_hand", t.Pose, "world_from_hand (panda_hand) when the fingers had closed, by the measured joints"),
    Topic("/held/estimate", t.Tensor, "the second look's registration: ok (1: trusted), fitness, rmse_m, points; turn_deg and moved_m: the container's move in the hand beyond the rigid carry (its turn about the approach axis, its centre's distance from the rigid carry's)"),
    Topic("/repour/plan", t.JointTrajectory, "the pour re-planned for the held container as the second look measured it"),
    Topic("/repour/keyframes", t.PoseSet, "Cartesian keyframes of the re-planned pour"),
    Topic("/repour/diagnostics", t.Tensor, "per re-planned sample: IK position_error_mm, rotation_error_deg, manipulability"),
    Topic("/repour/events", t.Event, "the re-planned pour's own events (IK not converged, pour variant, ...)"),
    Topic("/grasp/query_points", t.PointCloud, "query points in the gripper frame"),
    Topic("/grasp/candidates", t.PoseSet, "each grasp candidate's result (world_from_grasp: its best feasible pose, else its last) with its energy, iteration, open-gripper verdict, the choice rules' verdict (`choice_ok`, with a rule set), the chosen mark, and for the chosen one its seat (`seat_advance`) and its turn into line with what its pads pinch (`align_turn`, rad) with that part's slope from level (`align_slope`, rad; NaN: nothing with a direction between the pads)"),
    Topic("/grasp/initial_candidates", t.PoseSet, "the candidates' random initial poses"),
    Topic("/grasp/energies", t.Tensor, "energy of every candidate at every iteration (iterations x candidates)"),
    Topic("/grasp/descriptors", t.Tensor, "descriptors at the chosen pose's query points"),
    Topic("/grasp/target_descriptors", t.Tensor, "demo-mean target descriptors"),
    Topic("/grasp/pose", t.Pose, "chosen grasp pose: world_from_grasp (hand axes, origin between the fingertips)"),
    Topic("/grasp/ground_truth", t.PoseSet, "ground-truth handle grasp frames of the container, each with its symmetric twin (a basket's along its whole arch, its top's first)"),
    Topic("/demo/grasp_object", t.Pose, "a demonstration's grasp in the object frame (frame_id: the instance)"),
    Topic("/kinematics/plan", t.JointTrajectory, "planned joint trajectory"),
    Topic("/kinematics/keyframes", t.PoseSet, "Cartesian keyframes of the plan"),
    Topic("/kinematics/diagnostics", t.Tensor, "per plan sample: IK position_error_mm, rotation_error_deg, manipulability"),
    Topic("/robot/joint_command", t.JointTrajectory, "commanded joints at sim rate, in blocks"),
    Topic("/robot/joint_state", t.JointTrajectory, "measured joint positions, velocities, efforts at sim rate, in blocks"),
    Topic("/robot/initial_state", t.JointState, "joint state at the start of the episode"),
    Topic("/planner/state", t.PlannerTransition, "pour state machine transitions with reasons"),
    Topic("/events", t.Event, "IK not converged, joint limit, singularity, unexpected contact..."),
    Topic("/sim/contacts", t.ContactSet, "ground-truth contacts of the robot's links (`body_a`) with the container, the floor and the ball pit (`body_b`: container, floor, ball_pit), at each look where any touch"),
    Topic("/sim/objects", t.Transforms, "ground-truth poses of the container and the balls"),
    Topic("/stage/{name}", t.StageRecord, "stage record: config, inputs digest, wall time, status"),
    Topic("/episode/final_state", t.Transforms, "poses of the container and the balls at the end"),
    Topic("/episode/outcome", t.EpisodeOutcome, "success, balls in the pit, failure mode"),
)

TF = "/tf"
PERCEPTION_CLOUD = "/perception/cloud"
PERCEPTION_QUALITY = "/perception/quality"
PERCEPTION_SAMPLE = "/perception/sample"
PERCEPTION_OUTLIERS = "/perception/outliers"
HELD_CLOUD = "/held/cloud"
HELD_MOTION = "/held/motion"
HELD_HAND = "/held/hand"
HELD_CLOSED_HAND = "/held/closed_hand"
HELD_ESTIMATE = "/held/estimate"
REPOUR_PLAN = "/repour/plan"
REPOUR_KEYFRAMES = "/repour/keyframes"
REPOUR_DIAGNOSTICS = "/repour/diagnostics"
REPOUR_EVENTS = "/repour/events"
GRASP_QUERY_POINTS = "/grasp/query_points"
GRASP_CANDIDATES = "/grasp/candidates"
GRASP_INITIAL_CANDIDATES = "/grasp/initial_candidates"
GRASP_ENERGIES = "/grasp/energies"
GRASP_DESCRIPTORS = "/grasp/descriptors"
GRASP_TARGET_DESCRIPTORS = "/grasp/target_descriptors"
GRASP_POSE = "/grasp/pose"
GRASP_GROUND_TRUTH = "/grasp/ground_truth"
DEMO_GRASP_OBJECT = "/demo/grasp_object"
KINEMATICS_PLAN = "/kinematics/plan"
KINEMATICS_KEYFRAMES = "/kinematics/keyframes"
KINEMATICS_DIAGNOSTICS = "/kinematics/diagnostics"
JOINT_COMMAND = "/robot/joint_command"
JOINT_STATE = "/robot/joint_state"
INITIAL_STATE = "/robot/initial_state"
PLANNER_STATE = "/planner/state"
EVENTS = "/events"
CONTACTS = "/sim/contacts"
OBJECTS = "/sim/objects"
FINAL_STATE = "/episode/final_state"
OUTCOME = "/episode/outcome"


# A look is one capture of every camera: "camera", the first (before the stages run), and
# "held", the second look once the container is lifted (`held.enabled`).
LOOKS = ("camera", "held")


def camera_rgb(camera: str, look: str = "camera") -> str:
    return f"/{look}/{camera}/rgb"


def camera_depth(camera: str, look: str = "camera") -> str:
    return f"/{look}/{camera}/depth"


def camera_calibration(camera: str, look: str = "camera") -> str:
    return f"/{look}/{camera}/calibration"


def camera_gt_mask(camera: str) -> str:
    return f"/camera/{camera}/gt_mask"


def camera_frame_id(camera: str) -> str:
    return f"camera/{camera}"


def perception_detections(camera: str) -> str:
    return f"/perception/{camera}/detections"


def perception_mask(camera: str) -> str:
    return f"/perception/{camera}/mask"


def perception_camera_cloud(camera: str) -> str:
    return f"/perception/{camera}/cloud"


def stage(name: str) -> str:
    return f"/stage/{name}"


def spec_for(topic: str) -> Topic:
    """The topic's declared spec; ValueError for a topic that is not part of the format."""
    for spec in TOPICS:
        if spec.matches(topic):
            return spec
    raise ValueError(f"unknown topic {topic!r}: topics are declared in ballpit.log.topics")
