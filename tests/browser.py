"""A headless Chromium driven over the Chrome DevTools protocol on a pipe, for the live page's test.

Debian's ``chromium-headless-shell`` (or ``chromium``) is started with ``--remote-debugging-pipe``: the
protocol's JSON messages, each ended by a NUL byte, go in on file descriptor 3 and come out on 4. No
WebSocket, no port, no extra Python package, and nothing downloads a browser of its own (as Playwright's
installer does). Every call has a deadline.
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import json
import os
import select
import shutil
import signal
import tempfile
import time
from pathlib import Path
from typing import Any

CANDIDATES = ("chromium-headless-shell", "chromium", "chromium-browser")
CALL_TIMEOUT_S = 30.0


def find_chromium() -> str | None:
    """The browser to use: $VRFB_EMS_CHROMIUM, else the first of `CANDIDATES` on the PATH."""
    given = os.environ.get("VRFB_EMS_CHROMIUM")
    if given:
        return given if shutil.which(given) else None
    for name in CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


class BrowserError(RuntimeError):
    """The browser died, did not answer in time, or a page script threw."""


PROBE_TIMEOUT_S = 20.0


def browser_unusable(binary: str | None) -> str | None:
    """Why no test can drive `binary` (None when one can): not installed, or a binary that does not start
    and answer the DevTools protocol within `PROBE_TIMEOUT_S` (a stub, a snap wrapper, a broken install)."""
    if binary is None:
        return (
            "no headless Chromium here: apt-get install chromium-headless-shell (Debian), or set "
            "VRFB_EMS_CHROMIUM to a Chromium binary"
        )
    try:
        with Browser(binary) as browser:
            browser.call("Browser.getVersion", session=False, timeout_s=PROBE_TIMEOUT_S)
    except (BrowserError, OSError) as exc:
        return f"{binary} does not answer as a headless Chromium within {PROBE_TIMEOUT_S:g} s: {exc}"[:300]
    return None


class Browser:
    """One headless browser with one page (a tab), driven over the DevTools protocol."""

    def __init__(self, binary: str, width: int = 1280, height: int = 1500) -> None:
        self._profile = tempfile.TemporaryDirectory(prefix="vrfb-ems-chromium-")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        # fds 3 and 4 of the child; the sandbox needs user namespaces that containers and CI runners as
        # root often lack, and the page is our own on loopback: --no-sandbox.
        args = [binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--mute-audio",
                "--hide-scrollbars", f"--user-data-dir={self._profile.name}", "--remote-debugging-pipe",
                f"--window-size={width},{height}", "about:blank"]  # fmt: skip
        # The child's fds 3 and 4 (from copies at 10 and above, which no dup2 below can overwrite); every
        # other descriptor of this process is close-on-exec (PEP 446), so the child gets only these.
        keep = [fcntl.fcntl(fd, fcntl.F_DUPFD_CLOEXEC, 10) for fd in (to_child_r, from_child_w)]
        os.close(to_child_r)
        os.close(from_child_w)
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 - open as long as the browser, closed by close()
        actions = [(os.POSIX_SPAWN_DUP2, keep[0], 3), (os.POSIX_SPAWN_DUP2, keep[1], 4),
                   (os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                   (os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0),
                   (os.POSIX_SPAWN_DUP2, self._stderr.fileno(), 2)]  # fmt: skip
        try:
            self.pid = os.posix_spawn(binary, args, os.environ, file_actions=actions)
        finally:
            for fd in keep:
                os.close(fd)
        self._next_id = 0
        self._buffer = b""
        self._session: str | None = None
        self.width, self.height = width, height

    # -- the protocol

    def call(self, method: str, params: dict[str, Any] | None = None, *, timeout_s: float = CALL_TIMEOUT_S,
             session: bool = True) -> dict[str, Any]:  # fmt: skip
        """Send one command and wait for its answer (events in between are dropped)."""
        self._next_id += 1
        message: dict[str, Any] = {"id": self._next_id, "method": method, "params": params or {}}
        if session and self._session is not None:
            message["sessionId"] = self._session
        try:
            os.write(self._to_child, json.dumps(message).encode() + b"\0")
        except OSError as exc:
            raise BrowserError(f"the browser is gone ({exc}): {self.stderr_tail()}") from exc
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._next_id:
                    if "error" in reply:
                        raise BrowserError(f"{method}: {reply['error']}")
                    result: dict[str, Any] = reply.get("result", {})
                    return result
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError(f"{method}: no answer within {timeout_s:g} s")
            ready, _, _ = select.select([self._from_child], [], [], left)
            if ready:
                chunk = os.read(self._from_child, 1 << 20)
                if not chunk:
                    raise BrowserError(f"the browser closed its pipe: {self.stderr_tail()}")
                self._buffer += chunk

    def open(self, url: str) -> None:
        """Attach to the browser's tab, size it, and load `url` (until the document is complete)."""
        targets = self.call("Target.getTargets", session=False)["targetInfos"]
        page = next(t for t in targets if t["type"] == "page")
        self._session = self.call("Target.attachToTarget", {"targetId": page["targetId"], "flatten": True},
                                  session=False)["sessionId"]  # fmt: skip
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False})  # fmt: skip
        self.call("Page.enable")
        self.call("Page.navigate", {"url": url})
        self.wait_for("document.readyState === 'complete'", timeout_s=CALL_TIMEOUT_S)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (awaited when it is a promise)."""
        reply = self.call("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                               "awaitPromise": True})  # fmt: skip
        if "exceptionDetails" in reply:
            raise BrowserError(f"{expression[:80]}: {reply['exceptionDetails'].get('text')}")
        return reply.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float = CALL_TIMEOUT_S, every_s: float = 0.1) -> Any:
        """Evaluate `expression` until it is truthy; its value. BrowserError after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"not within {timeout_s:g} s: {expression}")
            time.sleep(every_s)

    def screenshot(self, path: Path) -> Path:
        """The whole page as a PNG."""
        bottom = "Math.ceil(document.body.lastElementChild.getBoundingClientRect().bottom + 16)"
        height = int(
            self.evaluate(f"Math.min({bottom}, document.documentElement.scrollHeight)") or self.height
        )
        data = self.call("Page.captureScreenshot", {
            "format": "png", "captureBeyondViewport": True,
            "clip": {"x": 0, "y": 0, "width": self.width, "height": height, "scale": 1},
        })["data"]  # fmt: skip
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(data))
        return path

    # -- the process

    def stderr_tail(self) -> str:
        with contextlib.suppress(OSError):
            self._stderr.seek(0)
            return self._stderr.read()[-1500:].decode("utf-8", "replace")
        return ""

    def close(self) -> None:
        with contextlib.suppress(BrowserError, OSError):
            self.call("Browser.close", session=False, timeout_s=5.0)
        if not self._reaped(10.0):
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)
            self._reaped(10.0)
        for fd in (self._to_child, self._from_child):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._stderr.close()
        self._profile.cleanup()

    def _reaped(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                pid, _ = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:
                return True
            if pid:
                return True
            time.sleep(0.05)
        return False

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
