"""isomitsuba: direct ray casting of iso-surfaces of volume grids in Mitsuba 3 / Dr.Jit.

Importing the package registers its plugins (the ``isosurface`` shape and the project's
integrators) for the current Mitsuba variant, and again whenever the variant changes.
Use :func:`set_variant` rather than ``mi.set_variant`` for ``llvm_*`` variants: it
checks first that Dr.Jit will load a libLLVM >= 17 and otherwise stops with the fix,
instead of letting LLVM abort the process.
"""

from __future__ import annotations

import importlib
import sys

from .preflight import check_llvm, set_variant

__version__ = "0.1.0"

# Modules that define classes on variant-specific Mitsuba types, or register plugins;
# re-imported on every variant change, as Mitsuba does for its Python plugins.
_VARIANT_MODULES = (
    "isomitsuba.integrators.bridge",
    "isomitsuba.shape",
    "isomitsuba.integrators.standin",
    "isomitsuba.integrators.direct",
    "isomitsuba.integrators.path",
    "isomitsuba.integrators.aov",
    "isomitsuba.samplers.subpixel",
    "isomitsuba.integrators.hitreuse",
    "isomitsuba.integrators.multisample",
    "isomitsuba.integrators.check",
)


def _register(variant):
    if variant is None:
        return
    if variant.startswith("llvm_"):
        check_llvm()
        # Opt-in: ISOMITSUBA_LLVM_ISA=avx2 compiles Dr.Jit's kernels for AVX2 (isa.py)
        from .isa import apply_env
        apply_env()
    for name in _VARIANT_MODULES:
        if name in sys.modules:
            importlib.reload(sys.modules[name])
        else:
            importlib.import_module(name)


def _on_variant_change(old, new):
    _register(new)


try:
    import mitsuba as _mi
except ImportError:           # the volume readers work without Mitsuba
    _mi = None
else:
    _mi.detail.add_variant_callback(_on_variant_change)
    _register(_mi.variant())

__all__ = ["set_variant", "check_llvm", "__version__"]
