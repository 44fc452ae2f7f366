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


# The world keys that say which mesh, in which pose and size, a container is made from.
_MESH_KEYS = ("world.object_mesh", "world.object_scale", "world.object_upright_rpy_deg", "world.object_up_axis")


def check_recorded_mesh(log: EpisodeReader, overrides: list[str] = ()) -> None:
    """Refuse (`UserError`) to re-simulate an episode of an external mesh whose file no longer
    holds the mesh it recorded: the scene is rebuilt from the file at `world.object_mesh`, and a
    replaced file was re-simulated as the episode before, silently (a box for a mug, "outcome
    unchanged"). The card records the file's sha256 (`mesh_file_sha256`) and the version of the
    code that read it (`mesh_reader`: a file an older one read differently is refused too,
    `read_differently_before`); a log from before the sha256 is checked by its container's name,
    which carries a digest of the mesh as read. Nothing to check for a procedural container (made
    from its seed), when `overrides` set a mesh key (another mesh is the change), or when the
    recording made no container."""
    if any(item.partition("=")[0].strip() in _MESH_KEYS for item in overrides):
        return
    config = episode_config(log, [])
    mesh = config.world.object_mesh
    if not mesh:
        return
    spec = spec_of(log)
    recorded = log.card.object_instance
    if recorded == f"{spec.object_class}-{Path(mesh).stem}":
        return  # the name of no container (`runner._instance_name`): none was made then
    if not Path(mesh).is_file():
        raise UserError(f"{log.path} recorded the mesh {mesh}, and there is no file there now: put it back to "
                        "re-simulate the episode")
    from ballpit.datasets.external import MESH_READER, ExternalMeshError, mesh_file_sha256, read_differently_before

    extra = dict(log.card.extra)
    sha = extra.get("mesh_sha256")
    if sha is not None:
        try:
            now = mesh_file_sha256(mesh)
            w = config.world
            why = None if extra.get("mesh_reader") == MESH_READER else read_differently_before(
                mesh, w.object_scale, w.object_upright_rpy_deg)
        except (OSError, ExternalMeshError) as err:
            raise UserError(f"{log.path} recorded the mesh {mesh}, which cannot be read now ({err})") from None
        if now != sha:
            raise UserError(f"{log.path} recorded {mesh} with sha256 {sha[:12]}..., the file has {now[:12]}... now: "
                            "the mesh file changed since; put back the one it recorded to re-simulate it")
        if why is not None:
            raise UserError(f"{log.path} was recorded by a ballpit that read {mesh} into another container ({why}): "
                            "a re-simulation would not be of the episode; record it again")
        return
    from ballpit.errors import SceneError
    from ballpit.record.scene import container_for

    try:
        made = container_for(spec.config_for(config).world, spec.seed).name
    except SceneError:
        made = "no container (an invalid scene)"
    if made != recorded:  # a log from before the cards held the file's sha256
        raise UserError(f"{log.path} recorded container {recorded}, and {mesh} makes {made} now: the mesh file, "
                        "or the code that reads it, changed since the recording")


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
    check_recorded_mesh(log, overrides)  # before the models load: a refusal comes at once
    resources = resources or Resources.load(config)
    replacements, provenance = {}, {"source": str(source), "source_sha256": file_sha256(source), "overrides": " ".join(overrides), "kind": "resim"}
    if grasp_from is not None:
        donor = EpisodeReader(grasp_from)
        if donor.card.episode_id != log.card.episode_id:  # another scene's grasp, applied without a word before
            raise UserError(f"--grasp-from {grasp_from} is a log of {donor.card.episode_id}, not of "
                            f"{log.card.episode_id}: take the grasp from a log of the same episode (a re-run or what-if of it)")
        grasp = outputs.read_grasp(donor)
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
