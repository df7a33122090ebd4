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
  ISA at run time from the CPU (AVX-512 on an AVX-512 machine), once, when Mitsuba
  creates its device. A process started with :func:`child_env` (or re-started by
  :func:`reexec`) caps it too: ``embree_isa.c``, built here on first use with the
  system's C compiler and preloaded (``LD_PRELOAD``), appends ``max_isa=avx2`` to the
  configuration Mitsuba gives Embree; :func:`embree_config` reads back what Embree got.
  Without it (``ISOMITSUBA_LLVM_ISA`` set by hand) Embree keeps the CPU's widest ISA;
- the code runs on the host CPU: an ``avx2`` kernel on Zen 5 is AVX2 instructions at
  Zen 5's clock and caches, a proxy for an AVX2 CPU, not the same machine.

Kernel caches do not mix targets: Dr.Jit writes the target CPU and features into each
kernel's IR (``"target-cpu"="znver3"``), so the kernel hash (the cache key, in memory
and in ``~/.drjit``) differs per target (``tests/test_isa.py`` checks this).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

from .errors import ParameterError

ENV = "ISOMITSUBA_LLVM_ISA"
EMBREE_ENV = "ISOMITSUBA_EMBREE_CONFIG"      # read by embree_isa.c
EMBREE_SHIM = Path(__file__).with_name("embree_isa.c")
# name -> Embree's max_isa (Embree 3's names)
EMBREE_ISAS = {"avx2": "avx2"}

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


# ------------------------------------------------------------------ Embree ------------

def embree_shim() -> str:
    """The path of ``embree_isa.c`` compiled (``cc -shared``), built once per version
    of the source into ``~/.cache/isomitsuba`` (``XDG_CACHE_HOME``)."""
    source = EMBREE_SHIM.read_bytes()
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "isomitsuba"
    out = cache / f"embree_isa-{hashlib.sha1(source).hexdigest()[:12]}.so"
    if out.exists():
        return str(out)
    cc = next((c for c in (os.environ.get("CC"), "cc", "gcc") if c and shutil.which(c)), None)
    if cc is None:
        raise ParameterError("capping Embree's ISA needs a C compiler (cc / gcc) to build "
                             f"{EMBREE_SHIM.name}: apt-get install gcc libc6-dev")
    cache.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.name}.{os.getpid()}.tmp")
    proc = subprocess.run([cc, "-O2", "-shared", "-fPIC", str(EMBREE_SHIM), "-o", str(tmp),
                           "-ldl"], capture_output=True, text=True)
    if proc.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise ParameterError(f"building {EMBREE_SHIM.name} with {cc} failed:\n"
                             f"{proc.stderr.strip()}")
    os.replace(tmp, out)           # atomic: concurrent builders leave one complete file
    return str(out)


def child_env(name: str, env: dict | None = None) -> dict:
    """The environment (a copy of ``env``, default ``os.environ``) of a child process
    whose Dr.Jit kernels *and* Embree use the ISA ``name`` (``"native"``: both their
    own choice, the shim and both variables removed)."""
    env = dict(os.environ if env is None else env)
    preload = [p for p in env.get("LD_PRELOAD", "").split(":")
               if p and not Path(p).name.startswith("embree_isa-")]
    env.pop(ENV, None)
    env.pop(EMBREE_ENV, None)
    if name != "native":
        if name not in ISAS:
            raise ParameterError(f'Invalid llvm ISA "{name}", must be one of: '
                                 f'{", ".join(["native", *ISAS])}')
        env[ENV] = name
        env[EMBREE_ENV] = f"max_isa={EMBREE_ISAS[name]}"
        preload.insert(0, embree_shim())
    if preload:
        env["LD_PRELOAD"] = ":".join(preload)
    else:
        env.pop("LD_PRELOAD", None)
    return env


def embree_config() -> str | None:
    """The configuration string Embree's device was created with in this process, where
    the shim is preloaded (``""`` before Mitsuba creates the device: it does so on the
    first scene); ``None`` without the shim."""
    try:
        buf = (ctypes.c_char * 1024).in_dll(ctypes.CDLL(None), "isomitsuba_embree_config")
    except (ValueError, OSError):
        return None
    return buf.value.decode()


def describe_embree() -> str:
    """One line for report headers: Embree's ISA in this process."""
    config = embree_config()
    if config is None:
        return "Embree: the CPU's widest ISA (its own choice; not capped in this process)"
    if not config:
        return (f"Embree: {EMBREE_SHIM.name} preloaded, no Embree device yet (Mitsuba "
                f"creates it with the first scene)")
    caps = [kv.split("=", 1)[1] for kv in config.split(",") if kv.startswith("max_isa=")]
    if not caps:
        return f"Embree: not capped (device configuration \"{config}\")"
    return (f"Embree: capped at {caps[-1].upper()} (device configuration \"{config}\", "
            f"{EMBREE_SHIM.name} preloaded)")


def reexec(name: str) -> None:
    """Re-start this script (``sys.argv``, so only from a script's own command line)
    with :func:`child_env` ``(name)`` unless it already runs so; call before Mitsuba is
    imported. ``"native"`` never re-starts."""
    if name == "native" or (os.environ.get(ENV) == name and embree_config() is not None):
        return
    env = child_env(name)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.argv], env)
