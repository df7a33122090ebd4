"""Which instruction set Dr.Jit's LLVM backend compiles kernels for, and an opt-in to
re-target it (to measure AVX2 code on an AVX-512 machine).

Dr.Jit 1.5 compiles for the host CPU (``znver5``, AVX-512, 16 lanes here) and exports
``jit_llvm_set_target(cpu, features, vector_width)`` in ``libdrjit-core.so`` (C++ names,
no Python binding). :func:`set_llvm_isa` calls it through ``ctypes`` and checks the
result with the getters ``jit_llvm_target_cpu`` / ``_features`` / ``jit_llvm_vector_width``.

Opt in with the environment variable ``ISOMITSUBA_LLVM_ISA=avx2`` (applied when an
``llvm_*`` variant is set, see :func:`apply_env`) or the benchmarks' ``--isa avx2``.

What it changes, and what not:

- every Dr.Jit kernel compiled afterwards (this project's, Mitsuba's film and sampler
  kernels, the ray-generation and shading code around Embree calls) is compiled for
  the named CPU with the named features and ``vector_width`` lanes;
- **Embree** (the mesh peer, sdfgrid's BVH) is a separate library that picks its own
  ISA at run time from the CPU: it keeps using AVX-512 on an AVX-512 machine;
- the code runs on the host CPU: an ``avx2`` kernel on Zen 5 is AVX2 instructions at
  Zen 5's clock and caches, a proxy for an AVX2 CPU, not the same machine.

Kernel caches do not mix targets: Dr.Jit writes the target CPU and features into each
kernel's IR (``"target-cpu"="znver3"``), so the kernel hash (the cache key, in memory
and in ``~/.drjit``) differs per target (``tests/test_isa.py`` checks this).
"""

from __future__ import annotations

import ctypes
import os

from .errors import ParameterError

ENV = "ISOMITSUBA_LLVM_ISA"

# name -> (LLVM cpu, LLVM features, lanes). "avx2": Zen 3 (the AVX2 AMD EPYC generation),
# AVX-512 explicitly off. "native": what Dr.Jit chose at start-up (restored as recorded).
ISAS = {
    "avx2": ("znver3", "+avx2,+avx,+fma,+f16c,+bmi,+bmi2,+lzcnt,+popcnt,+sse4.2,"
             "-avx512f,-avx512vl,-avx512bw,-avx512dq,-avx512cd", 8),
}

_native = None          # (cpu, features, width) at the first query, before any change


def _lib():
    import drjit as dr
    return ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))


def _init_llvm():
    """Make sure Dr.Jit's LLVM backend is initialised (it fills the target on init)."""
    import drjit as dr
    if not dr.has_backend(dr.JitBackend.LLVM):
        raise ParameterError("llvm ISA: Dr.Jit has no LLVM backend in this process")


def llvm_target() -> dict:
    """Dr.Jit's current LLVM target: ``{"cpu", "features", "width"}`` (from the getters
    of ``libdrjit-core.so``)."""
    global _native
    _init_llvm()
    lib = _lib()
    cpu = lib._Z19jit_llvm_target_cpuv
    cpu.restype = ctypes.c_char_p
    feat = lib._Z24jit_llvm_target_featuresv
    feat.restype = ctypes.c_char_p
    width = lib._Z21jit_llvm_vector_widthv
    width.restype = ctypes.c_uint32
    got = {"cpu": (cpu() or b"").decode(), "features": (feat() or b"").decode(),
           "width": int(width())}
    if _native is None:
        _native = (got["cpu"], got["features"], got["width"])
    return got


def describe(target: dict | None = None) -> str:
    """One line for report headers: cpu, AVX-512 on or off in the features, lanes."""
    t = llvm_target() if target is None else target
    feats = t["features"].split(",")
    isa = "AVX-512" if "+avx512f" in feats else "AVX2" if "+avx2" in feats else "other"
    note = f" (re-targeted by isomitsuba.isa: {current()})" if current() != "native" else ""
    return f"{isa}, {t['width']} lanes, LLVM cpu {t['cpu']}{note}"


_current = "native"


def current() -> str:
    """The name last applied by :func:`set_llvm_isa` (``"native"`` if none)."""
    return _current


def set_llvm_isa(name: str) -> dict:
    """Compile every later Dr.Jit kernel for ``name`` (``"avx2"``, or ``"native"`` to
    return to Dr.Jit's own choice); returns :func:`llvm_target` after the change,
    checked against what was asked. Embree keeps its own ISA (module doc)."""
    global _current
    before = llvm_target()          # records the native target on first use
    if name == "native":
        cpu, features, width = _native
    elif name in ISAS:
        cpu, features, width = ISAS[name]
        flags = open("/proc/cpuinfo").read() if os.path.exists("/proc/cpuinfo") else ""
        if name == "avx2" and " avx2" not in flags:
            raise ParameterError("llvm ISA avx2: this CPU has no AVX2 "
                                 "(/proc/cpuinfo), so AVX2 kernels would not run")
    else:
        raise ParameterError(f'Invalid llvm ISA "{name}", must be one of: '
                             f'{", ".join(["native", *ISAS])}')
    f = _lib()._Z19jit_llvm_set_targetPKcS0_j
    f.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    f.restype = None
    f(cpu.encode(), features.encode(), width)
    got = llvm_target()
    if (got["cpu"], got["features"], got["width"]) != (cpu, features, width):
        raise RuntimeError(f"jit_llvm_set_target({cpu!r}, ..., {width}) did not take: "
                           f"Dr.Jit reports {got} (before: {before})")
    _current = name
    return got


def apply_env() -> str | None:
    """Apply ``ISOMITSUBA_LLVM_ISA`` (if set and not already applied); the name applied."""
    name = os.environ.get(ENV, "").strip().lower()
    if not name or name == _current:
        return None
    try:
        set_llvm_isa(name)
    except ParameterError as exc:
        raise ParameterError(f"{ENV}={name}: {exc}") from None
    return name
