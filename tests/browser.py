"""A small headless-Chromium driver for the viewer tests (DevTools protocol over a pipe).

Chromium is started with ``--remote-debugging-pipe``: it reads DevTools commands from file
descriptor 3 and writes replies and events to descriptor 4, one JSON message per NUL-terminated
chunk. This needs nothing beyond the standard library (no websocket client, no chromedriver).

    with Browser() as b:
        page = b.open("file:///.../index.html#view=3")     # waits for the load event
        page.evaluate("mgan.ready", await_promise=True)
        png = page.screenshot(clip=page.rect("#live-canvas"))
        page.requests, page.console_errors                 # what the page asked for / logged

As a script (also how ``docs/viewer.png`` is made):

    python tests/browser.py PAGE.html --hash view=3 --out shot.png [--element SELECTOR | --top PX]
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import json
import os
import re
import select
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")

# Headless, offline, no first-run work; SwiftShader gives WebGL2 without a GPU.
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--no-default-browser-check", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--disable-extensions",
         "--disable-default-apps", "--mute-audio", "--hide-scrollbars",
         "--force-color-profile=srgb", "--use-gl=angle", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--remote-debugging-pipe"]


def find_chromium() -> str | None:
    """Path of a Chromium executable (``MGAN_CHROMIUM`` first), or ``None``."""
    env = os.environ.get("MGAN_CHROMIUM")
    if env:
        return env if Path(env).is_file() else shutil.which(env)
    return next((p for p in map(shutil.which, CANDIDATES) if p), None)


class BrowserError(RuntimeError):
    pass


class Page:
    """One tab, attached through a flat DevTools session."""

    def __init__(self, browser: Browser, session: str):
        self.browser = browser
        self.session = session
        self.requests: list[str] = []          # every URL the page requested
        self.console_errors: list[str] = []    # console.error, uncaught exceptions, log errors
        self.console: list[str] = []           # every console message

    def send(self, method: str, params: dict | None = None, timeout: float = 60) -> dict:
        return self.browser.send(method, params, session=self.session, timeout=timeout)

    def on_event(self, msg: dict) -> None:
        method, p = msg.get("method"), msg.get("params", {})
        if method == "Network.requestWillBeSent":
            self.requests.append(p["request"]["url"])
        elif method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in p["args"])
            self.console.append(f"{p['type']}: {text}")
            if p["type"] in ("error", "assert"):
                self.console_errors.append(text)
        elif method == "Runtime.exceptionThrown":
            d = p["exceptionDetails"]
            self.console_errors.append(d.get("exception", {}).get("description", d.get("text")))
        elif method == "Log.entryAdded":
            e = p["entry"]
            self.console.append(f"log {e['level']}: {e['text']}")
            if e["level"] == "error":
                self.console_errors.append(f"{e['text']} {e.get('url', '')}".strip())

    def navigate(self, url: str, timeout: float = 60) -> None:
        self.browser.events_seen.clear()
        self.send("Page.navigate", {"url": url})
        self.browser.wait_event("Page.loadEventFired", self.session, timeout)

    def evaluate(self, expression: str, await_promise: bool = False, timeout: float = 60):
        r = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                           "awaitPromise": await_promise}, timeout=timeout)
        if "exceptionDetails" in r:
            d = r["exceptionDetails"]
            raise BrowserError(f"{expression}: {d.get('exception', {}).get('description', d)}")
        return r["result"].get("value")

    def rect(self, selector: str) -> dict:
        """The element's box in CSS pixels of the page (for a screenshot clip)."""
        r = self.evaluate(f"(() => {{ const e = document.querySelector({json.dumps(selector)});"
                          " if (!e) return null; e.scrollIntoView();"
                          " const r = e.getBoundingClientRect();"
                          " return {x: r.left + scrollX, y: r.top + scrollY,"
                          " width: r.width, height: r.height}; })()")
        if r is None:
            raise BrowserError(f"no element {selector}")
        return r

    def screenshot(self, clip: dict | None = None, full_page: bool = False) -> bytes:
        """PNG bytes of the viewport, of ``clip`` (CSS pixels), or of the whole page."""
        params: dict = {"format": "png", "captureBeyondViewport": bool(full_page or clip)}
        if clip is not None:
            params["clip"] = {**clip, "scale": 1}
        elif full_page:
            m = self.send("Page.getLayoutMetrics")
            size = m.get("cssContentSize", m.get("contentSize"))
            params["clip"] = {"x": 0, "y": 0, "width": size["width"],
                              "height": size["height"], "scale": 1}
        return base64.b64decode(self.send("Page.captureScreenshot", params)["data"])


