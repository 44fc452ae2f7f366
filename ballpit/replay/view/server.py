"""Serving a recording with Rerun's web viewer, bound to 127.0.0.1, as a child process.

    with stop_on_signals():                      # SIGTERM and SIGHUP end the command cleanly
        with serve_web(rrd) as viewer:           # free ports unless given
            print(viewer.url)
            viewer.wait()                        # until Ctrl-C, SIGTERM or SIGHUP

Leaving the `with` block by any path (a signal, Ctrl-C, an exception) stops the server, frees
its ports and removes its temporary recording.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType, TracebackType
from typing import IO
from urllib.parse import quote

from ballpit.errors import UserError

# Signals that end `replay view --serve-web` as Ctrl-C does: a service manager's stop, a closed terminal.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGHUP)


@dataclass
class WebViewer:
    """A Rerun web viewer process serving one .rrd on 127.0.0.1 (a context manager: leaving it
    stops the server)."""

    process: subprocess.Popen
    url: str
    rrd: Path
    stderr: IO[bytes]
    web_port: int
    grpc_port: int
    _tmp: tempfile.TemporaryDirectory | None = None

    def wait(self) -> int:
        """Until the server exits or Ctrl-C (then 0)."""
        try:
            return self.process.wait()
        except KeyboardInterrupt:
            return 0

    def error_tail(self) -> str:
        """The server's last line on stderr (why it exited)."""
        self.stderr.seek(0)
        lines = self.stderr.read().decode(errors="replace").strip().splitlines()
        return lines[-1] if lines else "no message"

    def close(self) -> None:
        """Stop the server and everything it started, then drop the temporary .rrd if any."""
        # The server runs in its own session: the whole process group is signalled, so nothing it
        # started outlives it.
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

    def __enter__(self) -> WebViewer:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


def _exit_on(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)  # the shell's convention for "ended by signal N"


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """Inside: SIGTERM and SIGHUP raise SystemExit (status 128 + the signal), so that every
    `with` and `finally` runs (the default action would end the process on the spot and leave
    the server running). The previous handlers come back on leaving."""
    previous = {sig: signal.signal(sig, _exit_on) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def check_ports_free(web_port: int | None, grpc_port: int | None) -> None:
    """Refuse a port asked for that another program holds: the viewer would fail to bind the web
    port while that program answers there, and its printed URL would be that program's."""
    for port, flag in ((web_port, "--web-port"), (grpc_port, "--grpc-port")):
        if port is not None and not port_free(port):
            raise UserError(f"{flag} {port}: another program listens on 127.0.0.1:{port}: choose another port, or leave "
                            f"{flag} out for a free one")


def port_free(port: int) -> bool:
    """Whether a server could bind 127.0.0.1:`port` now."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rerun_binary() -> str:
    """The viewer binary rerun-sdk ships (what `python -m rerun` runs as a child), run here
    directly so that the server is one process."""
    if "RERUN_CLI_PATH" in os.environ:  # rerun's own override
        return os.environ["RERUN_CLI_PATH"]
    import rerun_cli

    path = Path(rerun_cli.__file__).parent / "rerun"
    if not path.is_file():
        raise UserError(f"the Rerun viewer binary is missing ({path}): reinstall rerun-sdk")
    return str(path)


def _start(rrd: Path, web_port: int, grpc_port: int) -> WebViewer:
    command = [rerun_binary(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
               "--port", str(grpc_port), str(rrd)]
    # stderr goes to a file: a pipe nobody drains would fill up and stall a long-running server.
    stderr = tempfile.TemporaryFile()  # noqa: SIM115 (the viewer's lifetime: WebViewer.close closes it)
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True)
    proxy = quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return WebViewer(process, f"http://127.0.0.1:{web_port}/?url={proxy}", rrd, stderr, web_port, grpc_port)


def serve_web(rrd: Path, *, web_port: int | None = None, grpc_port: int | None = None, timeout_s: float = 30.0,
              tmp: tempfile.TemporaryDirectory | None = None) -> WebViewer:
    """Serve `rrd` with Rerun's web viewer, bound to 127.0.0.1 only, and wait until it answers.

    A port not given is a free one (so that any number of viewers can run at once); a port
    taken between choosing it and the server binding it is chosen again, twice at most.
    Rerun's Python `serve_web_viewer` has no bind address, so this runs the viewer binary, whose
    `--bind` keeps the viewer and its gRPC proxy off other interfaces.
    """
    check_ports_free(web_port, grpc_port)
    attempts = 1 if web_port is not None and grpc_port is not None else 3
    for attempt in range(1, attempts + 1):
        viewer = _start(rrd, web_port or free_port(), grpc_port or free_port())
        try:
            _wait_until_answering(viewer, timeout_s)
        except UserError:
            viewer.close()
            if attempt < attempts:
                continue
            if tmp is not None:
                tmp.cleanup()
            raise
        viewer._tmp = tmp
        break
    return viewer


def _wait_until_answering(viewer: WebViewer, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if viewer.process.poll() is not None:
            raise UserError(f"the Rerun web viewer exited ({viewer.process.returncode}): {viewer.error_tail()}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{viewer.web_port}/", timeout=1.0):
                return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            time.sleep(0.2)
    raise UserError(f"the Rerun web viewer did not answer on 127.0.0.1:{viewer.web_port} within {timeout_s:.0f} s")
