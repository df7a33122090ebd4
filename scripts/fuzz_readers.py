"""Fuzz every volume reader longer than the test suite does.

Runs the targets of :mod:`isomitsuba.study.fuzz`, those of ``tests/test_fuzz_readers.py``
(same seeds, mutations and contract: a Volume or an IsoError, no hang, allocation bounded
by the input size), with random (not derandomized) examples and no deadline, and reports per target. Exit
status 1 if any target failed; hypothesis prints the failing input and how to replay it.

    .venv/bin/python scripts/fuzz_readers.py                  # 2000 examples per target
    .venv/bin/python scripts/fuzz_readers.py --examples 20000 --target nrrd-gzip nifti
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import traceback
from pathlib import Path

from isomitsuba.study import fuzz as fz


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=2000, metavar="N",
                        help="examples per target (default: 2000)")
    parser.add_argument("--target", nargs="+", choices=fz.TARGETS, metavar="NAME",
                        help=f"targets to run (default: all): {', '.join(fz.TARGETS)}")
    args = parser.parse_args(argv)

    failed = []
    with tempfile.TemporaryDirectory(prefix="isomitsuba-fuzz-") as tmp:
        targets = fz.build_targets(Path(tmp) / "seeds")
        for name in args.target or fz.TARGETS:
            if name not in targets:
                print(f"{name:14s} skipped: its optional library is not installed")
                continue
            workdir = Path(tmp) / name
            workdir.mkdir()
            t0 = time.perf_counter()
            try:
                fz.fuzz(targets[name], workdir, args.examples, derandomize=False,
                        deadline_ms=None)
                status = "ok"
            except Exception:  # noqa: BLE001 -- report every target, then fail
                traceback.print_exc()
                status = "FAILED"
                failed.append(name)
            print(f"{name:14s} {status:6s} {args.examples} examples in "
                  f"{time.perf_counter() - t0:.1f} s", flush=True)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
