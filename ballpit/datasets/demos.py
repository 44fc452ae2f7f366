"""Demo sets: the few demonstrations the grasping stage learns its target descriptors from.

A `DemoSet` holds K demonstrations of one grasp target ("handle", "rim"): for each, the partial
point cloud of the object in the world frame, the grasp pose (the end-effector frame, see
`ballpit.datasets.containers`) in the world and in the object frame, and the object pose; plus
the query points in the end-effector frame, shared by all demos.

On disk a demo set is one `.npz` file (readable with `numpy.load`) holding the arrays and a
`header` entry, the UTF-8 bytes of a JSON object (format version, target, hand offset, instance
names and seeds, the config that made it). The file is written with fixed zip timestamps and in a
fixed order, so the same demo set always gives the same bytes.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ballpit.datasets.npz import write_npz
from ballpit.errors import UserError

FORMAT_VERSION = 1
DEFAULT_DEMOS_DIR = Path(__file__).resolve().parent.parent / "assets" / "demos"
_ARRAYS = ("clouds", "grasp_world", "grasp_object", "object_poses", "query_points")


class DemoSetError(UserError):
    """A file that is not a demo set, or one of an unknown version."""


@dataclass(eq=False)
class DemoSet:
    """K demonstrations of one grasp target. Arrays:

    clouds (K, N, 3) float32 world frame; grasp_world, grasp_object, object_poses (K, 4, 4)
    float64 (`world_from_ee`, `object_from_ee`, `world_from_object`); query_points (Q, 3) in the
    end-effector (query) frame, as `ballpit.pipeline.grasping.query_points` makes them.
    `hand_offset` is the position of the `panda_hand` link in the EE frame.
    """

    target: str
    clouds: np.ndarray
    grasp_world: np.ndarray
    grasp_object: np.ndarray
    object_poses: np.ndarray
    query_points: np.ndarray
    hand_offset: tuple[float, float, float]
    instances: list[str]
    seeds: list[int]
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.grasp_world.shape[0])

    def header(self) -> dict[str, Any]:
        return {
            "format": "ballpit.demoset",
            "version": FORMAT_VERSION,
            "target": self.target,
            "hand_offset": list(self.hand_offset),
            "instances": self.instances,
            "seeds": self.seeds,
            "meta": self.meta,
        }

    def save(self, path: str | Path) -> Path:
        """Write the set as one compressed `.npz`; the same set always gives the same bytes."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        entries = {"header": np.frombuffer(json.dumps(self.header(), sort_keys=True).encode(), dtype=np.uint8)}
        entries.update({name: getattr(self, name) for name in _ARRAYS})
        return write_npz(path, entries, compress=True)

    @staticmethod
    def load(path: str | Path) -> DemoSet:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(bytes(data["header"]).decode())
                arrays = {name: data[name] for name in _ARRAYS}
        except (OSError, KeyError, ValueError, zipfile.BadZipFile) as err:
            raise DemoSetError(f"{path} is not a demo set ({_what_it_is(path, err)}): a demo set is the .npz file "
                               "`ballpit record demos --out DIR` writes (DIR/mug_handle.npz)") from None
        if header.get("format") != "ballpit.demoset" or header.get("version") != FORMAT_VERSION:
            raise DemoSetError(f"{path}: unsupported demo set format {header.get('format')} v{header.get('version')}")
        return DemoSet(
            target=header["target"],
            hand_offset=tuple(header["hand_offset"]),
            instances=list(header["instances"]),
            seeds=[int(s) for s in header["seeds"]],
            meta=header["meta"],
            **arrays,
        )


def _what_it_is(path: Path, err: Exception) -> str:
    """What a file that failed to load as a demo set is, in words (numpy's own message about
    pickles says nothing useful here)."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except OSError as exc:
        return f"unreadable: {exc.strerror or exc}"
    if head.startswith(b"\x89MCAP"):
        return "it is an MCAP file, an episode log"
    if not head.startswith(b"PK"):
        return "it is not an .npz archive"
    return f"an .npz archive without the demo set's arrays: {err}" if isinstance(err, KeyError) else f"a damaged .npz archive: {err}"


def default_demo_path(target: str = "handle", object_class: str = "mug") -> Path:
    """Where the shipped demo set of a target lives, e.g. `assets/demos/mug_handle.npz`."""
    return DEFAULT_DEMOS_DIR / f"{object_class}_{target}.npz"
