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
from collections.abc import Callable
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
        self._write_lock = threading.Lock()
        self._unanswered: set[int] = set()
        self.events: queue.Queue[dict[str, Any]] = queue.Queue()
        self.intercept: Callable[[dict[str, Any]], None] | None = None
        """Called on the reader thread for each event before it is queued (it may `post`)."""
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
                            if message["id"] in self._unanswered:
                                self._unanswered.discard(message["id"])
                                continue
                            self._replies[message["id"]] = message
                            self._cond.notify_all()
                    else:
                        if self.intercept is not None:
                            self.intercept(message)
                        self.events.put(message)
        with self._cond:
            self._cond.notify_all()

    def _write_command(self, method: str, params: dict[str, Any] | None, session: str | None,
                       answered: bool = True) -> int:
        with self._cond:
            self._next_id += 1
            ident = self._next_id
            if not answered:
                self._unanswered.add(ident)
        message: dict[str, Any] = {"id": ident, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        try:
            with self._write_lock:
                self._write.write(json.dumps(message).encode() + b"\0")
        except OSError as exc:
            raise BrowserError(f"Chromium closed its debugging pipe ({exc})") from None
        return ident

    def post(self, method: str, params: dict[str, Any] | None = None, session: str | None = None) -> None:
        """Send one command without waiting for its reply (safe on the reader thread)."""
        self._write_command(method, params, session, answered=False)

    def send(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout: float = 30.0) -> dict[str, Any]:
        """Send one command and wait for its reply; raises BrowserError on a CDP error."""
        ident = self._write_command(method, params, session)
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
    """Sorts CDP events into errors, warnings and network requests (URLs under `allowed`
    prefixes, e.g. a test's own server on 127.0.0.1, are not network requests)."""

    def __init__(self, result: BrowserResult, allowed: tuple[str, ...] = ()) -> None:
        self.result = result
        self.allowed = allowed

    def local(self, url: str) -> bool:
        return url.startswith(OFFLINE_SCHEMES) or any(url.startswith(a) for a in self.allowed)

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
            if not self.local(url):
                self.result.network_requests.append(url)


class BrowserPage:
    """Headless Chromium on one page, driven step by step (open, wait, type, press, click,
    screenshot); what the page logs or fetches is collected in `result`.

    Every http(s)/ws(s) request is blocked and recorded, except under `allow` URL prefixes
    (e.g. `("http://127.0.0.1:PORT/",)` for a test's own server): those go through the Fetch
    domain, which lets requests to the allowed origin continue and fails all others.
    """

    def __init__(self, png_path: str | Path, *, width: int = 1280, height: int = 800,
                 timeout_s: float = 60.0, chromium: str | None = None, allow: tuple[str, ...] = ()) -> None:
        self.executable = chromium or find_chromium()
        if self.executable is None:
            raise BrowserError("Chromium is not installed (apt-get install chromium)")
        self.width, self.height, self.timeout_s, self.allow = width, height, timeout_s, allow
        self.result = BrowserResult(screenshot_path=Path(png_path))
        self.collector = _Collector(self.result, allow)
        self.deadline = time.monotonic() + timeout_s

    def __enter__(self) -> BrowserPage:
        self.profile = tempfile.mkdtemp(prefix="epg-chromium-")
        to_chrome_r, to_chrome_w = os.pipe()
        from_chrome_r, from_chrome_w = os.pipe()
        command = [sys.executable, "-c", _ONTO_FDS_3_4, str(to_chrome_r), str(from_chrome_w),
                   str(self.executable), *CHROMIUM_FLAGS, f"--user-data-dir={self.profile}",
                   f"--window-size={self.width},{self.height}", "about:blank"]
        self.log = open(Path(self.profile) / "chromium.log", "wb")
        self.process = subprocess.Popen(command, pass_fds=(to_chrome_r, from_chrome_w),
                                        stdin=subprocess.DEVNULL, stdout=self.log, stderr=self.log)
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        self.pipe = _Pipe(to_chrome_w, from_chrome_r)
        try:
            self._attach()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _attach(self) -> None:
        try:
            target = self.pipe.send("Target.createTarget", {"url": "about:blank"}, timeout=self.timeout_s)
        except BrowserError:
            tail = (Path(self.profile) / "chromium.log").read_bytes()[-2000:].decode(errors="replace")
            raise BrowserError(f"Chromium ({self.executable}) did not start: {tail}") from None
        self.session = self.pipe.send("Target.attachToTarget",
                                      {"targetId": target["targetId"], "flatten": True})["sessionId"]
        for domain in ("Runtime", "Log", "Network", "Page"):
            self.send(f"{domain}.enable")
        if self.allow:
            self.pipe.intercept = self._intercept
            self.send("Fetch.enable", {"patterns": [{"urlPattern": "*"}]})
        else:
            self.send("Network.setBlockedURLs", {"urls": BLOCKED_URLS})
        self.send("Emulation.setDeviceMetricsOverride",
                  {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False})

    def __exit__(self, *exc: object) -> None:
        with contextlib.suppress(BrowserError, OSError):
            self.pipe.send("Browser.close", timeout=10)
        self.pipe.close()
        try:
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        self.log.close()
        shutil.rmtree(self.profile, ignore_errors=True)

    def send(self, method: str, params: dict[str, Any] | None = None,
             timeout: float = 30.0) -> dict[str, Any]:
        return self.pipe.send(method, params, session=self.session, timeout=timeout)

    def _intercept(self, event: dict[str, Any]) -> None:
        """Let requests under `allow` through and fail the others (on the reader thread, so a
        navigation waiting for its request never waits for the test's thread)."""
        if event.get("method") != "Fetch.requestPaused":
            return
        params = event["params"]
        url = params.get("request", {}).get("url", "")
        with contextlib.suppress(BrowserError):
            if self.collector.local(url):
                self.pipe.post("Fetch.continueRequest", {"requestId": params["requestId"]}, self.session)
            else:
                self.pipe.post("Fetch.failRequest", {"requestId": params["requestId"],
                                                     "errorReason": "BlockedByClient"}, self.session)

    def _handle(self, event: dict[str, Any]) -> None:
        self.collector.handle(event)

    def pump(self, seconds: float = 0.0) -> None:
        """Handle the page's events for `seconds` (at least those already queued)."""
        until = time.monotonic() + seconds
        while True:
            left = until - time.monotonic()
            try:
                self._handle(self.pipe.events.get(timeout=max(0.0, min(left, 0.1))))
            except queue.Empty:
                if left <= 0:
                    return

    def evaluate(self, expression: str) -> Any:
        """The expression's value; None when it throws or the page is between documents."""
        try:
            reply = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                                   "awaitPromise": True})
        except BrowserError:
            return None
        if "exceptionDetails" in reply:
            return None
        return reply.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float | None = None) -> bool:
        """Pump events until the JS `expression` is truthy; False on timeout."""
        deadline = min(self.deadline, time.monotonic() + (timeout_s or self.timeout_s))
        while time.monotonic() < deadline:
            if self.evaluate(expression):
                return True
            self.pump(0.1)
        return bool(self.evaluate(expression))

    def open(self, url: str) -> bool:
        """Navigate to `url` and wait until its document has loaded."""
        self.send("Page.navigate", {"url": url})
        return self.wait_for(f"document.readyState === 'complete' && location.href === {json.dumps(url)}")

    def type_text(self, text: str) -> None:
        """Type into the focused element, as a keyboard would."""
        self.send("Input.insertText", {"text": text})
        self.pump()

    def press(self, key: str = "Enter") -> None:
        """Press and release one key (Enter, Tab, Escape, ArrowDown...)."""
        codes = {"Enter": 13, "Tab": 9, "Escape": 27, "ArrowDown": 40, "ArrowUp": 38, " ": 32}
        base = {"key": key, "code": key, "windowsVirtualKeyCode": codes.get(key, 0)}
        text = {"Enter": "\r", " ": " "}.get(key)
        self.send("Input.dispatchKeyEvent", {"type": "keyDown", **base, **({"text": text} if text else {})})
        self.send("Input.dispatchKeyEvent", {"type": "keyUp", **base})
        self.pump()

    def click(self, selector: str) -> bool:
        """A real mouse click at the centre of the first element matching `selector`."""
        box = self.evaluate(f"(() => {{ const e = document.querySelector({json.dumps(selector)}); if (!e) "
                            "return null; e.scrollIntoView({block: 'center'}); const r = "
                            "e.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()")
        if not box:
            return False
        x, y = box
        for kind in ("mousePressed", "mouseReleased"):
            self.send("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left",
                                                   "clickCount": 1})
        self.pump()
        return True

    def screenshot(self, path: str | Path | None = None, stable: bool = True) -> bytes:
        """A PNG of the page (with `stable`: once two shots STABLE_INTERVAL_S apart agree)."""
        def shot() -> bytes:
            return base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"},
                                              timeout=self.timeout_s)["data"])

        image, previous = shot(), b""
        while stable and image != previous and time.monotonic() < self.deadline:
            self.pump(STABLE_INTERVAL_S)
            previous, image = image, shot()
        self.result.stable = image == previous
        out = Path(path) if path is not None else self.result.screenshot_path
        out.write_bytes(image)
        return image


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
    with BrowserPage(png_path, width=width, height=height, timeout_s=timeout_s, chromium=chromium) as page:
        page.open(Path(html_path).resolve().as_uri())
        if ready_js is not None:
            page.result.ready = page.wait_for(ready_js)
        page.pump(settle_s)
        page.screenshot(stable=stable)
        page.result.evaluations = {name: page.evaluate(js) for name, js in (evaluate or {}).items()}
        page.pump()
    return page.result