class Browser:
    """Headless Chromium over ``--remote-debugging-pipe``; a context manager."""

    def __init__(self, executable: str | None = None, extra_flags=(), width: int = 1200,
                 height: int = 900, net_log: str | os.PathLike | None = None):
        self.executable = executable or find_chromium()
        if self.executable is None:
            raise BrowserError("no Chromium executable found")
        self.extra_flags = list(extra_flags)
        self.size = (width, height)
        self.net_log = net_log
        self.proc = None
        self._id = 0
        self._buf = b""
        self.events_seen: list[dict] = []
        self.pages: dict[str, Page] = {}

    def __enter__(self) -> Browser:
        self.profile = tempfile.mkdtemp(prefix="mgan-chromium-")
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()

        def fds():                     # in the child: its fd 3 reads, fd 4 writes
            r = fcntl.fcntl(to_child_r, fcntl.F_DUPFD, 10)   # out of the way of 3 and 4
            w = fcntl.fcntl(from_child_w, fcntl.F_DUPFD, 10)
            os.dup2(r, 3)
            os.dup2(w, 4)

        flags = FLAGS + [f"--user-data-dir={self.profile}",
                         f"--window-size={self.size[0]},{self.size[1]}"] + self.extra_flags
        if self.net_log:
            flags.append(f"--log-net-log={self.net_log}")
        # stderr to a file: a pipe read only at the end would fill and block Chromium
        self._stderr = tempfile.TemporaryFile()
        try:
            self.proc = subprocess.Popen([self.executable, *flags, "about:blank"],
                                         stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                         stderr=self._stderr, preexec_fn=fds,
                                         close_fds=False)
        except OSError:
            for fd in (to_child_r, to_child_w, from_child_r, from_child_w):
                os.close(fd)
            self._stderr.close()
            shutil.rmtree(self.profile, ignore_errors=True)
            raise
        os.close(to_child_r)
        os.close(from_child_w)
        self._w, self._r = to_child_w, from_child_r
        os.set_blocking(self._r, True)
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self.proc is None:
            return
        try:
            self.send("Browser.close", timeout=10)
        except Exception:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for fd in (self._w, self._r):
            try:
                os.close(fd)
            except OSError:
                pass
        self._stderr.seek(0)
        self.stderr = self._stderr.read().decode(errors="replace")
        self._stderr.close()
        self.proc = None
        shutil.rmtree(self.profile, ignore_errors=True)

    # -- protocol ---------------------------------------------------------------------------

    def _read_message(self, deadline: float) -> dict:
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError("Chromium did not answer in time")
            ready, _, _ = select.select([self._r], [], [], left)
            if not ready:
                continue
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise BrowserError("Chromium closed the DevTools pipe (did it crash?)")
            self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def _dispatch(self, msg: dict) -> None:
        self.events_seen.append(msg)
        page = self.pages.get(msg.get("sessionId"))
        if page is not None:
            page.on_event(msg)

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 60) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        data = json.dumps(msg).encode() + b"\0"
        while data:
            data = data[os.write(self._w, data):]
        deadline = time.monotonic() + timeout
        while True:
            reply = self._read_message(deadline)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise BrowserError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self._dispatch(reply)

    def wait_event(self, method: str, session: str | None, timeout: float = 60) -> dict:
        for msg in self.events_seen:
            if msg.get("method") == method and msg.get("sessionId") == session:
                return msg
        deadline = time.monotonic() + timeout
        while True:
            msg = self._read_message(deadline)
            self._dispatch(msg)
            if msg.get("method") == method and msg.get("sessionId") == session:
                return msg

    def open(self, url: str, timeout: float = 60) -> Page:
        """A new tab with network, console and log events recorded, navigated to ``url``."""
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target,
                                                       "flatten": True})["sessionId"]
        page = Page(self, session)
        self.pages[session] = page
        for domain in ("Page", "Network", "Runtime", "Log"):
            page.send(f"{domain}.enable")
        page.send("Emulation.setDeviceMetricsOverride", {
            "width": self.size[0], "height": self.size[1], "deviceScaleFactor": 1,
            "mobile": False})
        page.navigate(url, timeout)
        return page


