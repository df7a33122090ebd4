"""The interface of a traversal: how a ray walks the grid to the cell (or segment) that
holds its first crossing.

A traversal declares its parameters with their defaults (:attr:`Traversal.parameters`)
and how each is checked (:meth:`Traversal.parse`); it builds what it needs once per
volume (:meth:`Traversal.build`), rebuilds what depends on the iso-value
(:meth:`Traversal.set_iso`), and finds the hit (:meth:`Traversal.find`), calling the cell
method for the root: the loop calls the cell method, never the reverse.

Conventions: grid space as in :mod:`isomitsuba.grid`; rays arrive re-based at their entry
into the box that may hold the surface (``s = 0``), with a unit direction (cells per unit
of ``s``), ``s`` in ``[0, s_end]``.
"""

from __future__ import annotations

from ..errors import ParameterError


class Traversal:
    """Base class of the traversals (see the module doc).

    Class attributes: ``name`` (the registry key), ``parameters`` (name -> default, as
    a scene gives it), ``exact`` (True for exact first-hit traversals: with an exact
    cell method they return the first root along the ray, bit-identical to ``dda``).
    Instances hold each parameter, checked, as an attribute of its name.
    """

    name = ""
    parameters: dict = {}
    exact = True

    def __init__(self, **params):
        unknown = set(params) - set(self.parameters)
        if unknown:
            valid = ", ".join(self.parameters) or "none"
            raise ParameterError(f'traversal "{self.name}": unknown parameter(s) '
                                 f'{", ".join(sorted(unknown))}; valid: {valid}')
        for key, default in self.parameters.items():
            setattr(self, key, self.parse(key, params.get(key, default)))

    @classmethod
    def parse(cls, name: str, value):
        """The checked, typed value of parameter ``name`` given as ``value`` (raises
        :class:`~isomitsuba.errors.ParameterError` naming it and what is allowed)."""
        return value

    def build(self, values, bricks) -> None:
        """Build the per-volume structures from the samples ``values`` (numpy, (Z, Y,
        X)); ``bricks(size)`` gives the (min, max) of every ``size``^3-cell brick (cached:
        :class:`~.macrocell.MinMaxBricks`)."""

    def bind_grid(self, grid) -> None:
        """Called after :meth:`build` with the shape's
        :class:`~isomitsuba.grid.GridStore`, for traversals whose per-iso structures
        are built by a Dr.Jit kernel from the samples on the device."""

    def set_iso(self, iso: float) -> None:
        """Rebuild what depends on the iso-value (milliseconds at most: called by
        :meth:`IsoSurface.set_iso <isomitsuba.shape.IsoSurface.set_iso>`)."""

    def step_budget(self, shape_xyz) -> int:
        """Loop iterations a walk through a grid of ``shape_xyz`` nodes may take: never
        reached by a step that advances (``tests/test_bounds.py``); a lane that reaches
        it ends with no hit and is counted (``IsoSurface.traversal_exhausted``)."""
        raise NotImplementedError

    def find(self, grid, method, o64, d64, o, d, s_end, iso, active, budget):
        """First hit of the rays ``o + s d`` (float32; ``o64``, ``d64``: the same in
        float64) for the cell ``method``, on the :class:`~isomitsuba.grid.GridStore`
        ``grid`` at the (opaque) iso-value ``iso``, in at most ``budget`` (opaque
        ``mi.UInt32``, :meth:`step_budget`) loop iterations.

        Returns ``(found, cell, s, steps, exhausted)``: where ``found``, the hit at ``s``
        (``mi.Float64``, from the entry) in ``cell`` (``mi.Vector3i``); ``steps``: the
        loop iterations, the cost measure of the benchmarks; ``exhausted``: lanes that
        the budget ended (reported as no hit)."""
        raise NotImplementedError

    def occluded(self, grid, method, o64, d64, o, d, s_end, iso, active, budget):
        """Whether :meth:`find` finds a hit (same arguments), for shadow rays: where a
        traversal knows that before it places the hit, it skips the placement."""
        return self.find(grid, method, o64, d64, o, d, s_end, iso, active, budget)[0]

    def describe(self) -> str:
        """The traversal and its parameters, for ``repr``."""
        args = ", ".join(f"{k}={getattr(self, k)}" for k in self.parameters)
        return f"{self.name}({args})" if args else self.name
