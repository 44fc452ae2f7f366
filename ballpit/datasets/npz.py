"""`.npz` files that are the same bytes whenever the same arrays are written.

`numpy.savez` stamps every member with the time it was written, so two builds of the same data
differ in their bytes and no file hash can name a data set. Here members carry a fixed date, a
fixed creating system and no file mode, and are written in the order given; `compress=False`
(stored members) also keeps the bytes independent of the zlib version.
"""

from __future__ import annotations

import io
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

_EPOCH = (1980, 1, 1, 0, 0, 0)  # the earliest date a zip member can carry


def write_npz(path: str | Path, arrays: Mapping[str, np.ndarray], *, compress: bool = False) -> Path:
    """Write `arrays` (in their order) as an .npz readable by `numpy.load`; returns the path.
    The file is written beside `path` and renamed into place: a crash leaves no half file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    with zipfile.ZipFile(tmp, "w") as archive:
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.ascontiguousarray(array), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_EPOCH)
            info.create_system = 3  # unix, whatever system writes it
            info.compress_type = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
            archive.writestr(info, buffer.getvalue())
    os.replace(tmp, path)
    return path
