"""Intersection methods: how the hit inside one cell is found, behind one registry.

An intersection method is a small class deriving from :class:`.base.Method`:

- ``bracket(k, s0, s1, f0, f1) -> (hit, lo, hi)`` runs in the traversal loop for every
  candidate cell, on the cell's cubic ``k`` (see :mod:`.cubic`) over the local interval
  ``[s0, s1]`` with end values ``f0``, ``f1``;
- ``refine(k, lo, hi, margin) -> s`` runs once per ray, after the loop (``margin``: how
  far the loop's float32 bracket may be off, in the local parameter);
- ``parameters``: its tunable parameters and their defaults; ``exact``: whether it
  returns the first root of the interpolant; ``spawn_floor``: the least offset (cells)
  a ray spawned from its hits needs beyond the hit's error bound, not to find the
  surface it leaves again (0 for methods that detect crossings by sign tests);
- inherited from :class:`.base.Method`, overridable: ``place_in_cell`` (re-bracket and
  refine in the cell the loop found, from a float64-exact origin) and
  ``place_on_segment`` (the hit inside a stepping ray's segment: Illinois by default,
  ``midpoint`` and ``linear`` their own rule).

Adding a method is one class and one line in ``METHODS``; every traversal, the tests
that iterate over ``METHODS`` and the benchmarks pick it up. :func:`intersect_cells`
runs a method on a batch of single cells. The shared root-finding steps (sign test,
secant, Illinois) are in :mod:`.roots`, the cell's cubic in :mod:`.cubic`. Normal
estimators are in :mod:`isomitsuba.normals`.
"""

from ..errors import ParameterError, check_choice
from ..normals import NORMALS  # noqa: F401  (re-exported: it lived here before)
from . import interpolation, marmitt, schwarze
from .base import Method

METHODS = {
    "marmitt": marmitt.Marmitt,
    "midpoint": interpolation.Midpoint,
    "linear": interpolation.Linear,
    "neubauer": interpolation.Neubauer,
    "schwarze": schwarze.Schwarze,
}


def make_method(name: str, **params):
    """The intersection method ``name`` with ``params`` (unknown ones are refused)."""
    cls = METHODS[check_choice("method", name, METHODS)]
    unknown = set(params) - set(cls.parameters)
    if unknown:
        valid = ", ".join(cls.parameters) or "none"
        raise ParameterError(f'method "{name}": unknown parameter(s) '
                             f'{", ".join(sorted(unknown))}; valid: {valid}')
    method = cls()
    for key, default in cls.parameters.items():
        setattr(method, key, type(default)(params.get(key, default)))
    return method


from .batch import intersect_cells  # noqa: E402  (needs METHODS)

__all__ = ["METHODS", "Method", "NORMALS", "make_method", "intersect_cells"]
