"""The one recording wrapper every stage call goes through, live or in replay.

    run = call_stage(log, stage, config, resources, world, stamp=t)

It gathers the stage's inputs from `log` (the log being written: live, what the earlier stages
wrote; in replay, what was copied from the recorded log), logs the inputs made from resources
(the query points), digests the inputs, times the call, catches what the stage raised (status
`error` with the message; a result that says it failed is `failed`, with the reason the stage's
`failed` rule gives), logs the outputs, writes the `/stage/<name>` record and closes the log's
chunk, so a crash later loses nothing of this stage. `world` holds the values the simulator
supplies at call time (`Stage.world_inputs`); replay takes them from the recorded record.
References name inputs that are too big or not data (model weights, a demo set) by their
content hash; the digest covers those hashes.
"""

from __future__ import annotations

import json
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel

from ballpit.config import Config
from ballpit.errors import UserError
from ballpit.log import topics
from ballpit.log.digest import digest
from ballpit.log.protocol import EpisodeLog
from ballpit.log.types import StageRecord, StageStatus
from ballpit.log.versions import code_revision
from ballpit.stages.resources import Resources
from ballpit.stages.table import Stage


@dataclass
class StageRun:
    name: str
    output: Any  # None when the stage raised
    record: StageRecord

    @property
    def ok(self) -> bool:
        return self.record.status == "ok"

    @property
    def reason(self) -> str:
        """The first line of what went wrong ("" when nothing did)."""
        return self.record.error.splitlines()[0] if self.record.error else ""


def to_jsonable(value: Any) -> Any:
    """Small stage inputs as JSON, arrays tagged with dtype and shape so they come back exact
    (JSON writes floats with repr, which round-trips float64 bit for bit)."""
    if isinstance(value, np.ndarray):
        return {"__array__": value.tolist(), "dtype": value.dtype.str, "shape": list(value.shape)}
    if isinstance(value, dict):
        return {k: to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def from_jsonable(value: Any) -> Any:
    if isinstance(value, dict) and "__array__" in value:
        return np.array(value["__array__"], dtype=np.dtype(value["dtype"])).reshape(value["shape"])
    if isinstance(value, dict):
        return {k: from_jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [from_jsonable(v) for v in value]
    return value


def inputs_digest(inputs: dict[str, Any], references: dict[str, str]) -> str:
    return digest({"inputs": inputs, "references": references})


def stage_config_json(config: BaseModel, references: dict[str, str], scalars: dict[str, Any]) -> str:
    """The record's config field: the stage config, plus the references and scalar inputs that
    replay needs to rebuild the call."""
    return json.dumps(
        {"config": config.model_dump(mode="json"), "references": references, "inputs": to_jsonable(scalars)}, sort_keys=True
    )


def recorded_scalars(record: StageRecord) -> dict[str, Any]:
    """The scalar inputs a stage record kept (`stage_config_json`)."""
    return from_jsonable(json.loads(record.config_json).get("inputs", {}))


def recorded_world_inputs(record: StageRecord, stage: Stage, source: object) -> dict[str, Any]:
    """The values the simulator gave `stage` (`Stage.world_inputs`), as its record kept them, for
    a call again without the simulator; a record that lacks one is refused, naming `source`."""
    scalars = recorded_scalars(record)
    missing = [name for name in stage.world_inputs if name not in scalars]
    if missing:
        raise UserError(f"{source}: its {stage.name} record lacks the input {missing[0]!r}: it cannot be re-run")
    return {name: scalars[name] for name in stage.world_inputs}


def call_stage(
    log: EpisodeLog,
    stage: Stage,
    config: Config,
    resources: Resources,
    world: dict[str, Any],
    *,
    stamp: float,
    function: Callable[..., Any] | None = None,
) -> StageRun:
    """Gather, call and record `stage` (see the module docstring). `function` stands in for the
    stage's own (same signature), e.g. one returning the grasp another log recorded."""
    section = getattr(config, stage.section)
    gathered = stage.gather(log, resources, config)
    scalars = {**gathered.scalars, **{name: world[name] for name in stage.world_inputs}}
    references = stage.references(resources)
    stage.log_inputs(log, gathered, stamp)
    dig = inputs_digest({**gathered.data, **scalars}, references)
    start = time.perf_counter()
    output, error = None, ""
    status: StageStatus = "ok"
    try:
        output = (function or stage.function)(**gathered.data, **scalars, config=section, **stage.extra(resources))
        reason = stage.failed(output)
        if reason:
            status, error = "failed", reason
    except Exception as err:  # noqa: BLE001 (a stage's crash is recorded, not propagated)
        status = "error"
        error = f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=8)}"
    record = StageRecord(
        stage=stage.name,
        status=status,
        inputs_digest=dig,
        config_json=stage_config_json(section, references, scalars),
        wall_time_s=time.perf_counter() - start,
        error=error,
        code_version=code_revision()["revision"],
        stamp=stamp,
    )
    if output is not None:
        stage.log_outputs(log, output, stamp)
    log.write(topics.stage(stage.name), record)
    log.stage_boundary()
    return StageRun(stage.name, output, record)
