"""No silent black images: integrators that cannot see iso-surfaces are refused.

Mitsuba 3.9.1's own integrators (``path``, ``direct``, ``aov``, ``volpath``, ...) and
its Python ones (``prb``, ``prb_basic``, ``direct_projective``, ...) intersect rays
with the scene's native ray tracer, which only sees an iso-surface's degenerate
stand-in mesh: they would render the scene as if the iso-surface were not there. So a
render of a scene holding iso-surfaces by such an integrator raises
:class:`~isomitsuba.errors.ParameterError` naming the project's equivalent
(``path`` -> ``isopath``, ``direct`` -> ``isodirect``, ``aov`` -> ``isoaov``, ...).

The check runs in ``mi.render``, in ``Integrator.render`` (Mitsuba's C++ integrators) and in
``ADIntegrator.render`` / ``render_forward`` / ``render_backward`` (its Python
integrators), which :func:`install` wraps once per variant: ``mi.render``,
``integrator.render`` and the command line all go through them. Scenes without
iso-surfaces, the project's integrators (an ``isoaov`` with a nested integrator only if
the nested one is iso-aware too) and Python integrators of the user's (which may call
:mod:`.bridge`) are not affected. Iso-surfaces inside a ``shapegroup`` (placed
by ``instance`` shapes) are refused for every integrator: the bridge cannot reach them.
The cost is a Python loop over ``scene.shapes()`` per render call (and an
``mi.traverse`` of scenes with instances).
"""

from __future__ import annotations

import functools

import mitsuba as mi

from ..errors import ParameterError

# Mitsuba integrator (class name, as ``class_name()`` or the Python class says) ->
# (its plugin name, the project's equivalent)
EQUIVALENTS = {
    "PathIntegrator": ("path", "isopath"),
    "VolumetricPathIntegrator": ("volpath", "isopath"),
    "VolumetricMISPathIntegrator": ("volpathmis", "isopath"),
    "ParticleTracerIntegrator": ("ptracer", "isopath"),
    "DirectIntegrator": ("direct", "isodirect"),
    "AOVIntegrator": ("aov", "isoaov"),
    "DepthIntegrator": ("depth", '"isoaov" with aovs="dd:depth"'),
    "MomentIntegrator": ("moment", None),
    "StokesIntegrator": ("stokes", None),
    "PRBIntegrator": ("prb", "isopath"),
    "BasicPRBIntegrator": ("prb_basic", "isopath"),
    "PRBVolpathIntegrator": ("prbvolpath", "isopath"),
    "PRBProjectiveIntegrator": ("prb_projective", "isopath"),
    "DirectProjectiveIntegrator": ("direct_projective", "isodirect"),
    "VolumetricPrimitiveRadianceFieldIntegrator": ("volprim_rf_basic", None),
}
PROJECT_INTEGRATORS = ("isodirect", "isopath", "isoaov", "multisample")


def _class_name(integrator) -> str:
    """The integrator's implementation class: Python subclasses report their base's
    ``class_name()`` (``SamplingIntegrator``), so their own type name is used."""
    if type(integrator).__module__.startswith("mitsuba.python"):
        return type(integrator).__name__
    return integrator.class_name()


def iso_aware(integrator) -> bool:
    """Whether ``integrator`` may see iso-surfaces: not one of Mitsuba's own (its C++
    plugins and ``mitsuba.ad.integrators``, which trace the native scene only). A
    Python integrator of the user's is given the benefit of the doubt (it may call the
    bridge); the project's ``isoaov`` is checked for its nested integrator."""
    if type(integrator).__module__.split(".")[0] == "mitsuba":
        return False
    nested = getattr(integrator, "nested", None)
    return nested is None or iso_aware(nested)


def blind_integrator_message(integrator) -> str:
    """The one-line refusal for ``integrator`` (not iso-aware) on an iso-surface scene."""
    if type(integrator).__module__.startswith("isomitsuba."):
        nested = integrator.nested
        return (f"{type(integrator).__name__} with a nested {_describe(nested)}: the "
                f"nested integrator cannot see iso-surfaces; nest one of "
                f"{', '.join(PROJECT_INTEGRATORS[:2])}")
    return (f"{_describe(integrator)} cannot see iso-surfaces (Mitsuba 3.9.1 traces "
            f"only their stand-in meshes, the image would lack them): use "
            f"{_equivalent(integrator)} (see docs/bridge.md)")


