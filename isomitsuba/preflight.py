"""Check, before Dr.Jit is imported, that its LLVM backend will find a usable libLLVM.

Dr.Jit 1.5 needs libLLVM >= 17. With an older one (Debian bookworm's default
``libllvm14``/``libllvm15``) it does not raise: the whole process aborts (SIGABRT) with
``LLVM ERROR: Cannot select ... fminimum`` as soon as a kernel uses ``dr.minimum``.
This module predicts which library Dr.Jit will load and refuses a bad one with a
Python exception that says what to do instead.

It deliberately imports neither ``drjit`` nor ``mitsuba`` at module level and never
loads libLLVM into this process (a probe, when needed, runs in a subprocess), so it
can run first. It only uses the standard library and can also be run as a script::

    python isomitsuba/preflight.py      # prints the library found; exit status 1 if unusable

How Dr.Jit 1.5 picks its libLLVM on Linux (``jitc_llvm_api_init`` and
``jitc_find_library`` in drjit-core), mirrored by :func:`find_llvm`:

1. a libLLVM already loaded into the process (by another library) is reused;
2. else, if ``DRJIT_LIBLLVM_PATH`` is set and non-empty, exactly that file is
   ``dlopen``-ed; if that fails there is no LLVM backend at all;
3. else ``dlopen("libLLVM.so")`` through the normal loader search path;
4. else the newest match of ``/usr/lib/{x86_64-linux-gnu,aarch64-linux-gnu,wsl/lib}/
   libLLVM*.so.*`` (version-aware sort, regular files preferred over symlinks).
"""

from __future__ import annotations

import functools
import glob
import os
import platform
import re
import shutil
import struct
import subprocess
import sys
from dataclasses import dataclass

__all__ = ["LLVMInfo", "LLVMVersionError", "MIN_LLVM_MAJOR", "find_llvm", "check_llvm",
           "set_variant"]

MIN_LLVM_MAJOR = 17
"""Oldest LLVM major version Dr.Jit 1.5's LLVM backend works with."""

ENV_VAR = "DRJIT_LIBLLVM_PATH"

# The ``source`` values of :class:`LLVMInfo`, in Dr.Jit's order of precedence
SOURCE_LOADED = "loaded in process"
SOURCE_ENV = ENV_VAR
SOURCE_LOADER = "loader (libLLVM.so)"
SOURCE_GLOB = "glob"
SOURCE_NONE = "not found"

GLOB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib/wsl/lib")
GLOB_PATTERN = "libLLVM*.so.*"


@dataclass(frozen=True)
class LLVMInfo:
    """The libLLVM that Dr.Jit's LLVM backend would load.

    ``path`` is None when none was found. ``version`` is None when it could not be
    determined (``detail`` then says why). ``source`` tells how it was found: one of
    ``"loaded in process"``, ``"DRJIT_LIBLLVM_PATH"``, ``"loader (libLLVM.so)"``,
    ``"glob"`` or ``"not found"``.
    """

    path: str | None
    version: tuple[int, ...] | None
    source: str
    detail: str = ""

    @property
    def major(self) -> int | None:
        return self.version[0] if self.version else None

    def describe(self) -> str:
        """One line: path, version and how it was found."""
        if self.path is None:
            return f"no libLLVM found ({self.detail})" if self.detail else "no libLLVM found"
        version = "LLVM " + ".".join(map(str, self.version)) if self.version else "unknown version"
        text = f"{self.path} ({version}, found via {self.source})"
        return f"{text}; {self.detail}" if self.detail else text


class LLVMVersionError(RuntimeError):
    """No libLLVM, or one too old for Dr.Jit's LLVM backend (which would abort the process)."""


# ------------------------------------------------------------------------------------
# Version of a library, from its file name or (failing that) from a subprocess probe
# ------------------------------------------------------------------------------------

_NAME_DASH = re.compile(r"^libLLVM-(\d+(?:\.\d+)*)")        # libLLVM-15.so.1, libLLVM-17.so
_NAME_SOVER = re.compile(r"^libLLVM\.so\.(\d+(?:\.\d+)*)")  # libLLVM.so.19.1


