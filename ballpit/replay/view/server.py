"""Serving a recording with Rerun's web viewer, bound to 127.0.0.1, as a child process."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import IO
from urllib.parse import quote

from ballpit.errors import UserError


@dataclass
class WebViewer:
    """A `rerun --serve-web` process serving one .rrd on 127.0.0.1."""

    process: subprocess.Popen
    url: str
    rrd: Path
    stderr: IO[bytes]
    _tmp: tempfile.TemporaryDirectory | None = None

    def wait(self) -> int:
        return self.process.wait()

    def error_tail(self) -> str:
        """The server's last line on stderr (why it exited)."""
        self.stderr.seek(0)
        lines = self.stderr.read().decode(errors="replace").strip().splitlines()
        return lines[-1] if lines else "no message"

    def close(self) -> None:
        """Stop the server and everything it started, then drop the temporary .rrd if any."""
        # `python -m rerun` runs the viewer binary as a child: stopping the wrapper alone would
        # leave the server running, so the whole process group (its own session) is signalled.
        for sig in (signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, sig)
            try:
                self.process.wait(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
        self.stderr.close()
        if self._tmp is not None:
            self._tmp.cleanup()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve_web(rrd: Path, *, web_port: int = 9090, grpc_port: int = 9876, timeout_s: float = 30.0,
              tmp: tempfile.TemporaryDirectory | None = None) -> WebViewer:
    """Serve `rrd` with Rerun's web viewer, bound to 127.0.0.1 only, and wait until it answers.

    Rerun's Python `serve_web_viewer` has no bind address, so this runs the `rerun` CLI, whose
    `--bind` keeps the viewer and its gRPC proxy off other interfaces.
    """
    command = [sys.executable, "-m", "rerun", "--serve-web", "--bind", "127.0.0.1",
               "--web-viewer-port", str(web_port), "--port", str(grpc_port), str(rrd)]
    # stderr goes to a file: a pipe nobody drains would fill up and stall a long-running server.
    stderr = tempfile.TemporaryFile()  # noqa: SIM115 (the viewer's lifetime: WebViewer.close closes it)
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
    proxy = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    viewer = WebViewer(process, f"http://127.0.0.1:{web_port}/?url={proxy}", rrd, stderr, tmp)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            message = viewer.error_tail()
            viewer.close()
            raise UserError(f"the Rerun web viewer exited ({process.returncode}): {message}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=1.0):
                return viewer
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            time.sleep(0.2)
    viewer.close()
    raise UserError(f"the Rerun web viewer did not answer on 127.0.0.1:{web_port} within {timeout_s:.0f} s")
