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
