"""Load time and peak memory of one volume file, file -> Volume -> grid store (issue 12,
items 1-2: one copy from file to device).

Writes an N^3 gyroid clipped to a ball (``isomitsuba.study.fields.gyroid_ball``) once
per format and sample type into ``--dir`` (kept: the files are large), then, per file
and round, a child process that warms Dr.Jit up on an 8^3 volume, resets its peak
(``/proc/self/clear_refs``), reads the file (``read_volume``: the *load*) and builds the
shape (``IsoSurface``: upload, min-max bricks, distances, clip box: the *build*), and
reports the peak resident memory it added (``VmHWM``, file-backed pages included), the
anonymous and file-backed memory held after, and both times. The file is in the page
cache (just written or read by an earlier round): no disk time is measured.

``--upload-ab`` instead times, in this process, interleaved, the file -> device part
alone for each ``.npy`` file: the old route (``np.fromfile`` into the heap, ``Volume``,
``upload_samples``, which maps that array) against the current one (``read_volume``:
the file mapped and scanned, ``upload_samples``: one chunked copy).

``--routes`` measures the candidate routes file -> device buffer for each ``.npy``
file, each in a child process, each with the Volume's validation (NaN / inf count,
range) of the samples (time, ``VmHWM``, anonymous and file-backed memory after):
``copy`` (what ``upload_samples`` does with a memory map: ``dr.empty`` and a
chunked copy through its numpy view, pages released), ``alias`` (Dr.Jit maps the
memory map itself: no copy, the buffer is the file's page cache), ``readinto`` (the
file read with ``readinto`` straight into the ``dr.empty`` buffer's view) and
``fromfile`` (``np.fromfile`` into the heap, mapped by Dr.Jit: the route before).

``--src DIR`` imports isomitsuba from another checkout (e.g. ``git archive`` of an
older revision) for before / after comparisons; ``--rounds`` children per file, the
median reported. Prints one markdown table row per file on stdout, progress on stderr.

    .venv/bin/python scripts/bench_load.py --n 512 --dtype uint16 float32 --format npy raw
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import gc, json, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
import isomitsuba
isomitsuba.set_variant("llvm_ad_rgb")
from isomitsuba.shape import IsoSurface
from isomitsuba.volume import read_volume

def status(key):
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key + ":"))

IsoSurface((np.random.default_rng(0).random((8, 8, 8)) * 200).astype(sys.argv[3]),
           iso=100.5)
for module in ("nrrd", "nibabel"):     # the readers' libraries: imported, not measured
    __import__(module)
tensor = None
if sys.argv[5] == "tensor":            # a data= tensor made before the measurement
    import drjit as dr
    from isomitsuba.volume.params import load_volume
    kind = {"float32": dr.llvm.TensorXf, "uint8": dr.llvm.TensorXu8,
            "float16": dr.llvm.TensorXf16}[sys.argv[3]]
    tensor = kind(np.load(sys.argv[2]))
    dr.eval(tensor)
gc.collect()
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")
base, anon, file = status("VmRSS"), status("RssAnon"), status("RssFile")
t0 = time.perf_counter()
volume = read_volume(sys.argv[2]) if tensor is None else load_volume({"data": tensor})
t1 = time.perf_counter()
shape = IsoSurface(volume, iso=float(sys.argv[4]))
t2 = time.perf_counter()
print(json.dumps({"load": t1 - t0, "build": t2 - t1, "peak": status("VmHWM") - base,
                  "anon": status("RssAnon") - anon, "file": status("RssFile") - file,
                  "stored": shape._grid.dtype}))
"""

