"""Render a local HTML file in headless Chromium and report what a user would see.

Chromium is driven through the Chrome DevTools Protocol over `--remote-debugging-pipe`
(NUL-separated JSON on file descriptors 3 and 4), so no port, no websocket library and no
race with other processes are involved. The page runs offline: every http(s)/ws(s) request is
blocked and recorded, so a page that needs the network shows up in `network_requests` (and,
usually, as console errors).

Collected: `console.error`/`console.assert` calls (Runtime.consoleAPICalled), uncaught
exceptions and unhandled rejections (Runtime.exceptionThrown), and browser-side errors such as
failed loads or WebGL failures (Log.entryAdded, level error). WebGL on a machine without a GPU
uses SwiftShader (`--enable-unsafe-swiftshader`, ANGLE's software backend).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
OFFLINE_SCHEMES = ("file:", "data:", "blob:", "about:", "chrome:", "devtools:")
STABLE_INTERVAL_S = 0.5
BLOCKED_URLS = ["http://*", "https://*", "ws://*", "wss://*"]
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-default-apps", "--disable-extensions", "--mute-audio", "--hide-scrollbars",
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--remote-debugging-pipe",
]

_ONTO_FDS_3_4 = ("import fcntl, os, sys; "
                 "r, w = (fcntl.fcntl(int(a), fcntl.F_DUPFD, 10) for a in sys.argv[1:3]); "
                 "os.dup2(r, 3); os.dup2(w, 4); os.execv(sys.argv[3], sys.argv[3:])")
"""Trampoline: put the pipe ends on the fds 3 and 4 that --remote-debugging-pipe expects
(copied above 9 first, so neither end is overwritten and dup2 clears close-on-exec)."""


def find_chromium() -> str | None:
    """Path of a Chromium/Chrome executable ($EPG_CHROMIUM first), or None."""
    override = os.environ.get("EPG_CHROMIUM")
    if override:
        return shutil.which(override) or (override if Path(override).is_file() else None)
    for name in CHROMIUM_NAMES:
        path = shutil.which(name)
        if path:
            return path
    return None


@dataclass
class BrowserResult:
    """What the page did: errors, blocked network requests, evaluated values, a screenshot."""

    screenshot_path: Path
    console_errors: list[str] = field(default_factory=list)
    console_warnings: list[str] = field(default_factory=list)
    network_requests: list[str] = field(default_factory=list)
    """URLs the page tried to fetch from the network (all blocked)."""
    evaluations: dict[str, Any] = field(default_factory=dict)
    """Value of each `evaluate` expression once the page settled."""
    ready: bool = True
    """False when `ready_js` never became true within the timeout."""
    stable: bool = False
    """True when the last two screenshots were identical (the page stopped changing)."""


class BrowserError(RuntimeError):
    """Chromium could not be started or stopped answering."""


class _Pipe:
    """A CDP connection over Chromium's debugging pipe: commands, replies and events."""

    def __init__(self, write_fd: int, read_fd: int) -> None:
        self._write = os.fdopen(write_fd, "wb", buffering=0)
        self._read_fd = read_fd
        self._next_id = 0
        self._replies: dict[int, dict[str, Any]] = {}
        self._cond = threading.Condition()
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        self._reader = threading.Thread(target=self._read_loop, daemon=True)
        self._reader.start()

    def _read_loop(self) -> None:
        buffer = b""
        with os.fdopen(self._read_fd, "rb", buffering=0) as f:
            while chunk := f.read(1 << 16):
                buffer += chunk
                *messages, buffer = buffer.split(b"\0")
                for raw in messages:
                    message = json.loads(raw)
                    if "id" in message:
                        with self._cond:
                            self._replies[message["id"]] = message
                            self._cond.notify_all()
                    else:
                        self.events.put(message)
        with self._cond:
            self._cond.notify_all()

    def send(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout: float = 30.0) -> dict[str, Any]:
        """Send one command and wait for its reply; raises BrowserError on a CDP error."""
        with self._cond:
            self._next_id += 1
            ident = self._next_id
        message: dict[str, Any] = {"id": ident, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        try:
            self._write.write(json.dumps(message).encode() + b"\0")
        except OSError as exc:
            raise BrowserError(f"Chromium closed its debugging pipe ({exc})") from None
        deadline = time.monotonic() + timeout
        with self._cond:
            while ident not in self._replies:
                left = deadline - time.monotonic()
                if left <= 0 or not self._reader.is_alive():
                    raise BrowserError(f"no reply from Chromium to {method}")
                self._cond.wait(min(left, 0.5))
            reply = self._replies.pop(ident)
        if "error" in reply:
            raise BrowserError(f"{method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    def close(self) -> None:
        self._write.close()


def _remote_object_text(obj: dict[str, Any]) -> str:
    if "value" in obj:
        return str(obj["value"])
    return str(obj.get("description") or obj.get("unserializableValue") or obj.get("type"))


def _exception_text(details: dict[str, Any]) -> str:
    exc = details.get("exception") or {}
    text = exc.get("description") or details.get("text", "exception")
    return f"uncaught: {text.splitlines()[0] if text else 'exception'}"


class _Collector:
    """Sorts CDP events into errors, warnings and network requests."""

    def __init__(self, result: BrowserResult) -> None:
        self.result = result

    def handle(self, event: dict[str, Any]) -> None:
        method, params = event.get("method"), event.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(_remote_object_text(a) for a in params.get("args", []))
            if params.get("type") in ("error", "assert"):
                self.result.console_errors.append(text)
            elif params.get("type") == "warning":
                self.result.console_warnings.append(text)
        elif method == "Runtime.exceptionThrown":
            self.result.console_errors.append(_exception_text(params.get("exceptionDetails", {})))
        elif method == "Log.entryAdded":
            entry = params.get("entry", {})
            text = f"{entry.get('source')}: {entry.get('text')} {entry.get('url', '')}".strip()
            if entry.get("level") == "error":
                self.result.console_errors.append(text)
            elif entry.get("level") == "warning":
                self.result.console_warnings.append(text)
        elif method == "Network.requestWillBeSent":
            url = params.get("request", {}).get("url", "")
            if not url.startswith(OFFLINE_SCHEMES):
                self.result.network_requests.append(url)


def render_in_browser(html_path: str | Path, png_path: str | Path, *, width: int = 1280,
                      height: int = 800, ready_js: str | None = None, settle_s: float = 1.0,
                      stable: bool = True, timeout_s: float = 60.0,
                      evaluate: dict[str, str] | None = None, chromium: str | None = None,
                      ) -> BrowserResult:
    """Open `html_path` offline in headless Chromium, wait, screenshot it to `png_path`.

    Waits until the document has loaded, then until the JS expression `ready_js` is truthy (when given),
    then `settle_s` more seconds, then (with `stable`) until two screenshots taken
    STABLE_INTERVAL_S apart are identical, so fade-ins and camera damping have ended.
    `evaluate` maps names to JS expressions whose values are read at the end (e.g.
    `document.querySelectorAll('canvas').length`).
    """
    executable = chromium or find_chromium()
    if executable is None:
        raise BrowserError("Chromium is not installed (apt-get install chromium)")
    url = Path(html_path).resolve().as_uri()
    png = Path(png_path)
    result = BrowserResult(screenshot_path=png)
    collector = _Collector(result)
    profile = tempfile.mkdtemp(prefix="epg-chromium-")
    to_chrome_r, to_chrome_w = os.pipe()
    from_chrome_r, from_chrome_w = os.pipe()
    command = [sys.executable, "-c", _ONTO_FDS_3_4, str(to_chrome_r), str(from_chrome_w), executable,
               *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}",
               "about:blank"]
    log = open(Path(profile) / "chromium.log", "wb")  # noqa: SIM115
    process = subprocess.Popen(command, pass_fds=(to_chrome_r, from_chrome_w),
                               stdin=subprocess.DEVNULL, stdout=log, stderr=log)
    os.close(to_chrome_r)
    os.close(from_chrome_w)
    pipe = _Pipe(to_chrome_w, from_chrome_r)
    try:
        try:
            target = pipe.send("Target.createTarget", {"url": "about:blank"}, timeout=timeout_s)
        except BrowserError:
            tail = (Path(profile) / "chromium.log").read_bytes()[-2000:].decode(errors="replace")
            raise BrowserError(f"Chromium ({executable}) did not start: {tail}") from None
        session = pipe.send("Target.attachToTarget", {"targetId": target["targetId"], "flatten": True})[
            "sessionId"]
        for domain in ("Runtime", "Log", "Network", "Page"):
            pipe.send(f"{domain}.enable", session=session)
        pipe.send("Network.setBlockedURLs", {"urls": BLOCKED_URLS}, session=session)
        pipe.send("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False},
                  session=session)
        pipe.send("Page.navigate", {"url": url}, session=session)

        def evaluate_js(expression: str) -> Any:
            """The expression's value; None when it throws or the page is between documents."""
            try:
                reply = pipe.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                                       "awaitPromise": True}, session=session)
            except BrowserError:
                return None
            if "exceptionDetails" in reply:
                return None
            return reply.get("result", {}).get("value")

        def pump(until: float) -> None:
            while True:
                left = until - time.monotonic()
                try:
                    collector.handle(pipe.events.get(timeout=max(0.0, min(left, 0.1))))
                except queue.Empty:
                    if left <= 0:
                        return

        deadline = time.monotonic() + timeout_s
        loaded_js = f"document.readyState === 'complete' && location.href === {json.dumps(url)}"
        while not evaluate_js(loaded_js) and time.monotonic() < deadline:
            pump(time.monotonic() + 0.1)
        if ready_js is not None:
            result.ready = False
            while time.monotonic() < deadline:
                if evaluate_js(ready_js):
                    result.ready = True
                    break
                pump(time.monotonic() + 0.2)
        pump(time.monotonic() + settle_s)

        def screenshot() -> bytes:
            shot = pipe.send("Page.captureScreenshot", {"format": "png"}, session=session,
                             timeout=timeout_s)
            return base64.b64decode(shot["data"])

        image, previous = screenshot(), b""
        while stable and image != previous and time.monotonic() < deadline:
            pump(time.monotonic() + STABLE_INTERVAL_S)
            previous, image = image, screenshot()
        result.stable = image == previous
        png.write_bytes(image)
        result.evaluations = {name: evaluate_js(js) for name, js in (evaluate or {}).items()}
        pump(time.monotonic())
        with contextlib.suppress(BrowserError):
            pipe.send("Browser.close", timeout=10)
    finally:
        pipe.close()
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log.close()
        shutil.rmtree(profile, ignore_errors=True)
    return result