def offsite_requests(urls, folder: str | os.PathLike) -> list[str]:
    """The URLs that leave the page's folder: any scheme but data:/blob:/about:, or a file
    outside ``folder``."""
    base = Path(folder).resolve().as_uri().rstrip("/") + "/"
    bad = []
    for u in urls:
        if u.startswith(("data:", "blob:", "about:")):
            continue
        if u.startswith("file://") and u.split("#")[0].startswith(base):
            continue
        bad.append(u)
    return bad


def net_log_page_requests(path: str | os.PathLike) -> list[str]:
    """URLs a web page asked the network stack for, from a Chromium net log
    (``--log-net-log``): URL requests started with a page origin as initiator or with a
    ``file://`` page as their network isolation key. The browser's own background requests
    (initiator "not an origin": time, accounts, suggestions) are not the page's and are left
    out; ``file://`` and ``data:`` loads of the page itself never reach the network stack."""
    text = Path(path).read_text(errors="replace")
    try:
        log = json.loads(text)
    except ValueError:                 # a log cut short: close its event list
        log = json.loads(text.rstrip().rstrip(",") + "]}")
    start = log["constants"]["logEventTypes"]["URL_REQUEST_START_JOB"]
    out = []
    for e in log.get("events", []):
        p = e.get("params") or {}
        if e.get("type") != start or "url" not in p:
            continue
        initiator = str(p.get("initiator", ""))
        nik = str(p.get("network_isolation_key", ""))
        if initiator != "not an origin" or nik.startswith("file://"):
            out.append(p["url"])
    return out


def net_log_urls(path: str | os.PathLike) -> list[str]:
    """Every http(s)/ws(s)/ftp URL in a Chromium net log (``--log-net-log``)."""
    text = Path(path).read_text(errors="replace") if Path(path).is_file() else ""
    return sorted(set(re.findall(r'"((?:https?|wss?|ftp)://[^"]*)"', text)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Screenshot a page in headless Chromium.")
    ap.add_argument("page", help="HTML file")
    ap.add_argument("--hash", default="", help="URL fragment, e.g. view=3")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--element", help="CSS selector to clip to (default: the whole page)")
    ap.add_argument("--top", type=int, help="only the first TOP CSS pixels of the page")
    ap.add_argument("--width", type=int, default=1200)
    ap.add_argument("--height", type=int, default=900)
    args = ap.parse_args(argv)
    url = Path(args.page).resolve().as_uri() + (f"#{args.hash}" if args.hash else "")
    with Browser(width=args.width, height=args.height) as b:
        page = b.open(url)
        page.evaluate("window.mgan ? mgan.ready : null", await_promise=True)
        clip = page.rect(args.element) if args.element else \
            ({"x": 0, "y": 0, "width": args.width, "height": args.top} if args.top else None)
        page.evaluate("window.scrollTo(0, 0)")
        png = page.screenshot(clip=clip, full_page=clip is None)
    Path(args.out).write_bytes(png)
    if page.console_errors:
        print("console errors:", *page.console_errors, sep="\n  ", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
