"""Drive the viewer from outside: a server in a subprocess and headless Chromium.

Used by the browser tests (``tests/test_viewer_browser.py``), the responsiveness
benchmark (``scripts/bench_viewer.py``) and the screenshots of ``docs/viewer.md``.
Chromium is Debian's (``/usr/bin/chromium`` and ``/usr/bin/chromedriver``, installed
by ``scripts/bootstrap.sh``), driven by Selenium with those paths given, so that
Selenium Manager downloads nothing; the profile is a fresh temporary folder.
"""

from __future__ import annotations

import base64
import io
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync",
                  "--disable-dev-shm-usage", "--window-size=1000,820")
URL_LINE = re.compile(r"at (http://127\.0\.0\.1:\d+/)")


class ViewerServer:
    """``isomitsuba view SOURCE --no-browser --port 0 ARGS`` in a subprocess."""

    def __init__(self, source, *args, timeout: float = 120, env=None):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "isomitsuba.cli", "view", str(source), "--no-browser",
             "--port", "0", *map(str, args)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self.lines, self.url = [], None
        deadline = time.monotonic() + timeout
        while self.url is None:
            line = self.proc.stdout.readline()
            if not line:
                self.stop()
                raise RuntimeError("the viewer exited before serving:\n" + "".join(self.lines))
            self.lines.append(line)
            match = URL_LINE.search(line)
            if match:
                self.url = match.group(1)
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError("the viewer did not print its URL in time")

    def rss_mib(self) -> float:
        """The server's resident memory, MiB (Linux ``/proc``)."""
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        return float("nan")

    @property
    def port(self) -> int:
        return int(self.url.rstrip("/").rsplit(":", 1)[1])

    def stop(self) -> str:
        """Stop the server (SIGTERM, then SIGKILL); returns what it printed."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        rest = self.proc.stdout.read() if self.proc.stdout else ""
        self.lines.append(rest or "")
        return "".join(self.lines)


def chromium(*extra_flags):
    """A headless Chromium (Selenium WebDriver) with a fresh profile and
    ``CHROMIUM_FLAGS`` plus ``extra_flags``; ``quit()`` it."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS + extra_flags:
        options.add_argument(flag)
    profile = tempfile.mkdtemp(prefix="isomitsuba-chromium-")
    options.add_argument(f"--user-data-dir={profile}")
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_script_timeout(300)
    return driver


def wait_for(driver, script: str, timeout: float = 60, poll: float = 0.02):
    """Poll the JavaScript expression ``script`` until it is truthy; return its value."""
    deadline = time.monotonic() + timeout
    while True:
        value = driver.execute_script(f"return ({script});")
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for: {script}")
        time.sleep(poll)


def canvas_pixels(driver) -> np.ndarray:
    """The page's image as shown (the canvas), uint8 RGB."""
    from PIL import Image
    url = driver.execute_script("return document.getElementById('view').toDataURL('image/png');")
    data = base64.b64decode(url.split(",", 1)[1])
    return np.array(Image.open(io.BytesIO(data)).convert("RGB"))


def fetch(driver, path: str) -> bytes:
    """GET ``path`` from the page's origin inside the browser (the page's downloads)."""
    script = """
        const done = arguments[arguments.length - 1];
        fetch(arguments[0]).then(async r => {
            const b = new Uint8Array(await r.arrayBuffer());
            let s = ""; for (let i = 0; i < b.length; i += 8192)
                s += String.fromCharCode.apply(null, b.subarray(i, i + 8192));
            done([r.status, btoa(s)]);
        }).catch(e => done([0, String(e)]));"""
    status, body = driver.execute_async_script(script, path)
    if status != 200:
        raise RuntimeError(f"GET {path}: status {status}: "
                           f"{base64.b64decode(body).decode(errors='replace') if status else body}")
    return base64.b64decode(body)


def screenshot(driver, path):
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    driver.save_screenshot(str(path))
