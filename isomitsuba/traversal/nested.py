"""The ``nested`` traversal: nested min-max grids whose refinement ``factors`` (coarsest
first, powers of two) give the brick sizes, walked without a stack (:mod:`.pyramid`).
``"4,4"``: grids of 16^3- and 4^3-cell bricks."""

from __future__ import annotations

import numpy as np

from ..errors import ParameterError
from .pyramid import PyramidTraversal


class Nested(PyramidTraversal):
    """Nested min-max grids with refinement ``factors``."""

    name = "nested"
    parameters = {"factors": "4,4"}

    @classmethod
    def parse(cls, name, value):
        try:
            f = [int(v) for v in str(value).split(",")]
        except ValueError:
            f = []
        if not f or any(v < 2 or v & (v - 1) for v in f):
            raise ParameterError(f'isosurface: factors must be powers of two >= 2 '
                                 f'separated by commas (e.g. "4,4"), got "{value}"')
        return ",".join(str(v) for v in f)

    def sizes(self):
        f = [int(v) for v in self.factors.split(",")]
        return tuple(int(np.prod(f[i:])) for i in range(len(f)))
