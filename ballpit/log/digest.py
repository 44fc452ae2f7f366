"""Content digests of stage inputs, so a log says exactly what a stage was fed.

`digest(value)` is a sha256 over a canonical walk of the value: dataclasses field by field,
arrays by dtype, shape and bytes, mappings in key order, pydantic models by their JSON. Two
values with equal digests are equal bit for bit, except for their `stamp` fields: a stamp says
when a value was made, not what it is (and the log keeps time in integer nanoseconds, so a
stamp read back may differ from the float it was written as in the last bit). A re-run whose
inputs digest differs from the recorded one was not fed the same inputs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import struct
from typing import Any

import numpy as np
from pydantic import BaseModel


def _feed(h: Any, value: Any) -> None:
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        h.update(b"A" + arr.dtype.str.encode() + repr(arr.shape).encode())
        h.update(arr.tobytes())
    elif isinstance(value, BaseModel):
        h.update(b"M" + type(value).__name__.encode() + value.model_dump_json().encode())
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        h.update(b"D" + type(value).__name__.encode())
        for f in dataclasses.fields(value):
            if f.name == "stamp":
                continue
            h.update(f.name.encode())
            _feed(h, getattr(value, f.name))
    elif isinstance(value, dict):
        h.update(b"{" + str(len(value)).encode())
        for key in sorted(value, key=repr):
            _feed(h, key)
            _feed(h, value[key])
    elif isinstance(value, (list, tuple)):
        h.update(b"[" + str(len(value)).encode())
        for item in value:
            _feed(h, item)
    elif isinstance(value, float):
        h.update(b"f" + struct.pack("<d", value))
    elif isinstance(value, (bool, int, str, bytes, type(None), np.generic)):
        h.update(b"s" + type(value).__name__.encode() + repr(value).encode())
    else:
        raise TypeError(f"cannot digest a {type(value).__name__}")


def digest(value: Any) -> str:
    """Hex sha256 of `value` (see the module docstring for what counts)."""
    h = hashlib.sha256()
    _feed(h, value)
    return h.hexdigest()
