"""The ``octree`` traversal: a min-max octree of ``depth`` levels below the root, nodes of
``2^depth`` ... 2 cells per edge, walked without a stack (:mod:`.pyramid`)."""

from __future__ import annotations

from ..errors import ParameterError
from .pyramid import PyramidTraversal


class Octree(PyramidTraversal):
    """Min-max octree of ``depth`` levels (1..10)."""

    name = "octree"
    parameters = {"depth": 4}

    @classmethod
    def parse(cls, name, value):
        try:
            depth = int(value)
        except (TypeError, ValueError):
            raise ParameterError(f'isosurface: depth must be an integer in 1..10, got '
                                 f'"{value}"') from None
        if not 1 <= depth <= 10:
            raise ParameterError(f"isosurface: depth must be in 1..10, got {depth}")
        return depth

    def sizes(self):
        return tuple(2 ** level for level in range(self.depth, 0, -1))