def version_from_name(path: str) -> tuple[int, ...] | None:
    """Parse the LLVM version from a library's file name, or return None.

    ``libLLVM-15.so.1`` -> (15,), ``libLLVM-14.0.6.so.1`` -> (14, 0, 6),
    ``libLLVM.so.19.1`` -> (19, 1), ``libLLVM-17git.so`` -> (17,). A bare
    ``libLLVM.so`` (or an ABI-looking ``libLLVM.so.1``) gives None.
    """
    name = os.path.basename(path)
    match = _NAME_DASH.match(name)
    if match:
        return tuple(int(part) for part in match.group(1).split("."))
    match = _NAME_SOVER.match(name)
    if match:
        version = tuple(int(part) for part in match.group(1).split("."))
        # LLVM has shipped shared libraries since 3.x; "libLLVM.so.1" is an ABI number
        if version[0] >= 3:
            return version
    return None


_PROBE = r"""
import ctypes, sys
try:
    lib = ctypes.CDLL(sys.argv[1])
except OSError as e:
    print("error", str(e).replace("\n", " "))
    sys.exit(0)
try:
    get_version = lib.LLVMGetVersion
except AttributeError:
    print("old")
    sys.exit(0)
v = [ctypes.c_uint(0) for _ in range(3)]
get_version(*(ctypes.byref(x) for x in v))
print("version", *(x.value for x in v))
"""


def probe_version(path: str) -> tuple[tuple[int, ...] | None, str]:
    """Load ``path`` in a *subprocess* and ask it for its version.

    Returns ``(version, detail)``. ``LLVMGetVersion`` exists since LLVM 16, so a
    library without it is older than 16: version None, detail saying so.
    """
    try:
        proc = subprocess.run([sys.executable, "-I", "-c", _PROBE, path],
                              capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.SubprocessError) as exc:
        return None, f"version probe failed: {exc}"
    words = proc.stdout.split()
    if proc.returncode != 0 or not words:
        return None, f"version probe failed (exit status {proc.returncode}): {proc.stderr.strip()}"
    if words[0] == "version" and len(words) == 4:
        return tuple(int(w) for w in words[1:]), ""
    if words[0] == "old":
        return None, "it has no LLVMGetVersion(), so it is older than LLVM 16"
    return None, "it cannot be loaded: " + proc.stdout.strip().removeprefix("error ")


def _describe_file(path: str, source: str, detail: str = "") -> LLVMInfo:
    """An :class:`LLVMInfo` for an existing file: version from its real name, its
    link name, or a subprocess probe, in that order."""
    version = version_from_name(os.path.realpath(path)) or version_from_name(path)
    if version is None:
        version, probe_detail = probe_version(path)
        detail = "; ".join(d for d in (detail, probe_detail) if d)
    return LLVMInfo(path=path, version=version, source=source, detail=detail)


# ------------------------------------------------------------------------------------
# (a) A libLLVM already mapped into this process
# ------------------------------------------------------------------------------------

_MAPPED_NAME = re.compile(r"^libLLVM([-.]|$)")  # not libLLVMSPIRVLib & co.


def _loaded_llvm() -> list[str]:
    """Distinct libLLVM files mapped into this process, in address order."""
    found: list[str] = []
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as maps:
            for line in maps:
                fields = line.split(maxsplit=5)
                if len(fields) < 6:
                    continue
                path = fields[5].strip().removesuffix(" (deleted)")
                if _MAPPED_NAME.match(os.path.basename(path)) and path not in found:
                    found.append(path)
    except OSError:
        pass
    return found


# ------------------------------------------------------------------------------------
# (c) What dlopen("libLLVM.so") would find, without loading it
# ------------------------------------------------------------------------------------

