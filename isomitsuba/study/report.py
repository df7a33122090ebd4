"""Helpers of the benchmark and report scripts: markdown tables, sRGB, SIMD statistics.

Nothing here measures; the scripts in ``scripts/`` measure and write ``docs/`` with these.
"""

from __future__ import annotations

import math

import numpy as np


def table(header, rows) -> str:
    """A markdown table with columns padded to their widest cell."""
    cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"  # noqa: E731
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])


def to_srgb8(img) -> np.ndarray:
    """8-bit sRGB (uint8, rounded) of the first three channels of a linear image,
    clipped to [0, 1]."""
    a = np.clip(np.asarray(img, dtype=np.float32)[..., :3], 0, 1)
    a = np.where(a <= 0.0031308, 12.92 * a, 1.055 * np.power(a, 1 / 2.4) - 0.055)
    return (a * 255 + 0.5).astype(np.uint8)


def lane_utilisation(steps, width: int) -> float:
    """Predicted SIMD lane utilisation of the traversal loop: packets of ``width``
    consecutive rays run until their longest ray ends, so the useful fraction is
    ``sum(steps) / (width * sum over packets of max(steps))``."""
    s = np.asarray(steps, dtype=np.float64)
    pad = (-len(s)) % width
    s = np.concatenate([s, np.zeros(pad)]).reshape(-1, width)
    busy = s.max(axis=1).sum() * width
    return float(s.sum() / busy) if busy else float("nan")


def pareto(xs, ys) -> list:
    """Indices of the points not dominated (lower x and lower y are better), by x."""
    order = sorted(range(len(xs)), key=lambda i: (xs[i], ys[i]))
    front, best = [], math.inf
    for i in order:
        if ys[i] < best:
            front.append(i)
            best = ys[i]
    return front


def srgb(img) -> np.ndarray:
    """sRGB (float64 in [0, 1]) of a linear image; NaN and negative values as 0."""
    a = np.clip(np.nan_to_num(np.asarray(img, dtype=np.float64)), 0, None)
    return np.clip(np.where(a <= 0.0031308, 12.92 * a, 1.055 * np.power(a, 1 / 2.4) - 0.055),
                   0, 1)


# ------------------------------------------------------------------ Documents -----------

def replace_section(path, name: str, text: str, title: str = "") -> None:
    """Write ``text`` between the markers ``<!-- name:begin -->`` and ``<!-- name:end -->``
    of the markdown file ``path`` (the prose around them is kept); appended, markers
    and all, where they are missing; a missing file starts with ``# title``."""
    from pathlib import Path
    path = Path(path)
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    old = path.read_text() if path.exists() else f"# {title}\n\n"
    block = f"{begin}\n{text.rstrip()}\n{end}"
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        new = head + block + rest.split(end, 1)[1]
    else:
        new = old.rstrip() + "\n\n" + block + "\n"
    path.write_text(new)


# ------------------------------------------------------------------ Machine and timing --