# "tensor": the .npy file's samples as a Dr.Jit tensor of their type, passed as data=
ROUTE_CHILD = r"""
import gc, json, sys, time
import numpy as np
import isomitsuba
isomitsuba.set_variant("llvm_ad_rgb")
import drjit as dr, mitsuba as mi
from isomitsuba.grid import upload_samples
from isomitsuba.volume import Volume, read_volume
from isomitsuba.volume.npy import _read_header

def status(key):
    with open("/proc/self/status") as f:
        return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key + ":"))

route, path = sys.argv[1], sys.argv[2]
upload_samples(np.ones(64, np.float32))
with open(path, "rb") as f:
    shape, dtype, offset = _read_header(path, f)
n = int(np.prod(shape))
kind = mi.Float if dtype == np.float32 else mi.UInt32
words = n * dtype.itemsize // 4
gc.collect()
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")
base, anon, file = status("VmRSS"), status("RssAnon"), status("RssFile")
t = time.perf_counter()
if route == "copy":
    buffer, _ = upload_samples(read_volume(path).data)
elif route == "alias":
    m = read_volume(path).data.reshape(-1)
    buffer = kind(m.view(np.float32 if kind is mi.Float else np.uint32))
elif route == "readinto":
    read_volume(path)
    buffer = dr.empty(kind, words)
    view = buffer.numpy().view(np.uint8)
    with open(path, "rb", buffering=0) as f:
        f.seek(offset)
        done = 0
        while done < view.size:
            done += f.readinto(view[done:done + (16 << 20)])
elif route == "fromfile":
    with open(path, "rb") as f:
        f.seek(offset)
        a = np.fromfile(f, dtype=dtype, count=n)
    Volume(a.reshape(shape))
    buffer = kind(a.view(np.float32 if kind is mi.Float else np.uint32))
dr.eval(buffer)
print(json.dumps({"time": time.perf_counter() - t, "peak": status("VmHWM") - base,
                  "anon": status("RssAnon") - anon, "file": status("RssFile") - file}))
"""
ROUTES = ("copy", "alias", "readinto", "fromfile")

WRITERS = ("npy", "raw", "nrrd", "nii", "tensor")


def write(path: Path, fmt: str, data) -> None:
    """``data`` ((Z, Y, X)) as a file of format ``fmt``, in its own sample type."""
    import numpy as np
    if fmt in ("npy", "tensor"):
        np.save(path, data)
    elif fmt == "raw":
        path.write_bytes(b"")
        with open(path, "wb") as f:
            for k in range(data.shape[0]):
                f.write(np.ascontiguousarray(data[k], data.dtype.newbyteorder("<")).tobytes())
    elif fmt == "nrrd":
        import nrrd
        nrrd.write(str(path), data, {"encoding": "raw"}, index_order="C")
    elif fmt == "nii":
        import nibabel as nib
        nib.save(nib.Nifti1Image(data.transpose(2, 1, 0), np.eye(4)), str(path))
    else:
        raise ValueError(fmt)


def file_for(directory: Path, fmt: str, n: int, dtype: str) -> Path:
    """The test file of ``fmt``, N^3, ``dtype``: written on first use."""
    ext = {"npy": ".npy", "raw": ".raw", "nrrd": ".nrrd", "nii": ".nii",
           "tensor": ".npy"}[fmt]
    path = directory / f"gyroid_{n}x{n}x{n}_{dtype}{ext}"
    if not path.exists():
        import numpy as np
        from isomitsuba.study.fields import gyroid_ball
        print(f"writing {path}", file=sys.stderr)
        data = np.ascontiguousarray(gyroid_ball(n, np.dtype(dtype)))
        write(path, fmt, data)
    return path


