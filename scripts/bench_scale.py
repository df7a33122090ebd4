#!/usr/bin/env python
"""Scale benchmark: the ``isosurface`` shape at users' volume sizes and sample types,
against Mitsuba's ``sdfgrid`` and marching cubes + mesh.

One command::

    .venv/bin/python scripts/bench_scale.py [--data gyroid,brain4x]
        [--sizes 128,256,384,512,768,1024] [--dtypes uint8,uint16,float32]
        [--peers isosurface,sdfgrid,mesh] [--res 512] [--runs 5] [--resume]
        [--cache DIR] [--results DIR] [--fraction 0.6] [--memory BYTES]
        [--out docs/results-scale.md] [--plot docs/results-scale.png]

For every data set, N, sample type and peer (a *case*), in that order (small N first:
their measurements feed the memory estimates of the larger ones):

1. the volume is written once to ``<cache>/data`` (a memory-mapped ``.npy``; the gyroid
   clipped to a ball, or BrainSmall resampled by a cubic B-spline, N = 512 being
   BrainSmall upsampled 4x) and reused by later runs;
2. the case's peak memory is estimated (:func:`isomitsuba.study.scale.estimate`); over
   ``--fraction`` x the memory available (``MemAvailable``, ``$ISOMITSUBA_MEMORY`` or
   ``--memory``) it is skipped, with the numbers in its record;
3. the peer runs in a fresh process (this script with ``--time-case``), watched: a child
   whose RSS goes past the allowance is killed (the machine is shared), as is one past
   ``--timeout``;
4. the outcome is written to ``<results>/<data>_<N>_<type>_<peer>.json``.

``--resume`` keeps the cases already measured (records with status ``ok``) and runs the
rest; ``--report-only`` writes the report and the plot from the records without running
anything; ``--plan`` prints what a run would do with the records there (each case's
memory estimate, whether it fits, its time scaled from the measured cases). The report
(``--out``) holds the command, the machine (CPU model, ISA, Dr.Jit's SIMD width, the
load average at start and end and as each case started), the tables and the plot
(``--plot``: frame, iso change, load + build and peak RSS against N, log-log). What the
columns mean is in the report; the data sets, peers and memory model in
:mod:`isomitsuba.study.scale`.

The full run (defaults: both data sets, N = 128 .. 1024, every type and peer), on a
quiet machine; the same command continues an interrupted run::

    rm -rf ~/.cache/isomitsuba/bench_scale/results       # old records; volumes kept
    .venv/bin/python scripts/bench_scale.py --resume --out docs/results-scale.md

Measured under load on the 2-core development machine (before the twolevel and
onecopy branches): 0.6 min for the 18 cases of N = 128, 1.7 min at 256, 2.6 min at 384;
``--plan`` then predicts ~6 min at 512, ~13 min at 768 and ~30 min at 1024, plus about
6 min writing ~18 GiB of volumes to the cache (the brain's spline: ~20 s at 512, ~2 min
at 1024): about an hour. With ~22 GiB available, sdfgrid is skipped at 768 and 1024
(estimated ~24 and ~57 GiB).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import sys
import time
from pathlib import Path

from isomitsuba.study import scale
from isomitsuba.study.scale import GIB, Record

REPO = Path(__file__).resolve().parent.parent
DISK_RESERVE = 2 * GIB               # a volume is written only if this much disk stays free


def default_cache() -> Path:
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(root) / "isomitsuba" / "bench_scale"


def csv(kind, allowed=None, cast=str):
    def parse(text):
        items = [cast(s.strip()) for s in text.split(",") if s.strip()]
        if allowed is not None:
            bad = [s for s in items if s not in allowed]
            if bad:
                raise argparse.ArgumentTypeError(
                    f"unknown {kind} {', '.join(map(str, bad))}; choose from {', '.join(allowed)}")
        if not items:
            raise argparse.ArgumentTypeError(f"no {kind} given")
        return items
    return parse


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=csv("data set", scale.DATASETS), default=list(scale.DATASETS),
                   help=f"data sets, comma-separated (default: {','.join(scale.DATASETS)})")
    p.add_argument("--sizes", type=csv("size", cast=int), default=list(scale.SIZES),
                   help=f"N, comma-separated (default: {','.join(map(str, scale.SIZES))}, "
                        "each case as memory allows)")
    p.add_argument("--dtypes", type=csv("sample type", scale.DTYPES), default=list(scale.DTYPES),
                   help=f"sample types, comma-separated (default: {','.join(scale.DTYPES)})")
    p.add_argument("--peers", type=csv("peer", scale.PEERS), default=list(scale.PEERS),
                   help=f"peers, comma-separated (default: {','.join(scale.PEERS)})")
    p.add_argument("--res", type=int, default=512, help="frame edge (default: 512)")
    p.add_argument("--runs", type=int, default=5, help="timed frames (default: 5)")
    p.add_argument("--timeout", type=int, default=1800, help="seconds per case (default: 1800)")
    p.add_argument("--cache", type=Path, default=default_cache(),
                   help="folder of the generated volumes (default: %(default)s)")
    p.add_argument("--results", type=Path, default=None,
                   help="folder of the per-case JSON records (default: <cache>/results)")
    p.add_argument("--resume", action="store_true",
                   help="keep the cases already measured in --results, run the others")
    p.add_argument("--report-only", action="store_true",
                   help="write the report and the plot from the records, run nothing")
    p.add_argument("--plan", action="store_true",
                   help="print each case's memory estimate, whether it would run and its "
                        "predicted time from the records in --results; run nothing")
    p.add_argument("--fraction", type=float, default=scale.DEFAULT_FRACTION,
                   help="a case may take this fraction of the memory available "
                        "(default: %(default)s)")
    p.add_argument("--memory", type=float, default=None,
                   help="bytes of memory to count as available (default: $ISOMITSUBA_MEMORY "
                        "or MemAvailable)")
    p.add_argument("--out", type=Path, default=None, help="write the report (markdown) here")
    p.add_argument("--plot", type=Path, default=None,
                   help="write the plot here (default: --out with .png)")
    p.add_argument("--note", action="append", default=[],
                   help="a paragraph for the report (repeatable), e.g. the machine's state")
    p.add_argument("--time-case", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if not 0 < args.fraction <= 1:
        p.error(f"--fraction must be in (0, 1], got {args.fraction}")
    if args.res < 1 or args.runs < 1:
        p.error("--res and --runs must be positive")
    bad = [n for n in args.sizes if n < 8]
    if bad:
        p.error(f"--sizes: at least 8 nodes per axis, got {', '.join(map(str, bad))}")
    if args.results is None:
        args.results = args.cache / "results"
    if args.plot is None and args.out is not None:
        args.plot = args.out.with_suffix(".png")
    return args


def say(text):
    print(text, file=sys.stderr, flush=True)


def time_case_child(spec_json: str) -> int:
    """``--time-case``: time one case in this fresh process (``study.scale.time_case``)."""
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    from isomitsuba.study.report import log_to_stderr, print_times
    log_to_stderr(mi)
    print_times(scale.time_case(mi, dr, json.loads(spec_json)))
    return 0


def run_case(spec: dict, allowed: int, timeout: float) -> tuple[str, str, dict]:
    """Time one case in a child (this script, ``--time-case``), watched by
    :func:`isomitsuba.study.scale.run_watched`."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--time-case", json.dumps(spec)]
    return scale.run_watched(cmd, allowed, timeout, cwd=REPO)


