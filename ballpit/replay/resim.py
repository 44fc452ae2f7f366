"""Re-simulating an episode from its log: the same scene, optionally a stage changed.

    report = resim("ep.mcap", ["kinematics.pour_angle_deg=140"], out="ep.resim.mcap")
    report = resim("ep.mcap", [], out="ep.fix.mcap", grasp_from="ep.rerun.mcap")

The scene is rebuilt from what the log recorded (its resolved config names the container
instance; the card holds the seed that drew the yaw and the ball drops), the episode runs again
with the overrides, and, with `grasp_from`, with the grasp stage's output taken from another log
(a re-run with a fixed config, say). Without either, the episode reproduces the original
outcome and joint trajectory. This answers "would this fix have saved that trial?".
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ballpit.errors import UserError
from ballpit.log import topics
from ballpit.log.files import whole_file
from ballpit.log.reader import EpisodeReader
from ballpit.record.runner import EpisodeSpec, run_episode
from ballpit.replay.rerun import episode_config, file_sha256
from ballpit.stages import outputs
from ballpit.stages.resources import Resources


@dataclass
class ResimReport:
    source: Path
    out: Path
    original_success: bool
    success: bool
    original_balls_in_pit: int
    balls_in_pit: int
    joint_max_abs_diff: float  # rad, over the measured joints at every sample both logged
    same_trajectory: bool
    joint_samples: tuple[int, int] = (0, 0)  # samples of the source's trajectory and the new one's

    def lines(self) -> list[str]:
        def verdict(ok: bool) -> str:
            return "success" if ok else "failure"

        change = "unchanged" if self.success == self.original_success else "CHANGED"
        traj = "identical" if self.same_trajectory else f"differs (max {self.joint_max_abs_diff:.3g} rad)"
        if self.joint_samples[0] != self.joint_samples[1]:  # e.g. one stopped once settled, the other ran on
            old, new = self.joint_samples
            traj = (f"differs: {old} samples against {new}, max {self.joint_max_abs_diff:.3g} rad over the first "
                    f"{min(old, new)}")
        return [
            f"re-simulated {self.source} -> {self.out}",
            (f"  outcome: {verdict(self.original_success)} -> {verdict(self.success)} ({change}); "
            f"balls in pit {self.original_balls_in_pit} -> {self.balls_in_pit}"),
            f"  measured joint trajectory: {traj}",
        ]


def spec_of(log: EpisodeReader) -> EpisodeSpec:
    card = log.card
    extra = dict(card.extra)
    if "instance_index" not in extra:
        raise UserError(f"{log.path} does not say which container instance it used: it cannot be re-simulated")
    return EpisodeSpec(card.episode_id, card.kind, card.object_class, int(extra["instance_index"]), card.seed)


def _joints(log: EpisodeReader) -> np.ndarray:
    blocks = log.values(topics.JOINT_STATE)
    return np.concatenate([b.positions for b in blocks]) if blocks else np.zeros((0, 9))


def resim(
    source: str | Path,
    overrides: list[str],
    out: str | Path,
    *,
    grasp_from: str | Path | None = None,
    resources: Resources | None = None,
) -> ResimReport:
    source, out = Path(source), Path(out)
    log = EpisodeReader(source)
    config = episode_config(log, overrides)
    resources = resources or Resources.load(config)
    replacements, provenance = {}, {"source": str(source), "source_sha256": file_sha256(source), "overrides": " ".join(overrides), "kind": "resim"}
    if grasp_from is not None:
        grasp = outputs.read_grasp(EpisodeReader(grasp_from))
        if grasp is None:
            raise UserError(f"{grasp_from} has no grasp to take")
        replacements["grasping"] = lambda **_: grasp
        provenance.update(grasp_from=str(grasp_from), grasp_from_sha256=file_sha256(Path(grasp_from)))
    with whole_file(out) as partial:
        summary = run_episode(spec_of(log), config, resources, partial, replacements=replacements, metadata={"provenance": provenance})
    original = log.last(topics.OUTCOME)
    a, b = _joints(log), _joints(EpisodeReader(out))
    same = a.shape == b.shape and a.tobytes() == b.tobytes()
    n = min(len(a), len(b))
    diff = float(np.max(np.abs(a[:n] - b[:n]))) if n and a.shape[1:] == b.shape[1:] else (0.0 if not n else float("inf"))
    return ResimReport(
        source, out,
        original.success if original else False, summary.outcome.success,
        original.balls_in_pit if original else 0, summary.outcome.balls_in_pit,
        diff, same, (len(a), len(b)),
    )
