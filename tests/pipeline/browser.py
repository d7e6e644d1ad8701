"""A headless Chromium for the report's browser tests, driven over the DevTools protocol, and stopped with
every process it started. Chromium comes from scripts/install_browser.sh; without it the tests skip."""

from __future__ import annotations

import base64
import json
import os
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = Path(os.environ.get("SHAPEFLOW_CHROMIUM", "/usr/bin/chromium"))


class DevTools:
    """A minimal Chrome DevTools Protocol client over the `websockets` sync client."""

    def __init__(self, url: str):
        from websockets.sync.client import connect

        self.ws = connect(url, max_size=None, open_timeout=30)
        self.events: list[dict] = []
        self._id = 0

    def call(self, method: str, session: str | None = None, timeout: float = 60.0, **params) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        self.ws.send(json.dumps(msg))
        deadline = time.monotonic() + timeout
        while True:
            reply = json.loads(self.ws.recv(timeout=max(deadline - time.monotonic(), 0.01)))
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def evaluate(self, session: str, expression: str):
        r = self.call("Runtime.evaluate", session, expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise RuntimeError(f"page JS failed: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, session: str, expression: str, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while not self.evaluate(session, expression):
            if time.monotonic() > deadline:
                raise TimeoutError(f"page never satisfied {expression!r} within {timeout} s")
            time.sleep(0.2)

    def close(self) -> None:
        self.ws.close()


def _processes_mentioning(marker: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if marker.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def _group_alive(proc: subprocess.Popen) -> bool:
    proc.poll()  # reap the leader, or its zombie keeps the group alive
    try:
        os.killpg(proc.pid, 0)
    except ProcessLookupError:
        return False
    return True


def _wait(condition, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)
    return True


def _stop_browser(proc: subprocess.Popen, marker: str) -> None:
    """Stop the browser's process group (SIGTERM, then SIGKILL), then by PID any process that left the
    group (crashpad handlers re-parent to init) and carries our temp folder on its command line."""
    _wait(lambda: not _group_alive(proc), 5.0)  # after Browser.close the browser exits by itself
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if not _group_alive(proc):
            break
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        _wait(lambda: not _group_alive(proc), 5.0)
    for pid in _processes_mentioning(marker):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=10)
    assert _wait(lambda: not _processes_mentioning(marker), 5.0), "chromium processes survived the test"


def start_browser():
    """Yield one headless Chromium (its own profile and HOME in a temp folder), stopped at the end with
    every process it started: its process group, then any helper (crashpad) that left the group,
    found by the temp folder on its command line."""
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} not installed (run scripts/install_browser.sh)")
    with tempfile.TemporaryDirectory(prefix="shapeflow-chromium-") as tmp:
        profile = Path(tmp) / "profile"
        env = dict(os.environ, HOME=tmp, XDG_CONFIG_HOME=f"{tmp}/config", XDG_CACHE_HOME=f"{tmp}/cache")
        args = [
            str(CHROMIUM),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--enable-unsafe-swiftshader",
            "--use-angle=swiftshader",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-crash-reporter",
            "--disable-extensions",
            "--mute-audio",
            "--hide-scrollbars",
            "--window-size=1280,900",
            f"--user-data-dir={profile}",
            "--remote-debugging-port=0",
            "--remote-allow-origins=*",
            "about:blank",
        ]
        with open(Path(tmp) / "chromium.log", "wb") as log:
            # start_new_session: the browser leads its own process group, which _stop_browser ends.
            proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        client = None
        try:
            port_file = profile / "DevToolsActivePort"
            deadline = time.monotonic() + 60
            while not (port_file.exists() and len(port_file.read_text().split()) == 2):
                if proc.poll() is not None or time.monotonic() > deadline:
                    log_text = (Path(tmp) / "chromium.log").read_text(errors="replace")[-2000:]
                    pytest.fail(f"chromium did not start (exit {proc.poll()}):\n{log_text}")
                time.sleep(0.1)
            port, path = port_file.read_text().split()
            client = DevTools(f"ws://127.0.0.1:{port}{path}")
            yield client
        finally:
            if client is not None:
                try:
                    client.call("Browser.close", timeout=10)
                except Exception:
                    pass
                client.close()
            _stop_browser(proc, tmp)


def open_page(browser: DevTools, html_path: Path) -> tuple[str, int]:
    """Open the page in a fresh tab; returns the tab's session and the index of its first event."""
    target = browser.call("Target.createTarget", url="about:blank")["targetId"]
    session = browser.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
    for domain in ("Page", "Runtime", "Log", "Network"):
        browser.call(f"{domain}.enable", session)
    start = len(browser.events)
    browser.call("Page.navigate", session, url=html_path.resolve().as_uri())
    browser.wait_for(session, "document.readyState === 'complete'")
    return session, start


def page_problems(browser: DevTools, session: str, start: int) -> tuple[list[str], list[str]]:
    """(console errors and uncaught exceptions, URLs requested that are not file:// or data:)."""
    errors, remote = [], []
    for ev in browser.events[start:]:
        if ev.get("sessionId") != session:
            continue
        m, p = ev.get("method"), ev.get("params", {})
        if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            errors.append("console: " + " ".join(str(a.get("value", a.get("description"))) for a in p["args"]))
        elif m == "Runtime.exceptionThrown":
            errors.append("exception: " + json.dumps(p["exceptionDetails"])[:500])
        elif m == "Log.entryAdded" and p["entry"].get("level") == "error":
            errors.append(f"log: {p['entry'].get('text')} {p['entry'].get('url', '')}")
        elif m == "Network.requestWillBeSent":
            url = p["request"]["url"]
            if not url.startswith(("file://", "data:")):
                remote.append(url)
    return errors, remote


def canvas_screenshot(browser: DevTools, session: str, out: Path):
    from PIL import Image

    rect = browser.evaluate(
        session,
        """(() => { const c = document.querySelector('#viewer canvas');
        c.scrollIntoView(); const r = c.getBoundingClientRect();
        return {x: r.left + scrollX, y: r.top + scrollY, width: r.width, height: r.height}; })()""",
    )
    shot = browser.call(
        "Page.captureScreenshot", session, format="png", captureBeyondViewport=True, clip={**rect, "scale": 1}
    )
    out.write_bytes(base64.b64decode(shot["data"]))
    return np.asarray(Image.open(out).convert("RGB"))
