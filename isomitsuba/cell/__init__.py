"""Per-cell routines: intersection methods and normal estimators, each behind a registry.

``METHODS`` maps an intersection method name to a pair of pure Dr.Jit functions with a
shared signature (see :mod:`.marmitt`):

- ``bracket(k, s0, s1, f0, f1) -> (hit, lo, hi)`` runs in the traversal loop for every
  candidate cell, on the cell's cubic ``k``;
- ``refine(k, lo, hi) -> s`` runs once per ray, after the loop.

Adding a method is one module and one line here.
"""

from . import marmitt

METHODS = {
    "marmitt": (marmitt.bracket, marmitt.refine),
}

NORMALS = ("exact", "grid")
