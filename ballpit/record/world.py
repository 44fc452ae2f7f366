"""The simulated pouring world: the one impure part of the system.

A `World` owns one PyBullet client (DIRECT unless `gui`), so several worlds can live in one
process. It holds the Panda of `pybullet_data` fixed at the origin, a floor, one container upright
at `container_position` with a random yaw, N balls dropped into it from random heights, and a
ball pit (a fixed bin) elsewhere. Everything random about the start is drawn up front by
`ballpit.record.scene.plan_scene` into a `Scene`, which is logged and is all that is needed to
rebuild the same world: same scene, same state, bit for bit.

A runner uses it as: `World.build(...)`, `settle()`, render cameras (`ballpit.record.cameras`),
then in closed loop `command_joints(q)` (or `command_arm(q)` / `command_gripper(...)`), `step()`,
`joint_state()`, or `follow(trajectory)` for a stretch of planned joints at once, or (the
episode runner's execution loop) `prepare_commands(...)` once, then `command_and_step(prepared, k)`
and `joint_lists()` at every step; and at the end `outcome()`. Ground truth for the log: `container_pose()`, `ball_poses()`, `gripper_contacts()`,
which cost far more than a step's commands: query them at a decimated rate.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p
import pybullet_data
import trimesh
from scipy.spatial.transform import Rotation

from ballpit.datasets import shapes
from ballpit.datasets.cache import default_cache_dir, digest, write_once
from ballpit.datasets.containers import Container
from ballpit.errors import SceneError
from ballpit.log import quaternion
from ballpit.log.types import EpisodeOutcome, JointState, JointTrajectory, Pose, PoseSet
from ballpit.pipeline.robot import ARM_JOINTS, FINGER_JOINTS, FINGER_LINKS, HAND_LINK, JOINTS, MAX_FINGER_TRAVEL, panda_urdf_path
from ballpit.record.config import WorldConfig, ball_pit_boxes, in_ball_pit
from ballpit.record.scene import Scene, plan_scene

# Bodies that are not "objects" get this coefficient; PyBullet multiplies the two of a contact.
NEUTRAL_FRICTION = 1.0
# A container tilted more than this once the world has settled has fallen over (procedural ones
# stand within a degree): an episode's scene is then invalid, and `datasets inspect` says so.
MAX_SETTLED_TILT_DEG = 20.0
# A body is at rest below these speeds (m/s, rad/s).
REST_LINEAR = 2e-3
REST_ANGULAR = 2e-2


@dataclass(frozen=True, eq=False)
class Contact:
    """One contact point between a robot link and another body (the container, the floor, the
    ball pit), in the world frame."""

    link: str
    position: np.ndarray  # on the other body
    normal: np.ndarray  # from the other body towards the robot
    normal_force: float
    distance: float


@dataclass(frozen=True, eq=False)
class PreparedCommands:
    """Joint commands for `World.command_and_step`, one row per sim step, as the simulator takes
    them: position targets (fingers clipped to their travel), velocity targets, motor forces."""

    targets: np.ndarray  # (n, 9)
    velocities: np.ndarray  # (n, 9)
    forces: list[float]


def _pose_tuple(matrix: np.ndarray) -> tuple[list[float], list[float]]:
    return matrix[:3, 3].tolist(), Rotation.from_matrix(matrix[:3, :3]).as_quat().tolist()


def tilt(pose: Pose) -> float:
    """Angle (rad) between the z axis of `pose` and the world's, from its unit quaternion
    (x, y, z, w): the rotation matrix's z-z entry is 1 - 2 (x^2 + y^2)."""
    x, y = float(pose.quaternion[0]), float(pose.quaternion[1])
    return float(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))