def _ldconfig_cache(name: str) -> list[str]:
    """Paths the loader cache (``ldconfig -p``) lists for ``name``, this ABI first."""
    ldconfig = (shutil.which("ldconfig")
                or next((p for p in ("/sbin/ldconfig", "/usr/sbin/ldconfig")
                         if os.access(p, os.X_OK)), None))
    if ldconfig is None:
        return []
    try:
        out = subprocess.run([ldconfig, "-p"], capture_output=True, text=True,
                             timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    # Lines read: "\tlibLLVM.so (libc6,x86-64) => /usr/lib/x86_64-linux-gnu/libLLVM.so"
    is_64bit = struct.calcsize("P") == 8
    native, other = [], []
    for line in out.splitlines():
        match = re.match(r"^\s*(\S+)\s+\(([^)]*)\)\s+=>\s+(.+)$", line)
        if not match or match.group(1) != name:
            continue
        (native if ("64" in match.group(2)) == is_64bit else other).append(match.group(3))
    return native + other


def _ld_library_path() -> list[str]:
    return [d for d in os.environ.get("LD_LIBRARY_PATH", "").replace(";", ":").split(":") if d]


def _system_dirs() -> list[str]:
    """The loader's trusted directories (Debian multiarch first)."""
    multiarch = f"{platform.machine()}-linux-gnu"
    dirs = [f"/lib/{multiarch}", f"/usr/lib/{multiarch}", "/lib", "/usr/lib"]
    if struct.calcsize("P") == 8:
        dirs += ["/lib64", "/usr/lib64"]
    return dirs


def resolve_soname(name: str) -> str | None:
    """The file ``dlopen(name)`` would open, or None; nothing is loaded.

    A name with a slash is a path. Otherwise: LD_LIBRARY_PATH, the ldconfig cache, then
    the trusted system directories (the caller's RPATH/RUNPATH is not considered).
    """
    if "/" in name:
        return os.path.abspath(name) if os.path.isfile(name) else None
    candidates = ([os.path.join(d, name) for d in _ld_library_path()]
                  + _ldconfig_cache(name)
                  + [os.path.join(d, name) for d in _system_dirs()])
    return next((c for c in candidates if os.path.isfile(c)), None)


# ------------------------------------------------------------------------------------
# (d) The glob fallback, sorted like drjit-core does
# ------------------------------------------------------------------------------------

def _drjit_less(a: bytes, b: bytes) -> bool:
    """drjit-core's comparator: equal non-digit prefixes are skipped, digit runs are
    compared as numbers, anything else by strcmp()."""
    i = j = 0
    while True:
        while i < len(a) and j < len(b) and a[i] == b[j] and not chr(a[i]).isdigit():
            i += 1
            j += 1
        if i < len(a) and j < len(b) and chr(a[i]).isdigit() and chr(b[j]).isdigit():
            i_end, j_end = i, j
            while i_end < len(a) and chr(a[i_end]).isdigit():
                i_end += 1
            while j_end < len(b) and chr(b[j_end]).isdigit():
                j_end += 1
            ai, bi = int(a[i:i_end]), int(b[j:j_end])
            if ai != bi:
                return ai < bi
            i, j = i_end, j_end
        else:
            return a[i:] < b[j:]


def pick_newest(paths: list[str]) -> str | None:
    """The library Dr.Jit's glob fallback would choose: sort version-aware, take the
    last regular file (or, if all are symlinks, the last path)."""
    if not paths:
        return None

    def compare(a: str, b: str) -> int:
        fa, fb = os.fsencode(a), os.fsencode(b)
        return -1 if _drjit_less(fa, fb) else (1 if _drjit_less(fb, fa) else 0)

    ordered = sorted(paths, key=functools.cmp_to_key(compare))
    regular = [p for p in ordered if not os.path.islink(p)]
    return (regular or ordered)[-1]


def _glob_candidates() -> list[str]:
    return [p for d in GLOB_DIRS for p in glob.glob(os.path.join(d, GLOB_PATTERN))]


# ------------------------------------------------------------------------------------
# Public API
# ------------------------------------------------------------------------------------

def find_llvm() -> LLVMInfo:
    """Predict the libLLVM that Dr.Jit's LLVM backend would use in this process.

    Follows Dr.Jit's order (see the module docstring). Never loads libLLVM into this
    process; only when the version cannot be read from the file name is the library
    loaded, in a subprocess, to call ``LLVMGetVersion``.
    """
    # --- (a) Already loaded: Dr.Jit reuses it -----------------------------------------
    loaded = _loaded_llvm()
    if loaded:
        others = f"also mapped: {', '.join(loaded[1:])}" if len(loaded) > 1 else ""
        return _describe_file(loaded[0], SOURCE_LOADED, others)

    # --- (b) DRJIT_LIBLLVM_PATH: exactly that, or nothing -----------------------------
    env_value = os.environ.get(ENV_VAR, "")
    if env_value:
        resolved = resolve_soname(env_value)
        if resolved is None:
            return LLVMInfo(path=env_value, version=None, source=SOURCE_ENV,
                            detail="this file does not exist (or is not on the loader "
                                   "search path)")
        return _describe_file(resolved, SOURCE_ENV)

    # --- (c) dlopen("libLLVM.so") --------------------------------------------------------
    resolved = resolve_soname("libLLVM.so")
    if resolved is not None:
        return _describe_file(resolved, SOURCE_LOADER)

    # --- (d) Glob fallback, newest version ---------------------------------------------
    chosen = pick_newest(_glob_candidates())
    if chosen is not None:
        return _describe_file(chosen, SOURCE_GLOB)

    searched = (f"{ENV_VAR} unset, no libLLVM.so on the loader path, no "
                f"{{{','.join(GLOB_DIRS)}}}/{GLOB_PATTERN}")
    return LLVMInfo(path=None, version=None, source=SOURCE_NONE, detail=searched)


_FIX = (f"  fix:     apt-get install libllvm19   (Debian/Ubuntu; any libLLVM >= "
        f"{MIN_LLVM_MAJOR} works)\n"
        f"           or set {ENV_VAR}=/path/to/libLLVM.so.<{MIN_LLVM_MAJOR} or newer>")


def _refusal(info: LLVMInfo) -> str | None:
    """Why ``info`` is unusable (the full error message), or None if it is fine."""
    if info.path is not None and info.major is not None and info.major >= MIN_LLVM_MAJOR:
        return None
    head = f"Dr.Jit's LLVM backend (llvm_* variants) needs libLLVM >= {MIN_LLVM_MAJOR}.\n"
    found = f"  found:   {info.describe()}\n"
    if info.path is None:
        why = ("  problem: without libLLVM Dr.Jit has no LLVM backend; setting an llvm_* "
               "variant fails.\n")
    elif info.source == SOURCE_ENV and not os.path.exists(info.path):
        why = (f"  problem: Dr.Jit dlopen()s exactly {ENV_VAR} and, when that fails, "
               "disables its LLVM backend altogether.\n")
    else:
        why = (f"  problem: with an older (or unidentified) libLLVM Dr.Jit aborts the whole "
               "process (SIGABRT, no Python exception) with 'LLVM ERROR: Cannot select ... "
               "fminimum' when it compiles a kernel.\n")
    hint = ""
    if info.source == SOURCE_ENV:
        hint = (f"\n           or unset {ENV_VAR} (now {os.environ.get(ENV_VAR, '')!r}) so "
                "that Dr.Jit picks the newest system libLLVM")
    elif info.source == SOURCE_LOADED:
        hint = ("\n           (this libLLVM was loaded into the process by another library "
                "before Dr.Jit: set the variant before importing that library)")
    return head + found + why + _FIX + hint


_cached: LLVMInfo | None = None


def check_llvm() -> LLVMInfo:
    """Return :func:`find_llvm`'s answer if Dr.Jit can use it, else raise
    :class:`LLVMVersionError` saying what was found, why it is fatal and how to fix it.

    The lookup runs once per process; later calls reuse it.
    """
    global _cached
    if _cached is None:
        _cached = find_llvm()
    message = _refusal(_cached)
    if message is not None:
        raise LLVMVersionError(message)
    return _cached


def set_variant(*variants: str) -> None:
    """``mitsuba.set_variant(*variants)``, after :func:`check_llvm` if any of them is an
    ``llvm_*`` variant, so that a too-old libLLVM raises here instead of aborting later;
    ``cuda_*`` variants (all of them) without a CUDA device raise a one-line
    ``RuntimeError`` instead of Dr.Jit's ``jit_init_thread_state()`` message."""
    if any(str(v).startswith("llvm_") for v in variants):
        check_llvm()
    if variants and all(str(v).startswith("cuda_") for v in variants):
        import drjit as dr
        if not dr.has_backend(dr.JitBackend.CUDA):
            raise RuntimeError(f"variant {variants[0]} needs an NVIDIA GPU with its CUDA "
                               f"driver, and Dr.Jit found none; use an llvm_* variant "
                               f"(e.g. llvm_ad_rgb) on this machine")
    import mitsuba as mi
    mi.set_variant(*variants)


def main() -> int:
    info = find_llvm()
    message = _refusal(info)
    if message is None:
        print(f"libLLVM OK: {info.describe()}")
        return 0
    print(message, file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
