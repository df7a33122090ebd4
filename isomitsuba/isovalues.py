"""Suggested iso-values: statistics of a volume's samples (not of its anatomy).

Two kinds of data:

- **Discrete** data -- at most :data:`DISCRETE_LEVELS` distinct sample values (binary
  masks, small label maps), or a **label map** with more labels (integer samples,
  piecewise constant: at least :data:`LABEL_COHERENCE` of the face-neighbour pairs
  not both background hold equal values; atlases such as AAL or Brodmann maps score
  0.7-0.9, intensity images such as MRI and CT 0.1-0.3): the suggestions are the
  midpoints between adjacent levels, lowest first (a 0/1 mask gets 0.5; labels 0, 1,
  2, 3 get 0.5, 1.5, 2.5). The first one separates the lowest level (usually the
  background) from everything else.
- **Continuous** data: Otsu's threshold (two classes), three-class Otsu and the most
  prominent valleys of the smoothed histogram, each computed on an
  :data:`OTSU_BINS`-bin histogram and then moved to the midpoint between the two
  sample values around it (the largest sample <= the threshold and the smallest one
  above it). On 8-bit data a threshold at a bin edge such as 0.9961 thus becomes 0.5,
  midway between the levels 0 and 1, instead of sitting next to the lower one.

Every suggestion lies strictly inside the data range, so :meth:`Volume.check_iso`
accepts it. :func:`suggest` returns them in order of preference: the first one is
what ``isomitsuba render VOLUME`` uses when ``--iso`` is not given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

OTSU_BINS = 256       # bins of the histogram the thresholds are computed on
VALLEY_SMOOTHING = 9  # box-filter width, in bins, before looking for valleys
DISCRETE_LEVELS = 16  # at most this many distinct values: discrete data
LABEL_COHERENCE = 0.6  # fraction of equal neighbours (not both background): a label map
# Samples inspected first when counting distinct values (the count is then confirmed
# on every sample)
_PROBE = 1 << 16


@dataclass(frozen=True)
class Suggestion:
    """One suggested iso-value and how it was found (a phrase for ``info``)."""

    value: float
    how: str


# ------------------------------------------------------------------ histogram statistics
def otsu(counts: np.ndarray, centres: np.ndarray) -> int:
    """Otsu's threshold on a histogram: the bin index k such that splitting into bins
    ``[0, k]`` and ``[k+1, n)`` maximises the between-class variance."""
    w0 = np.cumsum(counts)[:-1].astype(np.float64)
    s0 = np.cumsum(counts * centres)[:-1]
    total, mean_sum = counts.sum(), (counts * centres).sum()
    w1 = total - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = w0 * w1 * (s0 / w0 - (mean_sum - s0) / w1) ** 2
    return int(np.nanargmax(np.where((w0 > 0) & (w1 > 0), between, np.nan)))


def otsu3(counts: np.ndarray, centres: np.ndarray) -> tuple[int, int]:
    """Three-class Otsu: bin indices k1 < k2 splitting ``[0, k1]``, ``(k1, k2]``,
    ``(k2, n)`` so that the between-class variance is largest (exhaustive search)."""
    c = np.concatenate([[0], np.cumsum(counts)]).astype(np.float64)
    s = np.concatenate([[0], np.cumsum(counts * centres)])
    n, mean = len(counts), s[-1] / c[-1]

    def term(a, b):  # w (m - mean)^2 of bins [a, b), as arrays
        w, m = c[b] - c[a], s[b] - s[a]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(w > 0, (m - w * mean) ** 2 / w, 0.0)

    k1, k2 = np.meshgrid(np.arange(1, n), np.arange(1, n), indexing="ij")
    between = term(0, k1) + term(k1, k2) + term(k2, n)
    between[k2 <= k1] = -np.inf
    i, j = np.unravel_index(np.argmax(between), between.shape)
    return int(k1[i, j]) - 1, int(k2[i, j]) - 1


def valleys(counts: np.ndarray, width: int = VALLEY_SMOOTHING, keep: int = 2) -> list[int]:
    """Bin indices of the ``keep`` most prominent local minima of the histogram smoothed
    by a ``width``-bin box filter, deepest first.

    A minimum's prominence is the usual one (as for peaks, upside down): walk left and
    right until the curve drops below the minimum (or ends), take the highest value met
    on each side, and the lower of those two, minus the minimum.
    """
    smooth = np.convolve(counts, np.ones(width) / width, mode="same")
    n, found = len(smooth), []
    for k in range(width, n - width):       # the box filter distorts the ends
        if not (smooth[k] < smooth[k - 1] and smooth[k] <= smooth[k + 1]):
            continue
        lower = np.flatnonzero(smooth < smooth[k])
        left_end = lower[lower < k].max(initial=-1)
        right_end = lower[lower > k].min(initial=n)
        rise = min(smooth[left_end + 1:k].max(), smooth[k + 1:right_end].max()) - smooth[k]
        found.append((rise, k))
    return [k for _, k in sorted(found, reverse=True)[:keep]]


# ------------------------------------------------------------------ levels of the data
def levels(data: np.ndarray, at_most: int = DISCRETE_LEVELS) -> np.ndarray | None:
    """The sorted distinct values of ``data`` if there are at most ``at_most``, else
    None. Exact: a probe of a few samples is confirmed on all of them."""
    flat = data.reshape(-1)
    probe = np.unique(flat[::max(1, flat.size // _PROBE)])
    if len(probe) > at_most:
        return None
    if not np.isin(flat, probe).all():
        found = np.unique(flat) if flat.size <= (1 << 22) else None
        if found is None or len(found) > at_most:
            return None
        probe = found
    return probe


def coherence(data: np.ndarray) -> float:
    """Fraction of face-neighbour pairs (along X, Y and Z) with equal values, among the
    pairs that are not both the most common value (the background)."""
    values, counts = np.unique(data[::max(1, data.shape[0] // 16)], return_counts=True)
    background = values[np.argmax(counts)]
    equal = total = 0
    for axis in range(3):
        a = np.moveaxis(data, axis, 0)
        x, y = a[1:], a[:-1]
        counted = (x != background) | (y != background)
        equal += int(np.count_nonzero(counted & (x == y)))
        total += int(np.count_nonzero(counted))
    return equal / total if total else 1.0


def label_levels(data: np.ndarray) -> np.ndarray | None:
    """The sorted labels of a label map (integer samples, :func:`coherence` at least
    :data:`LABEL_COHERENCE`), else None."""
    if not np.array_equal(data, np.round(data)) or coherence(data) < LABEL_COHERENCE:
        return None
    return np.unique(data)


def between_samples(data: np.ndarray, threshold: float) -> float:
    """The midpoint between the largest sample <= ``threshold`` and the smallest one
    above it: an iso-value that no sample equals, as far from both as possible."""
    below = float(np.max(data, where=data <= threshold, initial=-np.inf))
    above = float(np.min(data, where=data > threshold, initial=np.inf))
    if not (np.isfinite(below) and np.isfinite(above)):
        return float(threshold)
    return 0.5 * (below + above)


def suggest(data: np.ndarray) -> list[Suggestion]:
    """Suggested iso-values of ``data`` (finite samples), best first; empty for a
    constant volume. See the module docstring."""
    lo, hi = float(data.min()), float(data.max())
    if lo == hi:
        return []
    discrete, kind = levels(data), "discrete data"
    if discrete is None:
        discrete, kind = label_levels(data), "a label map"
    if discrete is not None:
        return [Suggestion(0.5 * (float(a) + float(b)),
                           f"midway between the levels {float(a):g} and {float(b):g} "
                           f"({kind}: {len(discrete)} distinct values)")
                for a, b in zip(discrete[:-1], discrete[1:])]
    counts, edges = np.histogram(data, bins=OTSU_BINS, range=(lo, hi))
    centres = 0.5 * (edges[:-1] + edges[1:])
    k = otsu(counts, centres)
    k1, k2 = otsu3(counts, centres)
    found = [(edges[k + 1], "Otsu: best split into two classes (e.g. background / object)"),
             (edges[k1 + 1], "three-class Otsu, lower threshold"),
             (edges[k2 + 1], "three-class Otsu, upper threshold")]
    found += [(edges[v + 1], f"histogram valley: a prominent local minimum of the "
                             f"histogram smoothed over {VALLEY_SMOOTHING} bins")
              for v in valleys(counts)]
    out, seen = [], set()
    for threshold, how in found:
        value = between_samples(data, float(threshold))
        if lo < value < hi and value not in seen:
            seen.add(value)
            out.append(Suggestion(value, how))
    return out
