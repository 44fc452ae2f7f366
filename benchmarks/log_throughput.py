"""Episode log throughput: write and read MB/s of raw payload, file size, compression ratio.

    .venv/bin/python benchmarks/log_throughput.py [--repeat 3]
    python benchmarks/ab.py --baseline OLD_CHECKOUT -- log_throughput.py --repeat 5     # against other code
    python -m cProfile -s tottime benchmarks/log_throughput.py --repeat 1 | head -40    # where the time goes

A realistic episode: 3 cameras of 640x480 RGB + depth + instance mask (rendered-looking images:
flat shaded regions, a floor plane, a container), a 20k-point cloud, a 1000x32 descriptor
tensor, and a 40 s joint trajectory at 240 Hz (commanded and measured joints per step, written
in blocks by `EpisodeWriter.joint_sample`). Raw payload counts array bytes only, not protobuf framing.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from ballpit.config import Config
from ballpit.log import topics
from ballpit.log import types as t
from ballpit.log.reader import EpisodeReader
from ballpit.log.writer import EpisodeWriter

import _allocator

H, W = 480, 640
JOINTS = [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1", "panda_finger_joint2"]


def rendered_frame(rng: np.random.Generator, name: str) -> t.CameraFrame:
    v, u = np.mgrid[0:H, 0:W]
    depth = (1.0 + 0.6 * v / H).astype(np.float32)  # a floor plane seen at an angle
    rgb = np.empty((H, W, 3), np.uint8)
    rgb[...] = (np.array([180, 170, 150]) * (0.8 + 0.2 * v / H)[..., None]).astype(np.uint8)
    mask = np.full((H, W), -1, np.int32)
    cx, cy, r = W // 2 + rng.integers(-40, 40), H // 2 + rng.integers(-30, 30), 90
    body = (u - cx) ** 2 / r**2 + (v - cy) ** 2 / (1.3 * r) ** 2 < 1
    depth[body] = 0.9 + 0.05 * ((u[body] - cx) / r) ** 2
    shade = (200 * (1 - 0.4 * (u[body] - cx) / r)).clip(0, 255).astype(np.uint8)
    rgb[body] = np.stack([shade, shade // 3, shade // 4], axis=1)
    mask[body] = 3
    robot = (u < 120) & (v < 300)
    depth[robot], rgb[robot], mask[robot] = 0.7, (230, 230, 235), 1
    depth[:10] = np.nan  # beyond the far plane
    return t.CameraFrame(name, rgb, depth, t.CameraIntrinsics(W, H, 579.4, 579.4, 320, 240), t.Pose([1, 0, 0.8], [0, 0, 0, 1]), 0.5, mask)


def payload_bytes(frames, cloud, desc, joint_steps) -> int:
    per_frame = sum(f.rgb.nbytes + f.depth.nbytes + f.gt_mask.nbytes for f in frames)
    joints = joint_steps * (len(JOINTS) * 8 * 4)  # command (positions) + state (positions, velocities, efforts)
    return per_frame + cloud.xyz.nbytes + cloud.rgb.nbytes + desc.data.nbytes + joints


def joint_rows(steps: int, rng: np.random.Generator) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    """Per sim step (240 Hz): stamp, positions, velocities, efforts, as the runner has them
    (made before the clock starts: the benchmark times the writer, not numpy)."""
    q = np.cumsum(rng.normal(0, 1e-3, (steps, len(JOINTS))), axis=0)
    return [(1.0 + k / 240, q[k], q[k] * 0.1, q[k] * 0.01) for k in range(steps)]


def write_episode(path: Path, frames, cloud, desc, joints) -> None:
    with EpisodeWriter(path, t.EpisodeCard("bench", "bench", "mug", "mug-0", 0), Config().to_json()) as log:
        for f in frames:
            log.camera_frame(f)
        log.stage_boundary()
        log.write(topics.PERCEPTION_CLOUD, cloud)
        log.write(topics.GRASP_DESCRIPTORS, desc)
        log.stage_boundary()
        for stamp, q, dq, tau in joints:
            log.joint_sample(topics.JOINT_COMMAND, JOINTS, stamp, q)
            log.joint_sample(topics.JOINT_STATE, JOINTS, stamp, q, dq, tau)


def read_episode(path: Path) -> int:
    """Read and decode every message back into typed values; returns the joint sample count."""
    samples = 0
    for m in EpisodeReader(path).messages():
        if isinstance(m.value, t.JointTrajectory):
            samples += len(m.value.times)
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--json", type=Path, help="write the figures here (benchmarks/ab.py reads them)")
    args = parser.parse_args()
    _allocator.tune()  # as the `ballpit` command does (BALLPIT_MALLOC=default: glibc's own settings)
    rng = np.random.default_rng(0)
    frames = [rendered_frame(rng, n) for n in ("left", "front", "right")]
    cloud = t.PointCloud(rng.normal(0, 0.05, (20_000, 3)).astype(np.float32) + [0.5, 0, 0.05], rng.integers(0, 256, (20_000, 3), dtype=np.uint8), stamp=0.6)
    desc = t.Tensor("descriptors", rng.normal(size=(1000, 32)).astype(np.float32), 0.7)
    steps = 40 * 240
    payload = payload_bytes(frames, cloud, desc, steps)
    joints = joint_rows(steps, rng)
    writes, reads, sizes, write_cpu, read_cpu = [], [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeat):
            path = Path(tmp) / f"episode{i}.mcap"
            t0, c0 = time.perf_counter(), time.process_time()
            write_episode(path, frames, cloud, desc, joints)
            writes.append(time.perf_counter() - t0)
            write_cpu.append(time.process_time() - c0)
            sizes.append(path.stat().st_size)
            t0, c0 = time.perf_counter(), time.process_time()
            count = read_episode(path)
            reads.append(time.perf_counter() - t0)
            read_cpu.append(time.process_time() - c0)
    w, r = statistics.median(writes), statistics.median(reads)
    wc, rc = statistics.median(write_cpu), statistics.median(read_cpu)
    mb = payload / 1e6
    print(f"episode: 3 x {W}x{H} rgb+depth+mask, 20k-point cloud, 1000x32 descriptors, {steps} joint steps x 2 topics")
    print(f"joint samples read {count}")
    print(f"raw payload        {mb:8.2f} MB")
    print(f"file size          {sizes[0] / 1e6:8.2f} MB  (compression ratio {payload / sizes[0]:.1f}x)")
    print(f"write              {w:8.3f} s   {mb / w:8.1f} MB/s  (floor 200 MB/s: {mb / w / 200:.2f}x); CPU {mb / wc:.0f} MB/s")
    print(f"read + decode      {r:8.3f} s   {mb / r:8.1f} MB/s  (floor 200 MB/s: {mb / r / 200:.2f}x); CPU {mb / rc:.0f} MB/s")
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if args.json is not None:
        args.json.write_text(json.dumps({"write_mb_s": mb / w, "read_mb_s": mb / r, "write_cpu_mb_s": mb / wc,
                                         "read_cpu_mb_s": mb / rc, "file_mb": sizes[0] / 1e6}))


if __name__ == "__main__":
    main()