def cases(args):
    for name in args.data:
        for n in sorted(args.sizes):
            for dtype in args.dtypes:
                yield name, n, dtype


def plan(args, records: dict) -> int:
    """``--plan``: each case's estimate and whether it would run now, its predicted time
    (from the records), and the disk the volumes would take; runs and writes nothing."""
    import numpy as np
    total, disk, written = 0.0, 0, set()
    for name, n, dtype in cases(args):
        ds = scale.dataset(name, n, dtype, args.cache)
        for peer in args.peers:
            key = scale.case_key(name, n, dtype, peer)
            if args.resume and key in records and records[key].status == "ok":
                print(f"{key:34s} kept")
                continue
            available, allowed = scale.allowance(args.fraction, args.memory)
            faces = None
            if peer == "mesh":
                faces = (scale.mesh_faces(np.load(ds.path, mmap_mode="r"), ds.iso)[0]
                         if Path(ds.path).exists() else scale.predicted_faces(records.values(), ds))
            est, how = scale.estimate(peer, ds, records.values(), faces)
            runs = est <= allowed
            wall = scale.predicted_wall(records.values(), ds, peer) if runs else 0.0
            if runs and not Path(ds.path).exists() and ds.path not in written:
                written.add(ds.path)
                disk += ds.count * ds.itemsize
            total += wall or 0.0
            print(f"{key:34s} {'runs' if runs else 'SKIPPED':7s} estimate {est / GIB:6.2f} GiB "
                  f"of {allowed / GIB:.2f} ({how}); time "
                  + (f"~{wall:.0f} s" if wall else "unknown" if runs else "-"))
    print(f"predicted: ~{total / 60:.0f} min of timed cases (cases without a measured "
          f"neighbour not counted) + writing {disk / GIB:.1f} GiB of new volumes to "
          f"{args.cache / 'data'}")
    return 0


