"""A real headless Chromium, driven over the Chrome DevTools Protocol, to look at a report as a
reader's browser does: load the page, collect console errors and network requests, evaluate
expressions in the page, take a full-page screenshot and print it to PDF.

Used by the report's tests (``tests/test_html_report.py``) and by
``scripts/report_screenshot.py`` (the README's screenshot); the package itself never starts a
browser. The protocol runs over a pipe (``--remote-debugging-pipe``: commands on the child's
file descriptor 3, answers and events on 4, each message JSON ending in a NUL byte), so no port
is opened and no WebSocket client is needed. Protocol reference:
https://chromedevtools.github.io/devtools-protocol/ .

The browser is started with a fresh ``--user-data-dir`` (removed afterwards) and with
networking features off: ``--headless --no-sandbox --disable-gpu
--disable-background-networking --disable-component-update --disable-sync --no-first-run``.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-default-apps",
    "--disable-extensions",
    "--hide-scrollbars",
    "--mute-audio",
)


def find_chromium() -> str | None:
    """The path of a Chromium-family browser on PATH (``INSCAL_FG_CHROMIUM`` first), or None."""
    env = os.environ.get("INSCAL_FG_CHROMIUM")
    if env and shutil.which(env):
        return shutil.which(env)
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class BrowserError(RuntimeError):
    """The browser failed to start, answered with an error, or timed out."""


class Chromium:
    """``with Chromium() as b: page = b.open(url)``; see :meth:`open`."""

    def __init__(self, binary: str | None = None, timeout_s: float = 60.0) -> None:
        self.binary = binary or find_chromium()
        if self.binary is None:
            raise BrowserError("no Chromium on PATH (apt-get install chromium)")
        self.timeout_s = timeout_s
        self._id = 0
        self._buffer = b""
        self.events: list[dict[str, Any]] = []

    # -- process ---------------------------------------------------------------------------
    def __enter__(self) -> Chromium:
        self._profile = tempfile.mkdtemp(prefix="inscal_fg_chromium_")
        to_child_r, self._to_child = os.pipe()  # we write commands, it reads fd 3
        self._from_child, from_child_w = os.pipe()  # it writes fd 4, we read
        # the child's fds 3 and 4 must be exactly these ends: in the child, copy both above
        # any low number first (either may itself be 3 or 4), then into place
        to_r, from_w = to_child_r, from_child_w

        def place_fds() -> None:
            a = fcntl.fcntl(to_r, fcntl.F_DUPFD, 10)
            b = fcntl.fcntl(from_w, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [
                self.binary,
                *FLAGS,
                "--remote-debugging-pipe",
                f"--user-data-dir={self._profile}",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            preexec_fn=place_fds,
            pass_fds=(3, 4),  # kept open in the child after place_fds
        )
        os.close(to_child_r)
        os.close(from_child_w)
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self.proc.poll() is None:
                try:
                    self._send("Browser.close", {}, wait=False)
                    self.proc.wait(timeout=10)
                except (BrowserError, OSError, subprocess.TimeoutExpired):
                    self.proc.kill()
                    self.proc.wait(timeout=10)
        finally:
            for fd in (self._to_child, self._from_child):
                try:
                    os.close(fd)
                except OSError:
                    pass
            if self.proc.stderr is not None:
                self.proc.stderr.close()
            shutil.rmtree(self._profile, ignore_errors=True)

    # -- protocol --------------------------------------------------------------------------
    def _read_message(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError("timed out waiting for the browser")
            ready, _, _ = select.select([self._from_child], [], [], left)
            if not ready:
                continue
            chunk = os.read(self._from_child, 1 << 20)
            if not chunk:
                raise BrowserError(f"the browser exited (code {self.proc.poll()})")
            self._buffer += chunk
        raw, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(raw)

    def _send(
        self,
        method: str,
        params: dict[str, Any] | None = None,
        session: str | None = None,
        wait: bool = True,
    ) -> dict[str, Any]:
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        if not wait:
            return {}
        deadline = time.monotonic() + self.timeout_s
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def _wait_event(self, method: str, session: str, deadline: float) -> dict[str, Any]:
        for ev in self.events:
            if ev.get("method") == method and ev.get("sessionId") == session:
                return ev
        while True:
            ev = self._read_message(deadline)
            self.events.append(ev)
            if ev.get("method") == method and ev.get("sessionId") == session:
                return ev

    # -- a page ----------------------------------------------------------------------------
    def open(self, url: str, width: int = 1200, height: int = 900) -> Page:
        """Load ``url`` in a new tab and wait for its load event; returns a :class:`Page`."""
        target = self._send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self._send("Target.attachToTarget", {"targetId": target, "flatten": True})[
            "sessionId"
        ]
        for domain in ("Page", "Runtime", "Log", "Network"):
            self._send(f"{domain}.enable", {}, session)
        self._send(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
            session,
        )
        self._send("Page.navigate", {"url": url}, session)
        self._wait_event("Page.loadEventFired", session, time.monotonic() + self.timeout_s)
        return Page(self, session)


class Page:
    """A loaded tab: :meth:`evaluate`, :meth:`console_errors`, :meth:`requests`,
    :meth:`screenshot`, :meth:`pdf`."""

    def __init__(self, browser: Chromium, session: str) -> None:
        self.browser = browser
        self.session = session

    def _events(self, method: str) -> list[dict[str, Any]]:
        return [
            e["params"]
            for e in self.browser.events
            if e.get("method") == method and e.get("sessionId") == self.session
        ]

    def set_viewport(self, width: int, height: int, media: str | None = None) -> None:
        """Resize the page's viewport (CSS px); ``media`` ``"print"`` or ``"screen"``."""
        self.browser._send(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
            self.session,
        )
        if media is not None:
            self.browser._send("Emulation.setEmulatedMedia", {"media": media}, self.session)

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page (returned by value)."""
        r = self.browser._send(
            "Runtime.evaluate",
            {"expression": expression, "returnByValue": True, "awaitPromise": True},
            self.session,
        )
        if "exceptionDetails" in r:
            raise BrowserError(f"evaluate: {r['exceptionDetails'].get('text')}")
        return r["result"].get("value")

    def console_errors(self) -> list[str]:
        """Console errors, uncaught exceptions and browser log errors seen so far (e.g. a
        resource that failed to load)."""
        out = []
        for p in self._events("Runtime.consoleAPICalled"):
            if p.get("type") in ("error", "assert"):
                out.append(" ".join(str(a.get("value", a.get("description"))) for a in p["args"]))
        for p in self._events("Runtime.exceptionThrown"):
            out.append(str(p["exceptionDetails"].get("text")))
        for p in self._events("Log.entryAdded"):
            if p["entry"].get("level") == "error":
                out.append(f"{p['entry'].get('text')} ({p['entry'].get('url', '')})")
        for p in self._events("Network.loadingFailed"):
            out.append(f"loading failed: {p.get('errorText')}")
        return out

    def requests(self) -> list[str]:
        """URLs of every request the page made (the page itself included)."""
        return [p["request"]["url"] for p in self._events("Network.requestWillBeSent")]

    def screenshot(self, path: str | os.PathLike, full_page: bool = True) -> bytes:
        """A PNG of the page (the whole length with ``full_page``), written to ``path``."""
        params: dict[str, Any] = {"format": "png", "captureBeyondViewport": full_page}
        if full_page:
            m = self.browser._send("Page.getLayoutMetrics", {}, self.session)
            size = m.get("cssContentSize") or m["contentSize"]
            params["clip"] = {
                "x": 0,
                "y": 0,
                "width": size["width"],
                "height": size["height"],
                "scale": 1,
            }
        data = base64.b64decode(
            self.browser._send("Page.captureScreenshot", params, self.session)["data"]
        )
        Path(path).write_bytes(data)
        return data

    def pdf(self) -> bytes:
        """The page printed to PDF as a reader's "Print to PDF" does (A4, CSS page size)."""
        r = self.browser._send(
            "Page.printToPDF", {"preferCSSPageSize": True, "printBackground": True}, self.session
        )
        return base64.b64decode(r["data"])
