"""The one recording wrapper every stage goes through.

    run = run_stage(log, "grasping", predict_grasp, inputs, config, stamp=t, log_outputs=log_grasp)

It digests the stage's inputs, times the call, catches what the stage raised (a stage that
raises is recorded as status `error` with the message; one that returns a result saying it
failed is `failed`, with the reason `failed(output)` gives), logs the outputs with
`log_outputs`, writes the `/stage/<name>` record and closes the log's chunk, so a crash later
loses nothing of this stage. `references` name inputs that are too big or not
data (model weights, a demo set) by their content hash; the digest covers those hashes.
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

from ballpit.log import topics
from ballpit.log.digest import digest
from ballpit.log.types import StageRecord
from ballpit.log.versions import code_revision


@dataclass
class StageRun:
    name: str
    output: Any  # None when the stage raised
    record: StageRecord

    @property
    def ok(self) -> bool:
        return self.record.status == "ok"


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


def stage_config_json(config: BaseModel, references: dict[str, str], extra: dict[str, Any]) -> str:
    """The record's config field: the stage config, plus the references and scalar inputs that
    replay needs to rebuild the call."""
    return json.dumps(
        {"config": config.model_dump(mode="json"), "references": references, "inputs": to_jsonable(extra)}, sort_keys=True
    )


def run_stage(
    log: Any,
    name: str,
    fn: Callable[..., Any],
    inputs: dict[str, Any],
    config: BaseModel,
    *,
    stamp: float,
    references: dict[str, str] | None = None,
    scalars: dict[str, Any] | None = None,
    call_extra: dict[str, Any] | None = None,
    failed: Callable[[Any], str] = lambda out: "",
    log_outputs: Callable[[Any, Any, float], None] | None = None,
) -> StageRun:
    """Call `fn(**inputs, config=config, **call_extra)` and record it.

    `inputs` are the data inputs (digested); `call_extra` are passed but not digested (loaded
    models, named by `references`); `scalars` are small inputs also stored in the record.
    `failed(output)` returns a reason when the output itself says the stage failed.
    """
    references = references or {}
    scalars = scalars or {}
    dig = inputs_digest({**inputs, **scalars}, references)
    start = time.perf_counter()
    output, status, error = None, "ok", ""
    try:
        output = fn(**inputs, **scalars, config=config, **(call_extra or {}))
        reason = failed(output)
        if reason:
            status, error = "failed", reason
    except Exception as err:  # noqa: BLE001 (a stage's crash is recorded, not propagated)
        status = "error"
        error = f"{type(err).__name__}: {err}\n{traceback.format_exc(limit=8)}"
    record = StageRecord(
        stage=name,
        status=status,
        inputs_digest=dig,
        config_json=stage_config_json(config, references, scalars),
        wall_time_s=time.perf_counter() - start,
        error=error,
        code_version=code_revision()["revision"],
        stamp=stamp,
    )
    if output is not None and log_outputs is not None:
        log_outputs(log, output, stamp)
    log.write(topics.stage(name), record)
    log.stage_boundary()
    return StageRun(name, output, record)
