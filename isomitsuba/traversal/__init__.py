"""Traversals: how a ray walks the grid to its first crossing, behind one registry.

A traversal is one class deriving from :class:`.base.Traversal` that declares its
parameters and defaults, builds its structures once per volume, rebuilds what depends on
the iso-value, and finds the hit by calling the cell method (see :mod:`.base`):

- ``macrocell``: DDA that leaps over empty min-max bricks (:mod:`.macrocell`);
- ``dda``: every cell (:mod:`.dda`, which holds the cell loop all cell traversals share);
- ``octree``, ``nested``: min-max pyramids (:mod:`.octree`, :mod:`.nested`,
  :mod:`.pyramid`);
- ``march``: the study's stepping ray (:mod:`.march`).

Adding a traversal is one class and one line in :data:`TRAVERSALS`; the shape, the
tests that iterate over ``TRAVERSALS`` and the reports pick it up. Importable without a
Mitsuba variant.
"""

from ..errors import ParameterError, check_choice
from .base import Traversal
from .dda import DDA
from .macrocell import Macrocell
from .march import March
from .nested import Nested
from .octree import Octree

TRAVERSALS = {
    "macrocell": Macrocell,
    "dda": DDA,
    "octree": Octree,
    "nested": Nested,
    "march": March,
}


def parameter_owners() -> dict:
    """Parameter name -> the traversal class that declares it (names are unique)."""
    owners = {}
    for cls in TRAVERSALS.values():
        for p in cls.parameters:
            if p in owners:
                raise ParameterError(f'traversal parameter "{p}" declared by both '
                                     f'{owners[p].name} and {cls.name}')
            owners[p] = cls
    return owners


def make_traversal(name: str, **params) -> Traversal:
    """The traversal ``name`` with its parameters ``params`` (unknown ones are refused)."""
    return TRAVERSALS[check_choice("traversal", name, TRAVERSALS)](**params)


__all__ = ["TRAVERSALS", "Traversal", "make_traversal", "parameter_owners"]
