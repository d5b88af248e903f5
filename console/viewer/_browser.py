"""A headless Chromium driven over the DevTools protocol, for the real-browser test and the
demo's screenshot. Only the Python standard library and ``websockets`` (a viser dependency).

Chromium runs in its own process group with a fresh profile directory; ``close()`` ends that
group (SIGTERM, then SIGKILL) and deletes the profile, so nothing outlives a test.
"""

from __future__ import annotations

import base64
import contextlib
import io
import itertools
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

CHROMIUM = "/usr/bin/chromium"
# The flags measured to render viser's WebGL scene headless (docs: DESIGN.md §5).
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--use-gl=angle",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-dev-shm-usage",
)


def find_chromium() -> str | None:
    """Path of a Chromium executable, or None."""
    for cand in (os.environ.get("DEFORMPAM_CHROMIUM"), CHROMIUM, shutil.which("chromium")):
        if cand and os.path.exists(cand) and os.access(cand, os.X_OK):
            return cand
    return None


class HeadlessChromium:
    """One headless Chromium page at a fixed viewport size (CSS pixels = screenshot pixels)."""

    def __init__(
        self, width: int = 1280, height: int = 800, executable: str | None = None, timeout: float = 20.0
    ):
        exe = executable or find_chromium()
        if exe is None:
            raise FileNotFoundError("chromium not found (apt-get install chromium)")
        self.width, self.height, self.timeout = width, height, timeout
        self._ids = itertools.count(1)
        self._profile = tempfile.mkdtemp(prefix="deformpam-chromium-")
        self._proc: subprocess.Popen | None = None
        self._ws = None
        try:
            self._proc = subprocess.Popen(
                [exe, *FLAGS, f"--user-data-dir={self._profile}", "--remote-debugging-address=127.0.0.1",
                 "--remote-debugging-port=0", f"--window-size={width},{height}", "about:blank"],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True,
            )  # fmt: skip
            port = self._devtools_port()
            self._ws = self._connect_page(port)
            self.call(
                "Emulation.setDeviceMetricsOverride",
                width=width,
                height=height,
                deviceScaleFactor=1,
                mobile=False,
            )
        except BaseException:
            self.close()
            raise

    # ----- plumbing ------------------------------------------------------------------------
    def _devtools_port(self) -> int:
        marker = Path(self._profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if self._proc is not None and self._proc.poll() is not None:
                raise RuntimeError(f"chromium exited early with code {self._proc.returncode}")
            with contextlib.suppress(FileNotFoundError, ValueError, IndexError):
                return int(marker.read_text().split()[0])
            time.sleep(0.05)
        raise TimeoutError("chromium did not open its DevTools port")

    def _connect_page(self, port: int):
        from websockets.sync.client import connect

        deadline = time.monotonic() + self.timeout
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                if pages:
                    return connect(pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=self.timeout)
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError("chromium has no page to drive")
            time.sleep(0.1)

    def call(self, method: str, **params) -> dict:
        """Send one DevTools command and wait for its result (events in between are dropped)."""
        msg_id = next(self._ids)
        self._ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"DevTools {method} timed out")
            reply = json.loads(self._ws.recv(timeout=left))
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise RuntimeError(f"DevTools {method} failed: {reply['error']}")
                return reply.get("result", {})

    # ----- page actions --------------------------------------------------------------------
    def navigate(self, url: str) -> None:
        self.call("Page.navigate", url=url)

    def evaluate(self, expression: str):
        return (
            self.call("Runtime.evaluate", expression=expression, returnByValue=True)
            .get("result", {})
            .get("value")
        )

    def screenshot_png(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def screenshot(self) -> np.ndarray:
        """The page as uint8 RGB (height, width, 3)."""
        import matplotlib.image

        img = matplotlib.image.imread(io.BytesIO(self.screenshot_png()), format="png")
        return (img[..., :3] * 255 + 0.5).astype(np.uint8)

    def stable_screenshot(
        self, max_s: float = 25.0, interval: float = 1.0, tol: float = 0.5
    ) -> tuple[np.ndarray, bytes]:
        """Screenshots until two in a row agree (mean |difference| <= ``tol`` grey levels):
        viser fades new objects in and software WebGL is slow, so the first frames are pale.
        Returns the last image (RGB) and its PNG bytes."""
        import matplotlib.image

        deadline = time.monotonic() + max_s
        prev = None
        while True:
            png = self.screenshot_png()
            img = (matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3] * 255 + 0.5).astype(
                np.uint8
            )
            if prev is not None and np.abs(img.astype(np.int16) - prev).mean() <= tol:
                return img, png
            if time.monotonic() > deadline:
                return img, png
            prev = img.astype(np.int16)
            time.sleep(interval)

    def click(self, x: float, y: float) -> None:
        """A left click at CSS pixel (x, y): move, press, release."""
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y)
        self.call(
            "Input.dispatchMouseEvent", type="mousePressed", x=x, y=y, button="left", buttons=1, clickCount=1
        )
        self.call(
            "Input.dispatchMouseEvent", type="mouseReleased", x=x, y=y, button="left", buttons=0, clickCount=1
        )

    def close(self) -> None:
        """End the browser's whole process group and delete its profile (idempotent)."""
        if self._ws is not None:
            with contextlib.suppress(Exception):
                self._ws.close()
            self._ws = None
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
        if proc is not None:
            # Renderer / GPU helpers share the group and may outlive the main process briefly.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> HeadlessChromium:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def project(camera, point: np.ndarray) -> tuple[float, float]:
    """Pixel (x, y) of a world point in a viser client's view.

    ``camera`` is a ``viser.CameraHandle``: its pose (wxyz, position) maps OpenCV camera
    coordinates (x right, y down, z forward) to world; fov is vertical, in radians."""
    w, x, y, z = np.asarray(camera.wxyz, dtype=np.float64)
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    p = rot.T @ (np.asarray(point, dtype=np.float64) - np.asarray(camera.position, dtype=np.float64))
    if p[2] <= 0:
        raise ValueError(f"point {tuple(point)} is behind the camera")
    h, wid = float(camera.image_height), float(camera.image_width)
    f = (h / 2) / np.tan(camera.fov / 2)
    return float(wid / 2 + f * p[0] / p[2]), float(h / 2 + f * p[1] / p[2])


def screenshot_viewer(viewer, out: str | Path, width: int = 1280, height: int = 800) -> Path:
    """Open ``viewer`` in headless Chromium, wait until the page is connected and the picture
    stops changing, and save it as a PNG."""
    out = Path(out)
    with HeadlessChromium(width, height) as browser:
        browser.navigate(viewer.url)
        deadline = time.monotonic() + browser.timeout
        while not viewer.server.get_clients() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        out.write_bytes(browser.stable_screenshot()[1])
    return out