def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` says."""
    import platform
    from pathlib import Path
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def cpu_isa() -> str:
    """The widest x86 SIMD extension the CPU has: ``AVX-512``, ``AVX2`` or ``other``
    (``/proc/cpuinfo``'s flags). Speed ratios against Embree-based peers depend on it."""
    from pathlib import Path
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        flags = ""
    return "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "other"


def machine_info(mi, dr) -> dict:
    """Date, host, CPUs, versions and the libLLVM of a measurement, for the reports."""
    import datetime
    import os
    import platform
    import subprocess

    from ..preflight import find_llvm
    try:
        nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    except OSError:
        nproc = str(len(os.sched_getaffinity(0)))
    return {
        "date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M:%S %Z"),
        "host": platform.node(),
        "nproc": nproc,
        "cpu": cpu_model(),
        "isa": cpu_isa(),
        "simd_width": "{} lanes ({})".format(*simd_width(dr)),
        "drjit_kernels": _kernel_target(),
        "embree": _embree(),
        "python": platform.python_version(),
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "drjit_threads": dr.thread_count(),
        "llvm": find_llvm().describe(),
    }


def _embree() -> str:
    """Embree's ISA in this process (:func:`isomitsuba.isa.describe_embree`)."""
    from ..isa import describe_embree
    return describe_embree()


def _kernel_target() -> str:
    """What Dr.Jit compiles kernels for (:func:`isomitsuba.isa.describe`)."""
    try:
        from ..isa import describe
        return describe()
    except Exception as exc:          # no LLVM backend: say so, do not fail a report
        return f"unknown ({type(exc).__name__})"


def log_to_stderr(mi) -> None:
    """Send Mitsuba's log (warnings of scene loading and the like) to stderr instead of
    stdout, so that a script's stdout holds its report only; progress bars are dropped."""
    import sys

    class StderrAppender(mi.Appender):
        def append(self, level, text):
            print(text, file=sys.stderr, flush=True)

        def log_progress(self, progress, name, formatted, eta, ptr=None):
            pass

    logger = mi.logger()
    logger.clear_appenders()
    logger.add_appender(StderrAppender())


def simd_width(dr) -> tuple[int, str]:
    """Dr.Jit's LLVM vector width and where it came from."""
    import os
    from pathlib import Path
    try:
        import ctypes
        lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
        f = getattr(lib, "_Z21jit_llvm_vector_widthv")   # jit_llvm_vector_width()
        f.restype = ctypes.c_uint32
        w = int(f())
        if w:
            return w, "jit_llvm_vector_width()"
    except (OSError, AttributeError):
        pass
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    return (16 if "avx512f" in flags else 8 if "avx2" in flags else 4), "CPU flags"


def render_ms(mi, dr, scene, integrator=None):
    """``(milliseconds, image)`` of one render, evaluated and synchronised."""
    import time
    t0 = time.perf_counter()
    img = mi.render(scene) if integrator is None else mi.render(scene, integrator=integrator)
    dr.eval(img)
    dr.sync_thread()
    return (time.perf_counter() - t0) * 1e3, img


def jit_summary(dr, history) -> dict:
    """Totals over the JIT kernels of a ``dr.kernel_history()`` (times in ms)."""
    ks = [k for k in history if k.get("type") == dr.KernelType.JIT]
    return {
        "kernels": len(ks),
        "compiled": sum(1 for k in ks if not k.get("cache_hit", 0)),
        "from_disk": sum(1 for k in ks if k.get("cache_hit", 0) and k.get("cache_disk", 0)),
        "from_memory": sum(1 for k in ks if k.get("cache_hit", 0) and not k.get("cache_disk", 0)),
        "codegen_ms": sum(k.get("codegen_time", 0.0) for k in ks),
        "backend_ms": sum(k.get("backend_time", 0.0) for k in ks),
        "execution_ms": sum(k.get("execution_time", 0.0) for k in ks),
        "all_launches": len(history),
    }


def describe_cache(s: dict) -> str:
    """One line of a :func:`jit_summary`: kernels compiled / from disk / from memory."""
    return (f"{s['kernels']} JIT: {s['compiled']} compiled, {s['from_disk']} disk, "
            f"{s['from_memory']} memory")


# A timing child prints one line "TIMES {json}" on stdout; the parent parses it
TIMES_PREFIX = "TIMES "


def print_times(result) -> None:
    """In a timing child: report ``result`` (JSON-serialisable) to the parent."""
    import json
    print(TIMES_PREFIX + json.dumps(result), flush=True)


def run_timed_child(cmd, what: str, env=None):
    """Run ``cmd`` (a fresh process that calls :func:`print_times`) and return what it
    reported; a child that reports nothing raises with its output."""
    import json
    import os
    import subprocess
    proc = subprocess.run(cmd, capture_output=True, text=True,
                          env=dict(os.environ) if env is None else env)
    for line in proc.stdout.splitlines():
        if line.startswith(TIMES_PREFIX):
            return json.loads(line[len(TIMES_PREFIX):])
    raise RuntimeError(f"timing child for {what} failed:\n{proc.stdout[-2000:]}\n"
                       f"{proc.stderr[-2000:]}")


# ------------------------------------------------------------------ Revisions -----------

def export_revision(repo, rev: str, folder) -> None:
    """Write the files of git revision ``rev`` of ``repo`` into ``folder`` (``git
    archive``), with ``data/`` linked to the repository's, so that a child process with
    ``PYTHONPATH=folder`` runs exactly the committed code of ``rev``."""
    import subprocess
    from pathlib import Path
    archive = subprocess.run(["git", "-C", str(repo), "archive", rev], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    data = Path(repo) / "data"
    if data.exists():
        (Path(folder) / "data").symlink_to(data.resolve())
