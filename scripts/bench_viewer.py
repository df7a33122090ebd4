"""Responsiveness of ``isomitsuba view`` in a real browser (issue 16, item 3).

Starts ``isomitsuba view data/brainsmall.den`` (512 x 512) and headless Debian Chromium,
and measures, in the page:

1. iso change -> new image: the slider is moved (an ``input`` event) and the time runs
   until the first frame reflecting that request is drawn on the canvas (page clock,
   ``performance.now``); ``--iso-changes`` changes, each waiting for the previous one.
2. orbit frames/s: pointer events at 60 Hz drag across the image for ``--orbit-s``
   seconds; frames drawn per second during the drag, and at which resolution.
3. memory over ``--interactions`` requests (orbit, pan, zoom, iso, colour, still in
   turn, each waiting for its frame): the server's resident memory (``/proc``) and the
   page's JS heap (after a forced garbage collection).
4. kernels compiled while interacting: a second server with ``ISOMITSUBA_VIEW_STATS=1``
   (Dr.Jit's kernel history, counted from after the warm-up) replays phases 1 to 3
   (``--kernel-interactions`` requests). The history keeps every launch's record, which
   costs time and memory, so phases 1-3 run on a server without it.

Prints the machine (CPU model, ISA flags, cores, load average), every number and a
verdict against the issue's targets: iso <= 100 ms (median), orbit >= 15 frames/s,
0 recompiles, memory flat (server: growth from the 10 % mark to the end < 5 % and
< 50 MiB; page: JS heap growth < 5 MiB).
The other developers' work shares this machine: the load average is printed with the
numbers, and the timings are only as good as that.

    .venv/bin/python scripts/bench_viewer.py [--iso-changes 40] [--orbit-s 4]
                                             [--interactions 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from isomitsuba.viewer.browser import ViewerServer, chromium, wait_for  # noqa: E402

ISO_TARGET_MS, ORBIT_TARGET_FPS = 100.0, 15.0

DRAG_JS = """
const done = arguments[arguments.length - 1];
const [seconds, dx] = [arguments[0], arguments[1]];
const c = document.getElementById('view'), r = c.getBoundingClientRect();
let x = r.left + 100, y = r.top + r.height / 2, t0 = performance.now();
const ev = (type) => c.dispatchEvent(new PointerEvent(type, {pointerId: 7, bubbles: true,
    clientX: x, clientY: y, button: 0, buttons: 1, pointerType: 'mouse', isPrimary: true}));
const frames0 = viewer.frames, sizes = {};
ev('pointerdown');
const timer = setInterval(() => {
  x += dx; ev('pointermove');
  if (viewer.lastFrame) sizes[viewer.lastFrame.width + 'x' + viewer.lastFrame.height] = 1;
  if (performance.now() - t0 > seconds * 1000) {
    clearInterval(timer);
    const elapsed = (performance.now() - t0) / 1000, frames = viewer.frames - frames0;
    ev('pointerup');
    done({frames, elapsed, sizes: Object.keys(sizes)});
  }
}, 1000 / 60);
"""


def machine() -> dict:
    info = {"python": platform.python_version(), "cores": os.cpu_count()}
    try:
        text = Path("/proc/cpuinfo").read_text()
        info["cpu"] = next(l.split(":", 1)[1].strip() for l in text.splitlines()
                           if l.startswith("model name"))
        flags = next(l.split(":", 1)[1].split() for l in text.splitlines()
                     if l.startswith("flags"))
        info["isa"] = " ".join(f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f")
                               if f in flags)
    except (OSError, StopIteration):
        pass
    info["loadavg"] = " ".join(f"{v:.2f}" for v in os.getloadavg())
    return info


def stats(url) -> dict:
    with urllib.request.urlopen(url + "stats", timeout=60) as r:
        return json.loads(r.read())


KINDS = ["{type: 'camera', op: 'orbit', dx: 9, dy: 2}",
         "{type: 'iso', surface: 0, value: 35 + Math.random() * 30}",
         "{type: 'camera', op: 'pan', dx: 2, dy: -1}",
         "{type: 'camera', op: 'zoom', dx: 0, dy: 30 * (Math.random() - 0.5)}",
         "{type: 'colour', surface: 0, rgb: [Math.random(), 0.6, 0.5]}",
         "{type: 'still'}"]


def open_page(driver, server):
    driver.get(server.url)
    wait_for(driver, "window.viewer && viewer.lastFrame && viewer.lastFrame.spp >= 16")


def iso_changes(driver, count):
    """Move the slider ``count`` times, each after the previous change's image."""
    for k in range(count):
        value = 30 + (k % 2) * 30 + k * 0.1
        driver.execute_script(
            "const s = document.getElementById('iso'); s.value = arguments[0];"
            "s.dispatchEvent(new Event('input'));", value)
        wait_for(driver, f"viewer.isoLatencies.length >= {k + 1}", poll=0.002)
    return (driver.execute_script("return viewer.isoLatencies"),
            driver.execute_script("return viewer.isoRenderMs"))


def orbit(driver, seconds):
    wait_for(driver, "viewer.lastFrame.spp >= 16")
    return driver.execute_async_script(DRAG_JS, seconds, 4)


LOOP_JS = """
const done = arguments[arguments.length - 1];
const [n, start, kinds] = [arguments[0], arguments[1], arguments[2].map((k) => eval(`() => (${k})`))];
let i = 0;
function next() {
  if (i >= n) { done(i); return; }
  const id = viewer.send(kinds[(start + i++) % kinds.length]());
  const wait = () => (viewer.lastFrame.ack >= id ? next() : setTimeout(wait, 1));
  wait();
}
next();
"""