def measure(args, records: dict) -> list:
    """Run the cases of ``args`` not already in ``records`` (status ok, with --resume);
    returns the keys of this run's cases in order."""
    keys = []
    for name, n, dtype in cases(args):
        ds = scale.dataset(name, n, dtype, args.cache)
        for peer in args.peers:
            key = scale.case_key(name, n, dtype, peer)
            keys.append(key)
            if args.resume and key in records and records[key].status == "ok":
                say(f"{key}: kept from {scale.record_path(args.results, key)}")
                continue
            available, allowed = scale.allowance(args.fraction, args.memory)
            rec = Record(name, n, dtype, peer, ds.shape, ds.count, ds.itemsize,
                         available=available, allowance=allowed,
                         load_start=list(os.getloadavg()),
                         date=time.strftime("%Y-%m-%d %H:%M:%S %Z"))
            rec.estimate, rec.estimate_how = scale.estimate(peer, ds, records.values(), 0)
            if rec.estimate <= allowed:
                pending = scale.pending_bytes(ds)
                if pending:
                    Path(ds.path).parent.mkdir(parents=True, exist_ok=True)
                    free = shutil.disk_usage(Path(ds.path).parent).free
                    if free < pending + DISK_RESERVE:
                        rec.status = "skipped"
                        rec.reason = (f"the volume needs {pending / GIB:.2f} GiB of disk, "
                                      f"{free / GIB:.1f} GiB free in {args.cache}")
                if rec.status == "ok":
                    rec.write_s = scale.materialise(ds, say)
                    if rec.write_s:
                        say(f"  written in {rec.write_s:.1f} s")
                    if peer == "mesh":
                        import numpy as np
                        vol = np.load(ds.path, mmap_mode="r")
                        faces, stride = scale.mesh_faces(vol, ds.iso)
                        del vol
                        rec.estimate, rec.estimate_how = scale.estimate(peer, ds, records.values(),
                                                                        faces)
                        rec.estimate_how += f" (MC every {stride} samples)"
            if rec.status == "ok" and rec.estimate > allowed:
                rec.status = "skipped"
                rec.reason = (f"estimated peak {rec.estimate / GIB:.2f} GiB "
                              f"({rec.estimate_how}) > {args.fraction:g} x "
                              f"{available / GIB:.2f} GiB available")
            if rec.status == "ok":
                spec = dict(peer=peer, path=ds.path, iso=ds.iso, iso2=ds.iso2,
                            to_world=ds.to_world, camera=ds.camera, res=args.res,
                            runs=args.runs)
                t0 = time.monotonic()
                rec.status, rec.reason, rec.times = run_case(spec, allowed, args.timeout)
                rec.wall_s = time.monotonic() - t0
            rec.load_end = list(os.getloadavg())
            records[key] = rec
            scale.save_record(args.results, rec)
            say(f"{key} {ds.label}: {rec.status} {rec.reason}" + (
                f" frame {rec.times['frame_s'] * 1e3:.1f} ms, iso change "
                f"{scale.iso_change_s(rec.times) * 1e3:.1f} ms, peak "
                f"{rec.times['peak_rss'] / GIB:.2f} GiB (estimate {rec.estimate / GIB:.2f}); "
                f"load {rec.load_end[0]:.2f}" if rec.status == "ok" else
                f" (estimate {rec.estimate / GIB:.2f} GiB)"))
    return keys


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.time_case is not None:
        return time_case_child(args.time_case)
    import isomitsuba
    isomitsuba.set_variant("llvm_ad_rgb")
    import drjit as dr
    import mitsuba as mi

    from isomitsuba.study.report import machine_info
    info = machine_info(mi, dr)
    load_start = os.getloadavg()
    available, _ = scale.allowance(args.fraction, args.memory)
    say(f"CPU {info['cpu']}, ISA {info['isa']}, Dr.Jit LLVM SIMD width {info['simd_width']}; "
        f"load average {', '.join(f'{x:.2f}' for x in load_start)}; "
        f"{available / GIB:.1f} GiB available; cache {args.cache}, records {args.results}")
    records = (scale.load_records(args.results)
               if (args.resume or args.report_only or args.plan) else {})
    if args.plan:
        return plan(args, records)
    run_file = args.results / "run.json"          # the machine of the last measuring run
    if args.report_only:
        keys = [scale.case_key(name, n, dtype, peer) for name, n, dtype in cases(args)
                for peer in args.peers]
        if run_file.exists():
            info = json.loads(run_file.read_text())["info"]
    else:
        args.results.mkdir(parents=True, exist_ok=True)
        run_file.write_text(json.dumps({"info": info, "argv": argv}, indent=1))
        keys = measure(args, records)
    mine = [records[k] for k in keys if k in records]
    load_end = os.getloadavg()
    plot_ref = None
    if args.plot is not None:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        scale.plot(mine, args.plot)
        base = args.out.parent if args.out is not None else Path.cwd()
        plot_ref = os.path.relpath(args.plot, base)
    shown, skip = [], False                      # the command, notes left out
    for a in argv:
        if skip:
            skip = False
        elif a == "--note":
            shown.append("--note ...")
            skip = True
        else:
            shown.append("--note ..." if a.startswith("--note=") else shlex.quote(a))
    command = ".venv/bin/python scripts/bench_scale.py " + " ".join(shown)
    measured_now = not args.report_only
    text = scale.report(mine, command=command.strip(), info=info,
                        load_start=load_start if measured_now else None,
                        load_end=load_end if measured_now else None, plot=plot_ref,
                        fraction=args.fraction, notes=args.note)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
