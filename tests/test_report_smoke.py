"""Smoke test of the methods report (scripts/report_methods.py) at a tiny resolution.

The full report (four data sets x 34 configurations at 512^2, minutes) is not part of the
default suite; this runs its whole pipeline in a child process on one data set and one
configuration at 32^2 (a few seconds), so that a broken report script is caught, and
checks the helpers it uses (:mod:`isomitsuba.study`) against closed forms.
"""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.study.fields import ml_density, ml_gradient, ml_to_world, ml_volume
from isomitsuba.study.report import lane_utilisation, pareto

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "report_methods.py"


def test01_marschner_lobb_gradient_is_the_density_derivative():
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, (2000, 3))
    h = 1e-6
    fd = np.stack([(ml_density(p + h * e) - ml_density(p - h * e)) / (2 * h)
                   for e in np.eye(3)], axis=1)
    assert np.abs(ml_gradient(p) - fd).max() < 1e-6
    # On the z axis the radial term vanishes (no 0 / 0)
    g = ml_gradient(np.array([[0.0, 0.0, 0.3]]))
    assert np.all(np.isfinite(g)) and g[0, 0] == 0 and g[0, 1] == 0


def test02_marschner_lobb_volume_is_node_centred():
    v = ml_volume(5)                                  # nodes at -1, -0.5, 0, 0.5, 1
    assert v.shape == (5, 5, 5) and v.dtype == np.float32
    assert v[2, 3, 1] == pytest.approx(ml_density(np.array([-0.5, 0.5, 0.0])), abs=1e-7)
    m = ml_to_world(5)
    assert np.allclose(m @ [0, 0, 0, 1], [-1, -1, -1, 1])
    assert np.allclose(m @ [4, 4, 4, 1], [1, 1, 1, 1])


def test03_helpers():
    # Packets of 4: one ray runs 3 steps, the others 1 -> half the lanes are busy
    assert lane_utilisation([1, 1, 1, 3], 4) == pytest.approx(0.5)
    assert lane_utilisation([2, 2, 2, 2, 2], 4) == pytest.approx(10 / 16)
    # Pareto front: (1, 5) and (2, 1) survive; (3, 2) is slower and worse than (2, 1)
    assert pareto([3, 1, 2], [2, 5, 1]) == [1, 2]


@pytest.mark.slow
def test03b_configuration_labels():
    proc = subprocess.run([sys.executable, str(SCRIPT), "--list-configs"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    labels = proc.stdout.split()
    assert len(labels) == len(set(labels))
    assert "marmitt/exact/macrocell" in labels and "schwarze(eps=1e-09)/exact/macrocell" in labels


@pytest.mark.slow
def test04_report_end_to_end(tmp_path):
    out = tmp_path / "report.md"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--res", "32", "--rounds", "1",
                           "--datasets", "ml41", "--configs", "marmitt/exact/macrocell",
                           "--no-alone", "--out", str(out)],
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    assert "## Which method to pick" in text and "## Marschner-Lobb 41^3" in text
    row = next(line for line in text.splitlines()
               if line.startswith("| marmitt/exact/macrocell "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[5].startswith("0 (")               # no hit/miss disagreement
    assert float(cells[11]) < 1e-3                   # max depth error, cells
    for name in ("fig23_methods.png", "fig24_normals.png", "fig_traversal_timing.png",
                 "speed_vs_error.png"):
        assert (tmp_path / "figures" / name).stat().st_size > 1000
        assert f"figures/{name}" in text
    assert re.search(r"reference: 1024 rays, \d+ hits", text)