def upload_ab(paths, rounds: int) -> None:
    """Old route against the current one, file -> device, interleaved (see module doc)."""
    import statistics
    import time
    import numpy as np
    import drjit as dr
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    from isomitsuba.grid import upload_samples
    from isomitsuba.volume import Volume, read_volume
    from isomitsuba.volume.npy import _read_header
    upload_samples(np.ones(64, np.float32))
    for path in paths:
        with open(path, "rb") as f:
            shape, dtype, offset = _read_header(path, f)
        times = {"old": [], "now": []}
        for _ in range(rounds):
            t = time.perf_counter()
            with open(path, "rb") as f:
                f.seek(offset)
                a = np.fromfile(f, dtype=dtype, count=int(np.prod(shape))).reshape(shape)
            buffer, _ = upload_samples(Volume(a).data)
            dr.eval(buffer)
            times["old"].append(time.perf_counter() - t)
            del buffer, a
            t = time.perf_counter()
            buffer, _ = upload_samples(read_volume(path).data)
            dr.eval(buffer)
            times["now"].append(time.perf_counter() - t)
            del buffer
            dr.flush_malloc_cache()
        print(f"{path.name}: " + "; ".join(
            f"{k} {statistics.median(v) * 1e3:.0f} ms (" + ", ".join(
                f"{x * 1e3:.0f}" for x in v) + ")" for k, v in times.items()), flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[512])
    parser.add_argument("--dtype", nargs="+", default=["uint16", "float32"])
    parser.add_argument("--format", nargs="+", default=["npy", "raw"], choices=WRITERS)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--dir", type=Path, default=Path("/tmp/isomitsuba_bench_load"))
    parser.add_argument("--routes", action="store_true",
                        help="measure the candidate routes file -> device buffer")
    parser.add_argument("--upload-ab", action="store_true",
                        help="time the file -> device part, old route vs now, in process")
    parser.add_argument("--src", type=Path, default=Path(__file__).resolve().parents[1],
                        help="checkout to import isomitsuba from (default: this one)")
    args = parser.parse_args(argv)
    args.dir.mkdir(parents=True, exist_ok=True)
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    if args.routes:
        print(f"load average {' '.join(load)}, {args.rounds} rounds each, medians")
        print("| file | route | time ms | peak MiB | anon after MiB | file-backed after MiB |")
        print("|---|---|---|---|---|---|")
        for path in [file_for(args.dir, "npy", n, d) for n in args.n for d in args.dtype]:
            rows = {r: [] for r in ROUTES}
            for _ in range(args.rounds):
                for route in ROUTES:                   # interleaved
                    out = subprocess.run([sys.executable, "-c", ROUTE_CHILD, route,
                                          str(path)], capture_output=True, text=True,
                                         timeout=900)
                    if out.returncode:
                        raise SystemExit(out.stderr)
                    rows[route].append(json.loads(out.stdout.strip().splitlines()[-1]))
            for route, rs in rows.items():
                med = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
                print(f"| {path.name} | {route} | {med['time'] * 1e3:.0f} | "
                      f"{med['peak'] / 2**20:.0f} | {med['anon'] / 2**20:.0f} | "
                      f"{med['file'] / 2**20:.0f} |", flush=True)
        return 0
    if args.upload_ab:
        print(f"load average {' '.join(load)}, {args.rounds} rounds each, interleaved")
        upload_ab([file_for(args.dir, "npy", n, d) for n in args.n for d in args.dtype],
                  args.rounds)
        return 0
    print(f"src {args.src}, load average {' '.join(load)}, {args.rounds} rounds, medians")
    print("| file | stored | load s | build s | peak MiB | peak / sample bytes | "
          "anon after MiB | file-backed after MiB |")
    print("|---|---|---|---|---|---|---|---|")
    for n in args.n:
        for dtype in args.dtype:
            for fmt in args.format:
                path = file_for(args.dir, fmt, n, dtype)
                iso = 100.5                 # the gyroid's level (0 .. 200 in every type)
                rows = []
                for r in range(args.rounds):
                    out = subprocess.run(
                        [sys.executable, "-c", CHILD, str(args.src), str(path), dtype,
                         str(iso), fmt], capture_output=True, text=True, timeout=900)
                    if out.returncode:
                        print(out.stderr, file=sys.stderr)
                        raise SystemExit(f"child failed on {path}")
                    rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
                    print(f"{path.name} round {r}: {rows[-1]}", file=sys.stderr)
                med = {k: statistics.median(row[k] for row in rows)
                       for k in ("load", "build", "peak", "anon", "file")}
                samples = n ** 3 * __import__("numpy").dtype(dtype).itemsize
                mib = 1 << 20
                name = path.name if fmt != "tensor" else f"data= tensor ({dtype}, {n}^3)"
                print(f"| {name} | {rows[0]['stored']} | {med['load']:.2f} | "
                      f"{med['build']:.2f} | {med['peak'] / mib:.0f} | "
                      f"{med['peak'] / samples:.2f} | {med['anon'] / mib:.0f} | "
                      f"{med['file'] / mib:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