def interactions(driver, count, on_mark=None):
    """``count`` requests in turn from KINDS, each waiting for its frame, sent by a loop
    in the page (Selenium round trips per request would add their own garbage to the
    page's heap); ``on_mark()`` after every tenth."""
    marks, done = [], 0
    chunk = max(1, count // 10)
    while done < count:
        n = min(chunk, count - done)
        driver.execute_async_script(LOOP_JS, n, done, KINDS)
        done += n
        if on_mark:
            marks.append((done, *on_mark()))
    return marks


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iso-changes", type=int, default=40)
    parser.add_argument("--orbit-s", type=float, default=4.0)
    parser.add_argument("--interactions", type=int, default=1000)
    parser.add_argument("--kernel-interactions", type=int, default=120)
    parser.add_argument("--volume", default=str(ROOT / "data" / "brainsmall.den"))
    args = parser.parse_args()

    print("isomitsuba view responsiveness (scripts/bench_viewer.py)")
    for key, value in machine().items():
        print(f"  {key:8s} {value}")
    verdicts = []
    env = {k: v for k, v in os.environ.items() if k != "ISOMITSUBA_VIEW_STATS"}

    # ---------------- Phases 1-3: a plain server
    t0 = time.perf_counter()
    server = ViewerServer(args.volume, "--max-spp", "16", env=env)
    print(f"  server   {server.url} ready in {time.perf_counter() - t0:.1f} s "
          f"(load + warm-up compile)")
    driver = chromium("--js-flags=--expose-gc")    # window.gc() before heap readings
    try:
        open_page(driver, server)
        size = driver.execute_script("return viewer.state.size")
        lo, hi = driver.execute_script("return viewer.state.range")
        print(f"  image    {size[0]}x{size[1]}, volume range {lo}..{hi}")

        lat, render = iso_changes(driver, args.iso_changes)
        lat_sorted = sorted(lat)
        median, p90 = statistics.median(lat), lat_sorted[int(0.9 * (len(lat) - 1))]
        print(f"\n1. iso change -> image drawn ({len(lat)} changes): median {median:.1f} ms, "
              f"p90 {p90:.1f} ms, min {lat_sorted[0]:.1f}, max {lat_sorted[-1]:.1f}")
        print(f"   of which the server's render pass (render + readback, 512x512, 1 spp): "
              f"median {statistics.median(render):.1f} ms; the rest is set_iso, encoding, "
              f"the websocket, decoding and drawing")
        verdicts.append(("iso change <= 100 ms (median)", median <= ISO_TARGET_MS))

        drag = orbit(driver, args.orbit_s)
        fps = drag["frames"] / drag["elapsed"]
        print(f"2. orbit: {drag['frames']} frames in {drag['elapsed']:.2f} s = {fps:.1f} "
              f"frames/s while dragging at 60 Hz; frame sizes seen {drag['sizes']} "
              f"(the film is reduced while dragging when frames are slow; full "
              f"{size[0]}x{size[1]} when still)")
        verdicts.append(("orbit >= 15 frames/s", fps >= ORBIT_TARGET_FPS))

        def mark():
            heap = driver.execute_script(
                "if (window.gc) window.gc();"
                "return performance.memory ? performance.memory.usedJSHeapSize : 0")
            return server.rss_mib(), heap / 2 ** 20
        t_start = time.perf_counter()
        marks = interactions(driver, args.interactions, mark)
        elapsed = time.perf_counter() - t_start
        print(f"3. memory over {args.interactions} interactions ({elapsed:.1f} s, "
              f"{1000 * elapsed / args.interactions:.1f} ms per request + frame):")
        for n, rss, heap in marks:
            print(f"     after {n:5d}: server RSS {rss:8.1f} MiB, page JS heap {heap:6.1f} MiB")
        growth = marks[-1][1] - marks[0][1]
        flat = growth < 50 and growth < 0.05 * marks[0][1]
        print(f"     server RSS growth from the first mark to the last: {growth:+.1f} MiB")
        verdicts.append(("memory flat (server RSS)", flat))
        heap_growth = marks[-1][2] - marks[0][2]
        print(f"     page JS heap growth: {heap_growth:+.2f} MiB")
        verdicts.append(("memory flat (page JS heap grows < 5 MiB)", heap_growth < 5))
    finally:
        driver.quit()
        server.stop()

    # ---------------- Phase 4: kernels, on a server with Dr.Jit's kernel history
    server = ViewerServer(args.volume, "--max-spp", "16",
                          env={**env, "ISOMITSUBA_VIEW_STATS": "1"})
    driver = chromium()
    try:
        open_page(driver, server)
        before = stats(server.url)
        iso_changes(driver, min(args.iso_changes, 20))
        orbit(driver, min(args.orbit_s, 2.0))
        interactions(driver, args.kernel_interactions)
        after = stats(server.url)
        launched = after["launched"] - before["launched"]
        compiled = after["compiled"] - before["compiled"]
        print(f"4. kernels while interacting (iso changes, a drag, "
              f"{args.kernel_interactions} mixed requests): {launched} JIT kernel "
              f"launches, {compiled} compiled (the rest from Dr.Jit's in-memory cache)")
        verdicts.append(("0 kernel recompiles", compiled == 0))
    finally:
        driver.quit()
        out = server.stop()
    compiled_log = [line for line in out.splitlines() if "kernel compiled" in line]
    if compiled_log:
        print("  server log:", *compiled_log, sep="\n    ")

    print(f"\n  load average at the end: {' '.join(f'{v:.2f}' for v in os.getloadavg())} "
          f"(on {os.cpu_count()} cores; other work on the machine slows every number)")
    print("verdicts:")
    for name, ok in verdicts:
        print(f"  {'PASS' if ok else 'FAIL'}  {name}")
    return 0 if all(ok for _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
