"""Screenshots of the Rerun web viewer, as a person sees it: one failed episode of each mode.

    .venv/bin/python scripts/view_screenshots.py RUN --out shots/ [--wait 150] [--modes a,b] [--size 1920x1200]
    .venv/bin/python scripts/view_screenshots.py EP.mcap [EP2.mcap ...] --out shots/

For each episode (with a run directory: the first failure of each primary mode, or of `--modes`)
it serves the episode's view (`ballpit replay view EP --serve-web`, free ports), opens it in
Debian's `chromium` headless with software WebGL (SwiftShader), lets it stream for `--wait`
seconds (about two minutes for a 40 s episode on two cores), then does what a person does: clicks
the time panel in the middle of the window the view selects around the failure (the cursor goes
to the failure's moment), and saves the page at `--size` as `<episode id>.png`. Chromium is driven
over its DevTools protocol with a small websocket client (no extra packages). Not part of CI: it
takes minutes and needs `apt-get install chromium`.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from urllib.parse import urlsplit

CHROMIUM_FLAGS = ["--headless", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox", "--disable-gpu",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"]


class DevTools:
    """A minimal websocket client for one page's DevTools endpoint (RFC 6455: text frames only)."""

    def __init__(self, url: str) -> None:
        parts = urlsplit(url)
        self.sock = socket.create_connection((parts.hostname, parts.port), timeout=60)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {parts.path} HTTP/1.1\r\nHost: {parts.netloc}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        reply = b""
        while b"\r\n\r\n" not in reply:
            reply += self.sock.recv(4096)
        if b" 101 " not in reply.split(b"\r\n", 1)[0]:
            raise RuntimeError(f"DevTools refused the websocket: {reply[:200]!r}")
        self.buffer = reply.split(b"\r\n\r\n", 1)[1]
        self.next_id = 0

    def _read(self, n: int) -> bytes:
        while len(self.buffer) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools closed the websocket")
            self.buffer += chunk
        out, self.buffer = self.buffer[:n], self.buffer[n:]
        return out

    def _message(self) -> dict:
        payload = b""
        while True:
            head = self._read(2)
            length = head[1] & 0x7F
            if length == 126:
                length = struct.unpack(">H", self._read(2))[0]
            elif length == 127:
                length = struct.unpack(">Q", self._read(8))[0]
            payload += self._read(length)
            if head[0] & 0x80:  # FIN
                return json.loads(payload)

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        data = json.dumps({"id": self.next_id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        n = len(data)
        head = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n) if n < 1 << 16
                                else bytes([0x80 | 127]) + struct.pack(">Q", n))
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))
        while True:
            message = self._message()
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def screenshot(url: str, out: Path, *, wait_s: float, size: tuple[int, int]) -> None:
    """Open `url` in headless chromium at `size`, wait `wait_s`, save the page as PNG at `out`."""
    port = _free_port()
    with tempfile.TemporaryDirectory(prefix="ballpit-chromium-") as profile:
        browser = subprocess.Popen(["chromium", *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--remote-debugging-port={port}",
                                    f"--window-size={size[0]},{size[1]}", "about:blank"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as reply:
                        pages = [p for p in json.load(reply) if p.get("type") == "page"]
                    if pages:
                        break
                except OSError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError("chromium did not open its DevTools port")
                time.sleep(0.5)
            page = DevTools(pages[0]["webSocketDebuggerUrl"])
            page.call("Emulation.setDeviceMetricsOverride", width=size[0], height=size[1], deviceScaleFactor=1, mobile=False)
            page.call("Page.navigate", url=url)
            time.sleep(wait_s)
            shot = base64.b64decode(page.call("Page.captureScreenshot", format="png")["data"])
            where = selection_centre(shot)
            if where is not None:  # a person clicks the failure's window on the time panel
                for kind in ("mousePressed", "mouseReleased"):
                    page.call("Input.dispatchMouseEvent", type=kind, x=where[0], y=where[1], button="left", clickCount=1)
                time.sleep(10)
                shot = base64.b64decode(page.call("Page.captureScreenshot", format="png")["data"])
            out.write_bytes(shot)
        finally:
            browser.terminate()
            browser.wait(timeout=30)


# The time panel draws a selected range in this colour (Rerun 0.41's dark theme).
SELECTION_RGB = (128, 173, 237)


def selection_centre(png: bytes) -> tuple[int, int] | None:
    """Where on the page to click to put the time cursor in the middle of the time panel's
    selected range: below the ruler (the topmost row of the lower half holding a run of at least
    20 pixels of `SELECTION_RGB`), in the streams, where a click sets the time (on the ruler it
    would grab the selection)."""
    from PIL import Image

    image = Image.open(io.BytesIO(png)).convert("RGB")
    width, height = image.size
    pixels = image.load()
    for y in range(height // 2, height):
        run = [x for x in range(width) if all(abs(c - s) <= 6 for c, s in zip(pixels[x, y], SELECTION_RGB))]
        if len(run) >= 20 and run[-1] - run[0] < 2 * len(run):
            return (run[0] + run[-1]) // 2, min(height - 5, y + 60)
    return None


def _episodes(paths: list[Path], modes: list[str] | None) -> list[Path]:
    if len(paths) != 1 or not paths[0].is_dir():
        return paths
    from ballpit.analysis.select import Selection, select_episodes
    from ballpit.analysis.table import episode_row

    chosen: dict[str, Path] = {}
    for path in select_episodes(paths[0], Selection("failed"))["path"]:
        mode = episode_row(path)["failure_mode"]
        if (modes is None or mode in modes) and mode not in chosen:
            chosen[mode] = Path(path)
    return list(chosen.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", type=Path, nargs="+", help="a run directory, or episode logs")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--wait", type=float, default=150.0, help="seconds the viewer streams before the screenshot")
    parser.add_argument("--modes", help="with a run: only these failure modes (comma-separated)")
    parser.add_argument("--size", default="1920x1200")
    args = parser.parse_args()
    from ballpit.replay.view import build_view

    size = tuple(int(x) for x in args.size.split("x"))
    args.out.mkdir(parents=True, exist_ok=True)
    for path in _episodes(args.paths, args.modes.split(",") if args.modes else None):
        result = build_view([path], args.out / f"{path.stem}.rrd", mode="serve")
        ep = result.episodes[0]
        with result.viewer as viewer:
            shot = args.out / f"{path.stem}.png"
            screenshot(viewer.url, shot, wait_s=args.wait, size=size)  # type: ignore[arg-type]
        print(f"{shot}: {ep.title}", flush=True)


if __name__ == "__main__":
    sys.exit(main())