def _principal_frame(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments and a right-handed rotation to the principal axes."""
    moments, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return moments, axes


class World:
    """One PyBullet world (see the module docstring). Use as a context manager or `close()`."""

    def __init__(self, config: WorldConfig, container: Container, scene: Scene, cache_dir: Path | None = None):
        self.config = config
        self.container = container
        self.scene = scene
        self.client = p.connect(p.GUI if config.gui else p.DIRECT)
        self._steps = 0
        self._cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        try:
            self._setup_physics()
            self.floor = self._load_floor()
            self._load_robot()
            self.ball_pit = self._load_ball_pit()
            self.container_body, self._object_from_inertial = self._load_container()
            inverse = np.linalg.inv(self._object_from_inertial)
            self._inertial_from_object = (inverse[:3, 3], tuple(Rotation.from_matrix(inverse[:3, :3]).as_quat().tolist()))
            self.balls = [self._load_ball(pos) for pos in scene.ball_positions]
        except Exception:
            p.disconnect(self.client)
            raise

    @staticmethod
    def build(config: WorldConfig, container: Container, seed: int, cache_dir: Path | None = None) -> World:
        """The world of `container` with the random start drawn from `seed`."""
        return World(config, container, plan_scene(config, container, seed), cache_dir)

    # --- construction -------------------------------------------------------------------------

    def _setup_physics(self) -> None:
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        p.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        # Deterministic pair ordering makes the contact solver's order, hence the state, repeatable.
        p.setPhysicsEngineParameter(
            fixedTimeStep=1.0 / self.config.time_step_hz,
            numSolverIterations=self.config.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )

    def _load_floor(self) -> int:
        shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=self.client)
        # PyBullet draws no plane; a thin slab whose top is the plane stands in for it.
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=(3.0, 3.0, 0.0005), visualFramePosition=(0, 0, -0.0005),
                                     rgbaColor=(0.55, 0.55, 0.5, 1.0), physicsClientId=self.client)
        body = p.createMultiBody(0.0, shape, visual, physicsClientId=self.client)
        p.changeDynamics(body, -1, lateralFriction=NEUTRAL_FRICTION, physicsClientId=self.client)
        return body

    def _load_robot(self) -> None:
        c = self.client
        self.robot = robot = p.loadURDF(str(panda_urdf_path()), (0, 0, 0), useFixedBase=True, physicsClientId=c)
        names = {p.getJointInfo(robot, j, physicsClientId=c)[1].decode(): j
                 for j in range(p.getNumJoints(robot, physicsClientId=c))}
        links = {p.getJointInfo(robot, j, physicsClientId=c)[12].decode(): j
                 for j in range(p.getNumJoints(robot, physicsClientId=c))}
        self.arm_joints = [names[n] for n in ARM_JOINTS]
        self.finger_joints = [names[n] for n in FINGER_JOINTS]
        self.hand_link = links[HAND_LINK]
        self.link_names = {index: name for name, index in links.items()}
        infos = [p.getJointInfo(robot, j, physicsClientId=c) for j in self.arm_joints]
        self.arm_limits = np.array([(i[8], i[9]) for i in infos])
        self._arm_forces = [i[10] for i in infos]
        self._joints = self.arm_joints + self.finger_joints
        for j in range(-1, p.getNumJoints(robot, physicsClientId=c)):
            p.changeDynamics(robot, j, lateralFriction=NEUTRAL_FRICTION, physicsClientId=c)
        for j, info in zip(self.arm_joints, infos):
            p.changeDynamics(robot, j, maxJointVelocity=info[11], physicsClientId=c)
        for j, q in zip(self.arm_joints, self.config.robot_home):
            p.resetJointState(robot, j, q, physicsClientId=c)
        for j in self.finger_joints:
            p.resetJointState(robot, j, MAX_FINGER_TRAVEL, physicsClientId=c)
        self.command_arm(np.array(self.config.robot_home))
        self.open_gripper()

    def _load_ball_pit(self) -> int:
        centres, halves = ball_pit_boxes(self.config.ball_pit_size, self.config.ball_pit_wall)
        boxes = list(zip(centres.tolist(), halves.tolist()))
        kw = {
            "halfExtents": [h for _, h in boxes],
            "collisionFramePositions": [c for c, _ in boxes],
            "physicsClientId": self.client,
        }
        shape = p.createCollisionShapeArray([p.GEOM_BOX] * len(boxes), **kw)
        visual = p.createVisualShapeArray([p.GEOM_BOX] * len(boxes), visualFramePositions=kw["collisionFramePositions"],
                                          halfExtents=kw["halfExtents"], physicsClientId=self.client)
        body = p.createMultiBody(0.0, shape, visual, basePosition=self.config.ball_pit_position,
                                 physicsClientId=self.client)
        p.changeVisualShape(body, -1, rgbaColor=(0.3, 0.3, 0.35, 1.0), physicsClientId=self.client)
        p.changeDynamics(body, -1, lateralFriction=NEUTRAL_FRICTION, physicsClientId=self.client)
        return body

    def _mesh_file(self, kind: str, text: str) -> str:
        path = self._cache_dir / "meshes" / f"{kind}-{digest(text)}.obj"
        return str(write_once(path, text.encode()))

    def _container_collision_shape(self) -> int:
        """One compound of the container's pieces: box pieces as primitive boxes, the others as
        hulls, all hulls from one OBJ file (PyBullet makes a hull of each of its groups)."""
        boxes = [(piece.as_box(), piece) for piece in self.container.pieces]
        hulls = [piece.mesh() for box, piece in boxes if box is None]
        frames = [box for box, _ in boxes if box is not None]
        types = [p.GEOM_BOX] * len(frames)
        half_extents = [half.tolist() for _, half in frames]
        files = [""] * len(frames)
        poses = [_pose_tuple(frame) for frame, _ in frames]
        if hulls:
            types.append(p.GEOM_MESH)
            half_extents.append([0.0, 0.0, 0.0])
            files.append(self._mesh_file("collision", shapes.obj_text(hulls)))
            poses.append(([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]))
        return p.createCollisionShapeArray(
            types, halfExtents=half_extents, fileNames=files, collisionFramePositions=[pos for pos, _ in poses],
            collisionFrameOrientations=[quat for _, quat in poses], physicsClientId=self.client,
        )

    def _load_container(self) -> tuple[int, np.ndarray]:
        c, k = self.client, self.container
        try:
            shape = self._container_collision_shape()
        except p.error as err:
            raise SceneError(f"PyBullet could not build the collision shape of {k.name}: {err}") from None
        mesh = k.visual_mesh()
        if k.visual is not None:
            # A given mesh may have single-surface walls and faces any way round, and PyBullet's
            # renderer culls back faces: seen from one side, such a wall has holes wherever a
            # triangle faces away (measured: one triangle, 365 pixels from its front, 0 from its
            # back), and the cameras see through it. Each face twice, once each way round, draws
            # it from both sides. (Procedural pieces are closed hulls, their back faces hidden.)
            faces = np.asarray(mesh.faces)
            mesh = trimesh.Trimesh(mesh.vertices, np.vstack([faces, faces[:, ::-1]]), process=False)
        visual = self._mesh_file("visual", shapes.obj_text([mesh]))
        vis = p.createVisualShape(p.GEOM_MESH, fileName=visual, rgbaColor=k.rgba, physicsClientId=c)
        mp = k.mass_properties
        moments, axes = _principal_frame(mp.inertia)
        object_from_inertial = np.eye(4)
        object_from_inertial[:3, :3] = axes
        object_from_inertial[:3, 3] = mp.com
        inertial_pos, inertial_quat = _pose_tuple(object_from_inertial)
        body = p.createMultiBody(mp.mass, shape, vis, baseInertialFramePosition=inertial_pos,
                                 baseInertialFrameOrientation=inertial_quat, physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=self._object_friction(), localInertiaDiagonal=moments.tolist(),
                         physicsClientId=c)
        # PyBullet places and reports a base by its inertial frame, not by its link frame.
        world_from_object = self.scene.container_pose().matrix()
        p.resetBasePositionAndOrientation(body, *_pose_tuple(world_from_object @ object_from_inertial),
                                          physicsClientId=c)
        return body, object_from_inertial

    def _object_friction(self) -> float:
        cfg = self.config
        return cfg.friction_dynamic if cfg.lateral_friction == "dynamic" else cfg.friction_static

    def _load_ball(self, position: np.ndarray) -> int:
        c, r = self.client, self.config.ball_radius
        shape = p.createCollisionShape(p.GEOM_SPHERE, radius=r, physicsClientId=c)
        visual = p.createVisualShape(p.GEOM_SPHERE, radius=r, rgbaColor=(0.95, 0.8, 0.1, 1.0), physicsClientId=c)
        body = p.createMultiBody(self.config.ball_mass, shape, visual, basePosition=position.tolist(),
                                 physicsClientId=c)
        # A little rolling and spinning resistance, as any real ball has, lets balls come to rest.
        p.changeDynamics(body, -1, lateralFriction=NEUTRAL_FRICTION, rollingFriction=self.config.ball_rolling_friction,
                         spinningFriction=self.config.ball_rolling_friction, physicsClientId=c)
        return body

    # --- time ---------------------------------------------------------------------------------

    @property
    def dt(self) -> float:
        return 1.0 / self.config.time_step_hz

    @property
    def step_count(self) -> int:
        """Sim steps since the world was built (`time` is this times `dt`)."""
        return self._steps

    @property
    def time(self) -> float:
        """Simulation time in seconds since the world was built."""
        return self._steps * self.dt

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
        self._steps += n

    def dynamic_bodies(self) -> list[int]:
        return [self.container_body, *self.balls]

    def at_rest(self, bodies: list[int] | None = None) -> bool:
        """The container and every ball (or the given bodies) move slower than REST_LINEAR and
        turn slower than REST_ANGULAR."""
        for body in self.dynamic_bodies() if bodies is None else bodies:
            linear, angular = p.getBaseVelocity(body, physicsClientId=self.client)
            if np.linalg.norm(linear) > REST_LINEAR or np.linalg.norm(angular) > REST_ANGULAR:
                return False
        return True

    def arm_at_rest(self, state: JointState | None = None) -> bool:
        """Every arm joint turns slower than REST_ANGULAR (from `state`, a `joint_state()` of
        now, when the caller has one)."""
        v = np.abs((state or self.joint_state()).velocities[: len(ARM_JOINTS)])
        return bool(np.all(v <= REST_ANGULAR))

    def settle(self, max_s: float = 3.0, min_s: float = 0.25) -> float:
        """Step until the container and the balls are at rest (checked every 10 steps after
        `min_s`) or `max_s` has passed; returns the simulated time spent."""
        start = self.time
        self.step(round(min_s * self.config.time_step_hz))
        while self.time - start < max_s and not self.at_rest():
            self.step(10)
        return self.time - start

    # --- robot --------------------------------------------------------------------------------

    def command_arm(self, positions: np.ndarray) -> None:
        """Joint position targets (7,) for the arm's motors, held until the next command."""
        p.setJointMotorControlArray(
            self.robot, self.arm_joints, p.POSITION_CONTROL, targetPositions=np.asarray(positions).tolist(),
            forces=self._arm_forces, physicsClientId=self.client,
        )

    def command_gripper(self, width: float, force: float | None = None) -> None:
        """Drive the fingers to an opening `width` (0 to 0.08 m), each pushing with at most
        `force` newtons (default `gripper_force`)."""
        target = float(np.clip(width / 2, 0.0, MAX_FINGER_TRAVEL))
        f = self.config.gripper_force if force is None else force
        p.setJointMotorControlArray(self.robot, self.finger_joints, p.POSITION_CONTROL,
                                    targetPositions=[target, target], forces=[f, f], physicsClientId=self.client)

    def command_joints(self, positions: np.ndarray, gripper_force: float | None = None,
                       velocities: np.ndarray | None = None) -> None:
        """Position targets for the 7 arm and the 2 finger joints (9,) in `JOINTS` order, as the
        kinematics stage plans them (each finger half the gripper width): `command_arm` and
        `command_gripper` in one simulator call. With the plan's `velocities` (9,) as targets
        too, PyBullet's position controller tracks a moving target about 30x more closely."""
        # `_joint_targets` for one row, in plain floats: this runs at every sim step. (Clipping
        # a float with min/max gives exactly np.clip's value.)
        targets = np.asarray(positions, dtype=np.float64).reshape(9).tolist()
        targets[7:] = [min(max(v, 0.0), MAX_FINGER_TRAVEL) for v in targets[7:]]
        extra = {} if velocities is None else {"targetVelocities": np.asarray(velocities, dtype=np.float64).tolist()}
        p.setJointMotorControlArray(self.robot, self._joints, p.POSITION_CONTROL, targetPositions=targets,
                                    forces=self._joint_forces(gripper_force), physicsClientId=self.client, **extra)

    def prepare_commands(self, positions: np.ndarray, velocities: np.ndarray) -> PreparedCommands:
        """Rows of positions and velocities (n, 9) made ready for `command_and_step`, whose row k
        commands exactly what `command_joints(positions[k], velocities=velocities[k])` does."""
        return PreparedCommands(self._joint_targets(np.asarray(positions, dtype=np.float64).reshape(-1, 9)),
                                np.asarray(velocities, dtype=np.float64).reshape(-1, 9), self._joint_forces(None))

    def command_and_step(self, commands: PreparedCommands, k: int) -> None:
        """`command_joints` with row `k` of `commands`, then one `step`, in two simulator calls:
        the execution loop runs this at every sim step."""
        p.setJointMotorControlArray(self.robot, self._joints, p.POSITION_CONTROL, targetPositions=commands.targets[k].tolist(),
                                    targetVelocities=commands.velocities[k].tolist(), forces=commands.forces,
                                    physicsClientId=self.client)
        p.stepSimulation(physicsClientId=self.client)
        self._steps += 1

    def follow(self, positions: np.ndarray, record_every: int = 1,
               gripper_force: float | None = None) -> JointTrajectory:
        """Command row k of `positions` (T, 9) (as `command_joints`) and step, for every row:
        T steps. Returns the measured joints after each step whose number (since the world was
        built) is a multiple of `record_every`, so that calls on consecutive stretches record on
        one grid. The loop stays in few simulator calls per step, for a long execution."""
        rows = self._joint_targets(np.asarray(positions, dtype=np.float64).reshape(-1, 9)).tolist()
        robot, joints, forces, c = self.robot, self._joints, self._joint_forces(gripper_force), self.client
        times, samples = [], []
        for row in rows:
            p.setJointMotorControlArray(robot, joints, p.POSITION_CONTROL, targetPositions=row, forces=forces,
                                        physicsClientId=c)
            p.stepSimulation(physicsClientId=c)
            self._steps += 1
            if self._steps % record_every == 0:
                times.append(self.time)
                samples.append(p.getJointStates(robot, joints, physicsClientId=c))
        values = np.array([[(s[0], s[1], s[3]) for s in sample] for sample in samples]).reshape(-1, len(joints), 3)
        return JointTrajectory("measured", list(JOINTS), np.array(times), values[:, :, 0].copy(),
                               values[:, :, 1].copy(), values[:, :, 2].copy(), stamp=self.time)

    def _joint_targets(self, positions: np.ndarray) -> np.ndarray:
        """Position targets (n, 9) for rows of planned joints: the fingers clipped to their travel."""
        return np.hstack([positions[:, :7], np.clip(positions[:, 7:], 0.0, MAX_FINGER_TRAVEL)])

    def _joint_forces(self, gripper_force: float | None) -> list[float]:
        f = self.config.gripper_force if gripper_force is None else gripper_force
        return [*self._arm_forces, f, f]

    def open_gripper(self) -> None:
        self.command_gripper(2 * MAX_FINGER_TRAVEL)

    def close_gripper(self) -> None:
        self.command_gripper(0.0)

    def reset_arm(self, positions: np.ndarray) -> None:
        """Teleport the arm (no dynamics) and hold it there: for setting up, never mid-episode."""
        for j, q in zip(self.arm_joints, positions):
            p.resetJointState(self.robot, j, float(q), physicsClientId=self.client)
        self.command_arm(positions)

    def joint_state(self) -> JointState:
        """Measured positions, velocities and applied efforts of the 7 arm and 2 finger joints."""
        positions, velocities, efforts = self.joint_lists()
        return JointState(list(JOINTS), np.array(positions), np.array(velocities), np.array(efforts), stamp=self.time)

    def joint_lists(self) -> tuple[list[float], list[float], list[float]]:
        """`joint_state`'s values as lists of floats, for the execution loop, which logs them at
        every sim step: right after a step, every NumPy call costs tens of microseconds."""
        states = p.getJointStates(self.robot, self._joints, physicsClientId=self.client)
        return [s[0] for s in states], [s[1] for s in states], [s[3] for s in states]

    def gripper_width(self) -> float:
        states = p.getJointStates(self.robot, self.finger_joints, physicsClientId=self.client)
        return float(sum(s[0] for s in states))

    def link_pose(self, link: int) -> Pose:
        """A robot link's frame (not its centre of mass) in the world."""
        state = p.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=self.client)
        return Pose(np.array(state[4]), np.array(state[5]))

    def hand_pose(self) -> Pose:
        """The `panda_hand` link frame in the world."""
        return self.link_pose(self.hand_link)

    def inverse_kinematics(self, hand: Pose) -> np.ndarray:
        """Arm joints (7,) that put `panda_hand` at `hand`: PyBullet's damped least squares
        started at the measured joints, clipped to the joint limits. Its null-space variant
        misses by centimetres, so none is used: started from the measured joints, the minimal-norm
        steps keep a scripted motion close to where the arm is. For scripted motions in
        `record/`; the pipeline's kinematics stage has its own."""
        q = p.calculateInverseKinematics(
            self.robot, self.hand_link, hand.position.tolist(), hand.quaternion.tolist(),
            maxNumIterations=100, residualThreshold=1e-7, physicsClientId=self.client,
        )
        return np.clip(np.array(q[:7]), self.arm_limits[:, 0], self.arm_limits[:, 1])

    # --- ground truth -------------------------------------------------------------------------

    def container_pose(self) -> Pose:
        """The container's object frame (bottom centre, z up) in the world."""
        position, orientation = p.getBasePositionAndOrientation(self.container_body, physicsClientId=self.client)
        # Composed as (position, rotation), not 4x4 matrices, in plain floats (`quaternion`): the
        # runner asks for this at every look, SciPy's `Rotation` takes 90 us for it, and a matrix's
        # quaternion is slow to extract. (PyBullet's own multiplyTransforms works in single precision.)
        offset, rotation = self._inertial_from_object
        world_from_inertial = quaternion.normalised(orientation)
        return Pose(np.add(position, quaternion.matrix(world_from_inertial) @ offset),
                    quaternion.multiply(world_from_inertial, rotation))

    def container_tilt(self) -> float:
        """Angle (rad) between the container's z axis and the world's."""
        return tilt(self.container_pose())

    def ball_positions(self) -> np.ndarray:
        return np.array([p.getBasePositionAndOrientation(b, physicsClientId=self.client)[0]
                         for b in self.balls]).reshape(-1, 3)

    def ball_poses(self) -> PoseSet:
        states = [p.getBasePositionAndOrientation(b, physicsClientId=self.client) for b in self.balls]
        return PoseSet(
            name="balls",
            positions=np.array([s[0] for s in states]).reshape(-1, 3),
            quaternions=np.array([s[1] for s in states]).reshape(-1, 4),
            stamp=self.time,
        )

    def _robot_contacts(self, body: int) -> list[Contact]:
        """Contact points between any robot link and `body`."""
        points = p.getContactPoints(self.robot, body, physicsClientId=self.client)
        return [
            # PyBullet's normal points from body B (`body`) to body A (the robot).
            Contact(self.link_names.get(cp[3], "panda_link0"), np.array(cp[6]), np.array(cp[7]), float(cp[9]),
                    float(cp[8]))
            for cp in points
        ]

    def gripper_contacts(self) -> list[Contact]:
        """Contact points between any robot link and the container."""
        return self._robot_contacts(self.container_body)

    def robot_world_contacts(self) -> list[tuple[str, Contact]]:
        """Contact points between any robot link and the floor or the ball pit, each with what it
        touches ("floor" or "ball_pit")."""
        return [(name, c) for body, name in ((self.floor, "floor"), (self.ball_pit, "ball_pit"))
                for c in self._robot_contacts(body)]

    def fingers_touching(self) -> bool:
        """Both fingers touch the container."""
        links = {contact.link for contact in self.gripper_contacts()}
        return all(name in links for name in FINGER_LINKS)

    def balls_in_container(self, container: Pose | None = None, positions: np.ndarray | None = None) -> np.ndarray:
        """For each ball, whether its centre lies in the container's cavity (from the
        container's pose and the balls' positions now, unless the caller queried them already)."""
        container = container or self.container_pose()
        positions = self.ball_positions() if positions is None else positions
        # R^T (x - t) row by row, rather than the inverse 4x4 matrix (a LAPACK call): the same
        # points up to rounding, which could only change the answer for a ball centre within
        # about 1e-16 m of the cavity's boundary.
        rotation = quaternion.matrix(quaternion.normalised(container.quaternion))
        return self.container.in_cavity((np.asarray(positions, dtype=np.float64) - container.position) @ rotation)

    def balls_in_pit(self, positions: np.ndarray | None = None) -> np.ndarray:
        """For each ball, whether its centre lies in the ball pit's interior (inside the walls,
        above the floor, below the walls' top); `positions` as `ball_positions()`."""
        return in_ball_pit(self.ball_positions() if positions is None else positions, self.config)

    def outcome(self) -> EpisodeOutcome:
        """The episode's result now: success when every ball is inside the ball pit. The runner,
        which knows what went wrong, fills in `failure_mode`."""
        in_pit = self.balls_in_pit()
        n = len(in_pit)
        return EpisodeOutcome(
            success=bool(n > 0 and in_pit.all()),
            balls_total=n,
            balls_in_pit=int(in_pit.sum()),
            details=f"{int(in_pit.sum())} of {n} balls in the ball pit",
            stamp=self.time,
        )

    def min_distance(self) -> float:
        """The smallest signed distance between a dynamic body (container, ball) and any other
        body (negative where they interpenetrate), among those closer than 1 cm; 0.01 if none."""
        dynamic = self.dynamic_bodies()
        others = [self.floor, self.robot, self.ball_pit]
        pairs = [(a, b) for i, a in enumerate(dynamic) for b in dynamic[i + 1:] + others]
        best = 0.01
        for a, b in pairs:
            for cp in p.getClosestPoints(a, b, 0.01, physicsClientId=self.client):
                best = min(best, float(cp[8]))
        return best

    def state_vector(self) -> np.ndarray:
        """Poses and velocities of every dynamic body and the robot's joints, concatenated: two
        worlds are in the same state when these are equal."""
        parts = []
        for body in self.dynamic_bodies():
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            lin, ang = p.getBaseVelocity(body, physicsClientId=self.client)
            parts += [pos, quat, lin, ang]
        joints = self.joint_state()
        parts += [joints.positions, joints.velocities]
        return np.concatenate([np.asarray(x, dtype=np.float64).ravel() for x in parts])

    # --- lifetime -----------------------------------------------------------------------------

    def close(self) -> None:
        if self.client >= 0:
            p.disconnect(self.client)
            self.client = -1

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
