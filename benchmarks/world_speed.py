"""World speed: build time per container class, real-time factor of an episode's simulation, render
time per camera frame, and the per-step cost of executing a joint trajectory while holding a mug.

    .venv/bin/python benchmarks/world_speed.py [--repeat 3] [--duration 40] [--only build,sim,render,execution]

Every figure comes as wall time and as this process's CPU time: on a shared machine the CPU time
is the steadier of the two.

Build: `World.build` (PyBullet client, Panda, floor, ball pit, container, 1 ball), median over
`repeat` seeds, after one warm-up build per class fills the collision-mesh cache. Real-time factor:
`duration` s of stepping at the default 240 Hz, the arm holding its home pose, with 1 and 7 balls
in a mug. Render: one TinyRenderer RGB-D + mask frame of the default "front" camera at 640x480 and
320x240, median over `repeat` frames.

Execution: the demonstrator grasps and lifts a demo mug holding a ball, then the arm follows a
`duration` s joint trajectory (a slow swing of the base joint), the way the episode runner drives
it: every step it commands the arm and the gripper, steps, and reads the joints; 30 times a second
it looks at contacts and object poses. The breakdown splits a step into those parts. The same is
then run through `World.follow` in stretches of one look interval.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from ballpit.config import Config
from ballpit.datasets.containers import CLASSES, make_container
from ballpit.datasets.splits import split_container
from ballpit.record.cameras import render
from ballpit.record.config import CamerasConfig, DemonstrationConfig, WorldConfig
from ballpit.record.demonstrator import grasp_and_lift
from ballpit.record.world import World

import _allocator

LOOK_HZ = 30  # as the episode runner looks at contacts and objects
SWING_RAD = 0.6  # base joint amplitude of the execution trajectory
SWING_PERIOD_S = 20.0


class Clock:
    """Wall and CPU time of what runs between `start()` and `stop()`, summed over calls."""

    def __init__(self) -> None:
        self.wall = self.cpu = 0.0

    def start(self) -> None:
        self._wall, self._cpu = time.perf_counter(), time.process_time()

    def stop(self) -> None:
        self.wall += time.perf_counter() - self._wall
        self.cpu += time.process_time() - self._cpu


def _timed(fn: Callable[[], object]) -> Clock:
    clock = Clock()
    clock.start()
    fn()
    clock.stop()
    return clock


def _median(clocks: list[Clock]) -> Clock:
    return sorted(clocks, key=lambda c: c.wall)[len(clocks) // 2]


def _per(clock: Clock, n: int, scale: float, unit: str) -> str:
    return f"{clock.wall / n * scale:8.2f} {unit} wall {clock.cpu / n * scale:8.2f} {unit} cpu"


def _build_and_close(cls: str, seed: int) -> None:
    World.build(WorldConfig(num_balls=0 if cls == "bottle" else 1), make_container(cls, seed), seed).close()


def bench_build(repeat: int, _duration: float) -> list[tuple[str, str]]:
    rows = []
    for cls in CLASSES:
        clocks = []
        for seed in range(repeat):
            _build_and_close(cls, seed)  # warm-up fills the collision-mesh cache for this instance
            clocks.append(_timed(lambda cls=cls, seed=seed: _build_and_close(cls, seed)))
        rows.append((f"build {cls}", _per(_median(clocks), 1, 1e3, "ms")))
    return rows


def bench_sim(_repeat: int, duration: float) -> list[tuple[str, str]]:
    rows = []
    for balls in (1, 7):
        with World.build(WorldConfig(num_balls=balls), make_container("mug", 0), 0) as world:
            steps = round(duration * world.config.time_step_hz)
            clock = _timed(lambda world=world, steps=steps: world.step(steps))
        rows.append((f"{duration:g} s sim, {balls} ball(s)",
                     f"{_per(clock, 1, 1, 's')}  (x{duration / clock.wall:.1f} real time)"))
    return rows


def bench_render(repeat: int, _duration: float) -> list[tuple[str, str]]:
    rows = []
    front = CamerasConfig().cameras[1]
    with World.build(WorldConfig(num_balls=1), make_container("mug", 0), 0) as world:
        world.settle()
        for width, height in ((640, 480), (320, 240)):
            camera = front.model_copy(update={"width": width, "height": height})
            clocks = [_timed(lambda camera=camera: render(world, camera)) for _ in range(repeat)]
            rows.append((f"render {width}x{height}", _per(_median(clocks), 1, 1e3, "ms per frame")))
    return rows


def _holding_world() -> World:
    """A world in which the Panda holds a demo mug, with a ball in it, lifted by its handle."""
    config = Config()
    mug = split_container("demo", "mug", 0)
    world = World.build(config.world.model_copy(update={"num_balls": 1}), mug, mug.seed)
    world.settle()
    grasp_and_lift(world, DemonstrationConfig(), config.kinematics.hand_offset)
    if not world.fingers_touching():
        raise RuntimeError("the demonstrator's grasp did not hold the mug")
    return world


def _trajectory(world: World, duration: float) -> np.ndarray:
    """(T, 9) joints: the base joint swings out and back, the fingers stay closed."""
    q = world.joint_state().positions
    t = np.arange(1, round(duration * world.config.time_step_hz) + 1) * world.dt
    swing = SWING_RAD * (1.0 - np.cos(2.0 * np.pi * t / SWING_PERIOD_S)) / 2.0
    rows = np.tile(q, (len(t), 1))
    rows[:, 0] += swing
    rows[:, 7:] = 0.0
    return rows


def _look(world: World) -> None:
    world.gripper_contacts()
    world.container_pose()
    world.ball_poses()
    world.balls_in_container()
    world.balls_in_pit()


def _execute_per_call(world: World, trajectory: np.ndarray, look_every: int) -> dict[str, Clock]:
    parts = {name: Clock() for name in ("command", "stepSimulation", "read joints", "look")}
    for k, row in enumerate(trajectory, start=1):
        parts["command"].start()
        world.command_arm(row[:7])
        world.command_gripper(2.0 * row[7])
        parts["command"].stop()
        parts["stepSimulation"].start()
        world.step()
        parts["stepSimulation"].stop()
        parts["read joints"].start()
        world.joint_state()
        parts["read joints"].stop()
        if k % look_every == 0:
            parts["look"].start()
            _look(world)
            parts["look"].stop()
    return parts


def _execute_follow(world: World, trajectory: np.ndarray, look_every: int) -> dict[str, Clock]:
    parts = {name: Clock() for name in ("follow", "look")}
    for k in range(0, len(trajectory), look_every):
        parts["follow"].start()
        world.follow(trajectory[k:k + look_every])
        parts["follow"].stop()
        parts["look"].start()
        _look(world)
        parts["look"].stop()
    return parts


def bench_execution(_repeat: int, duration: float) -> list[tuple[str, str]]:
    rows = []
    for name, execute in (("per call", _execute_per_call), ("follow", _execute_follow)):
        with _holding_world() as world:
            trajectory = _trajectory(world, duration)
            look_every = round(world.config.time_step_hz / LOOK_HZ)
            total = Clock()
            total.start()
            parts = execute(world, trajectory, look_every)
            total.stop()
            held = "held" if world.fingers_touching() else "DROPPED"
        n = len(trajectory)
        rows.append((f"execution {duration:g} s ({name}, mug {held})", _per(total, 1, 1, "s")))
        for part, clock in parts.items():
            rows.append((f"  {part}", _per(clock, n, 1e6, "us/step")))
        rest = Clock()
        rest.wall = total.wall - sum(c.wall for c in parts.values())
        rest.cpu = total.cpu - sum(c.cpu for c in parts.values())
        rows.append(("  loop and timers", _per(rest, n, 1e6, "us/step")))
    return rows


BENCHES = {"build": bench_build, "sim": bench_sim, "render": bench_render, "execution": bench_execution}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--duration", type=float, default=40.0)
    parser.add_argument("--only", default=",".join(BENCHES), help="comma-separated: " + ", ".join(BENCHES))
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    rows = [row for name in args.only.split(",") for row in BENCHES[name.strip()](args.repeat, args.duration)]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}", flush=True)


if __name__ == "__main__":
    main()
