"""Min-max pyramids: the skip structure of the ``octree`` and ``nested`` traversals.

A pyramid is a stack of min-max brick grids, coarsest first, whose brick sizes are
powers of two that divide each other. The cell loop (:mod:`.dda`) looks the current cell
up in every level and leaps over the coarsest node whose [min, max] misses the
iso-value. The bounds do not depend on the iso-value (they are compared with it in the
kernel), so nothing is rebuilt when it changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from ..grid import gather, upload
from .dda import CellTraversal


@dataclass
class BrickLevel:
    """One level of a min-max pyramid: ``size`` cells per brick edge (a power of two),
    bounds flat in (Mz, My, Mx) order over ``dims_xyz`` bricks."""
    size: int
    mins: object
    maxs: object
    dims_xyz: tuple


@dataclass
class MinMaxPyramid:
    """The levels of a pyramid, coarsest first (a dataclass of fields only, see
    :class:`~isomitsuba.grid.GridStore`)."""
    levels: tuple

    def box(self, idx, iso, active):
        """Octree / nested grids without a stack: every step looks the cell up in every
        level and takes the coarsest node whose [min, max] misses the iso-value (a
        restart from the root, instead of the study's local rays into the children)."""
        occupied, box_lo, box_size = mi.Bool(True), idx, mi.Vector3i(1)
        for level in reversed(self.levels):          # fine to coarse: coarse wins
            shift = level.size.bit_length() - 1
            bx, by, _ = level.dims_xyz
            m = idx >> shift
            b = mi.UInt32(m.x) + bx * (mi.UInt32(m.y) + by * mi.UInt32(m.z))
            full = ((gather(level.mins, b, active) <= iso) &
                    (gather(level.maxs, b, active) >= iso))
            box_lo = dr.select(full, box_lo, m << shift)
            box_size = dr.select(full, box_size, mi.Vector3i(level.size))
            occupied &= full
        return occupied, box_lo, box_size


class PyramidTraversal(CellTraversal):
    """A cell traversal over a :class:`MinMaxPyramid`; subclasses say its brick sizes
    (:meth:`sizes`, cells per edge, coarsest first)."""

    def sizes(self) -> tuple:
        raise NotImplementedError

    def build(self, values, bricks):
        levels = []
        for size in self.sizes():
            mins, maxs = bricks(size)
            levels.append(BrickLevel(size, upload(mins), upload(maxs), mins.shape[::-1]))
        dr.eval([(level.mins, level.maxs) for level in levels])
        self.skip = MinMaxPyramid(tuple(levels))
