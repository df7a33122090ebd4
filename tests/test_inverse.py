"""scripts/inverse_iso.py end to end with a few iterations: it writes docs-style output
with images, and Adam moves the iso-value and the perturbation coefficients towards the
targets (the losses fall)."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test01_inverse_script_improves_both_fits(tmp_path):
    out = tmp_path / "inverse.md"
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "inverse_iso.py"),
                           "--iterations", "12", "--out", str(out)],
                          capture_output=True, text=True, cwd=REPO, timeout=290)
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = out.read_text()
    for name in ("iso_before", "iso_after", "iso_target", "field_before", "field_after",
                 "field_target"):
        assert (tmp_path / "inverse" / f"{name}.png").stat().st_size > 0
    losses = [(float(a), float(b)) for a, b in
              re.findall(r"loss ([0-9.e+-]+) -> ([0-9.e+-]+)", text)]
    # 12 steps: both losses fall (measured 0.0337 -> 0.0186 and 0.0103 -> 0.0012), the
    # iso-value moves from 0.15 towards 0.30 (0.21 measured)
    assert len(losses) == 2 and all(b < 0.8 * a for a, b in losses), losses
    iso = float(re.search(r"iso = \*\*([0-9.]+)\*\*", text).group(1))
    assert 0.18 < iso < 0.30