def _describe(integrator) -> str:
    name = _class_name(integrator)
    plugin = EQUIVALENTS.get(name, (None,))[0]
    return f'integrator "{plugin}"' if plugin else f"integrator {name}"


def _equivalent(integrator) -> str:
    name = _class_name(integrator)
    if not iso_aware(integrator) and type(integrator).__module__.startswith("isomitsuba."):
        return _equivalent(integrator.nested)
    equivalent = EQUIVALENTS.get(name, (None, None))[1]
    if equivalent is None:
        return f"one of the iso-aware integrators {', '.join(PROJECT_INTEGRATORS)}"
    return equivalent if '"' in equivalent else f'"{equivalent}"'


def has_isosurfaces(scene) -> bool:
    """Whether ``scene`` holds iso-surface stand-ins."""
    return any(hasattr(s, "isosurface") for s in scene.shapes())


def instanced_isosurfaces(scene) -> list:
    """Ids of the iso-surfaces inside the ``shapegroup`` shapes of ``scene``, where it
    has ``instance`` shapes (found through ``mi.traverse(scene)``)."""
    if not any(shape.class_name() == "Instance" for shape in scene.shapes()):
        return []
    # Shape groups are children of the scene, not of their instances
    direct = {id(shape) for shape in scene.shapes()}
    return [node.id() or "isosurface" for node in mi.traverse(scene).hierarchy
            if hasattr(node, "isosurface") and id(node) not in direct]


def check(integrator, scene):
    """Raise :class:`ParameterError` if ``scene`` holds iso-surfaces that
    ``integrator`` cannot see, or iso-surfaces in a ``shapegroup`` (which no integrator
    sees in Mitsuba 3.9.1)."""
    instanced = instanced_isosurfaces(scene) if isinstance(scene, mi.Scene) else []
    if instanced:
        raise ParameterError(
            f"isosurface {', '.join(instanced)} is inside a shapegroup / instance, which "
            f"Mitsuba 3.9.1 traces natively only: place each copy as its own isosurface "
            f"with a to_world instead (see docs/bridge.md)")
    if isinstance(scene, mi.Scene) and integrator is not None and not iso_aware(integrator) and \
            has_isosurfaces(scene):
        raise ParameterError(blind_integrator_message(integrator))


def _checked(method):
    """``method(self, scene, ...)`` preceded by :func:`check`, wrapped once."""
    if getattr(method, "_iso_checked", False):
        return method

    @functools.wraps(method)
    def wrapper(self, scene, *args, **kwargs):
        check(self, scene)
        return method(self, scene, *args, **kwargs)

    wrapper._iso_checked = True
    return wrapper


def _checked_render(render):
    """``mi.render`` preceded by :func:`check` (outside its ``dr.custom`` operation, which
    would turn the refusal into a generic ``RuntimeError``), wrapped once."""
    if getattr(render, "_iso_checked", False):
        return render

    @functools.wraps(render)
    def wrapper(scene, *args, **kwargs):
        integrator = kwargs.get("integrator", args[2] if len(args) > 2 else None)
        if isinstance(scene, mi.Scene):
            check(integrator if integrator is not None else scene.integrator(), scene)
        return render(scene, *args, **kwargs)

    wrapper._iso_checked = True
    return wrapper


def install():
    """Wrap the render entry points of the current variant's integrators, and
    ``mi.render`` (idempotent)."""
    mi.render = _checked_render(mi.render)
    mi.Integrator.render = _checked(mi.Integrator.render)
    if mi.variant() is not None and not mi.variant().startswith("scalar"):
        from mitsuba.python.ad.integrators import common
        for cls in vars(common).values():
            if isinstance(cls, type) and issubclass(cls, common.ADIntegrator):
                for name in ("render", "render_forward", "render_backward"):
                    if name in vars(cls):
                        setattr(cls, name, _checked(vars(cls)[name]))


install()
