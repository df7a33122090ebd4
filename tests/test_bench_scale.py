"""Smoke test of the scale benchmark (scripts/bench_scale.py) at a tiny size: it runs
every peer in its own process, prints the CPU model, ISA and SIMD width, and one row
per peer with finite times and a peak RSS."""

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "bench_scale.py"


@pytest.mark.slow
def test01_bench_scale_tiny(tmp_path):
    out = tmp_path / "scale.md"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--sizes", "24", "--dtypes",
                           "uint8,float32", "--res", "32", "--runs", "1", "--out", str(out)],
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    head = proc.stdout.splitlines()[0]
    assert head.startswith("CPU ") and " ISA " in head and "SIMD width" in head
    text = out.read_text()
    rows = [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in text.splitlines() if line.startswith("| 24^3")]
    for dtype in ("uint8", "float32"):
        for peer in ("isosurface", "sdfgrid", "mesh"):
            row = [r for r in rows if r[1:3] == [dtype, peer]]
            assert len(row) == 1, (dtype, peer, text)
            assert not row[0][3].startswith("failed"), row
            assert float(row[0][6]) > 0 and float(row[0][9]) > 0      # frame, peak RSS
