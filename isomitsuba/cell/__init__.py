"""Per-cell routines: intersection methods and normal estimators, each behind a registry.

An intersection method is a small class with a shared interface (see
:class:`.marmitt.Marmitt`):

- ``bracket(k, s0, s1, f0, f1) -> (hit, lo, hi)`` runs in the traversal loop for every
  candidate cell, on the cell's cubic ``k`` (see :mod:`.cubic`) over the local interval
  ``[s0, s1]`` with end values ``f0``, ``f1``;
- ``refine(k, lo, hi, margin) -> s`` runs once per ray, after the loop (``margin``: how
  far the loop's float32 bracket may be off, in the local parameter);
- ``parameters``: its tunable parameters and their defaults; ``exact``: whether it
  returns the first root of the interpolant; ``spawn_floor``: the least offset (cells)
  a ray spawned from its hits needs beyond the hit's error bound, not to find the
  surface it leaves again (0 for methods that detect crossings by sign tests).

Adding a method is one class and one line in ``METHODS``. :func:`intersect_cells` runs a
method on a batch of single cells.
"""

from ..errors import ParameterError, check_choice
from . import interpolation, marmitt, schwarze

METHODS = {
    "marmitt": marmitt.Marmitt,
    "midpoint": interpolation.Midpoint,
    "linear": interpolation.Linear,
    "neubauer": interpolation.Neubauer,
    "schwarze": schwarze.Schwarze,
}

NORMALS = ("exact", "grid", "smooth")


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

__all__ = ["METHODS", "NORMALS", "make_method", "intersect_cells"]
