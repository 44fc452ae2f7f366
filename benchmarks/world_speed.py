"""World speed: build time per container class, real-time factor of an episode's simulation, and
render time per camera frame.

    .venv/bin/python benchmarks/world_speed.py [--repeat 3] [--duration 40]

Build: `World.build` (PyBullet client, Panda, floor, ball pit, container, 1 ball), median over
`repeat` seeds, after one warm-up build per class fills the collision-mesh cache. Real-time factor:
simulated seconds per wall second of `duration` s of stepping at the default 240 Hz, the arm
holding its home pose, with 1 and 7 balls in a mug. Render: one TinyRenderer RGB-D + mask frame of
the default "front" camera at 640x480 and 320x240, median over `repeat` frames.
"""

from __future__ import annotations

import argparse
import statistics
import time

from ballpit.datasets.containers import CLASSES, make_container
from ballpit.record.cameras import render
from ballpit.record.config import CamerasConfig, WorldConfig
from ballpit.record.world import World


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _build_and_close(cls: str, seed: int) -> None:
    World.build(WorldConfig(num_balls=0 if cls == "bottle" else 1), make_container(cls, seed), seed).close()


def bench_build(repeat: int) -> list[tuple[str, str]]:
    rows = []
    for cls in CLASSES:
        times = []
        for seed in range(repeat):
            _build_and_close(cls, seed)  # warm-up fills the collision-mesh cache for this instance
            times.append(_timed(lambda: _build_and_close(cls, seed)))
        rows.append((f"build {cls}", f"{statistics.median(times) * 1e3:8.1f} ms"))
    return rows


def bench_realtime(duration: float) -> list[tuple[str, str]]:
    rows = []
    for balls in (1, 7):
        with World.build(WorldConfig(num_balls=balls), make_container("mug", 0), 0) as world:
            steps = round(duration * world.config.time_step_hz)
            wall = _timed(lambda: world.step(steps))
        rows.append((f"{duration:g} s sim, {balls} ball(s)", f"{wall:8.2f} s wall  (x{duration / wall:.1f} real time)"))
    return rows


def bench_render(repeat: int) -> list[tuple[str, str]]:
    rows = []
    front = CamerasConfig().cameras[1]
    with World.build(WorldConfig(num_balls=1), make_container("mug", 0), 0) as world:
        world.settle()
        for width, height in ((640, 480), (320, 240)):
            camera = front.model_copy(update={"width": width, "height": height})
            times = [_timed(lambda: render(world, camera)) for _ in range(repeat)]
            rows.append((f"render {width}x{height}", f"{statistics.median(times) * 1e3:8.1f} ms per frame"))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--duration", type=float, default=40.0)
    args = parser.parse_args()
    rows = bench_build(args.repeat) + bench_realtime(args.duration) + bench_render(args.repeat)
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


if __name__ == "__main__":
    main()
