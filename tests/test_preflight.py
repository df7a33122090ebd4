"""Tests of isomitsuba/preflight.py, the libLLVM check that runs before Dr.Jit.

Every check that depends on the environment (DRJIT_LIBLLVM_PATH, what is loaded in the
process) runs in a fresh interpreter with a controlled environment. The module is loaded
from its file, not through the ``isomitsuba`` package, so that the package ``__init__``
(which imports Mitsuba) cannot load libLLVM before the check does.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

PREFLIGHT = Path(__file__).resolve().parents[1] / "isomitsuba" / "preflight.py"
LLVM15 = "/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1"

needs_llvm15 = pytest.mark.skipif(not os.path.exists(LLVM15), reason=f"{LLVM15} not installed")

# Prepended to every subprocess: load preflight.py from its file as `preflight`
_LOADER = f"""
import importlib.util, json, os, sys
_spec = importlib.util.spec_from_file_location("preflight", {str(PREFLIGHT)!r})
preflight = importlib.util.module_from_spec(_spec)
sys.modules["preflight"] = preflight
_spec.loader.exec_module(preflight)
"""


def load_preflight():
    """preflight.py as a fresh module object in this process (it imports no drjit)."""
    spec = importlib.util.spec_from_file_location("preflight_under_test", PREFLIGHT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses looks its module up there
    spec.loader.exec_module(module)
    return module


def run_py(code: str, llvm_path: str | None = None, timeout: float = 300):
    """Run ``code`` (after the loader) in a fresh interpreter. ``llvm_path`` sets
    DRJIT_LIBLLVM_PATH; None removes it."""
    env = dict(os.environ)
    env.pop("DRJIT_LIBLLVM_PATH", None)
    if llvm_path is not None:
        env["DRJIT_LIBLLVM_PATH"] = llvm_path
    return subprocess.run([sys.executable, "-c", _LOADER + textwrap.dedent(code)],
                          env=env, capture_output=True, text=True, timeout=timeout)


# Prints find_llvm() and the check's outcome as one JSON line
_REPORT = """
info = preflight.find_llvm()
try:
    preflight.check_llvm()
    error = None
except preflight.LLVMVersionError as exc:
    error = str(exc)
print(json.dumps({"path": info.path, "version": info.version, "source": info.source,
                  "error": error}))
"""


def report(llvm_path: str | None = None, prelude: str = "") -> dict:
    proc = run_py(prelude + _REPORT, llvm_path)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test01_version_from_name():
    pf = load_preflight()
    assert pf.version_from_name("/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1") == (15,)
    assert pf.version_from_name("libLLVM-14.0.6.so.1") == (14, 0, 6)
    assert pf.version_from_name("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1") == (19, 1)
    assert pf.version_from_name("/opt/conda/lib/libLLVM-17.so") == (17,)
    assert pf.version_from_name("libLLVM-17git.so") == (17,)
    assert pf.version_from_name("libLLVM.so") is None
    assert pf.version_from_name("libLLVM.so.1") is None  # an ABI number, not a version


def test02_glob_order_matches_drjit(tmp_path):
    # drjit-core compares digit runs numerically and otherwise strcmp()s; it then
    # takes the last regular file, symlinks only if there is nothing else
    pf = load_preflight()
    names = ["libLLVM-9.so.1", "libLLVM-10.so.1", "libLLVM-14.so.1", "libLLVM-15.so.1",
             "libLLVM.so.19.1"]
    for name in names:
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "libLLVM-20.so.1").symlink_to(tmp_path / "libLLVM-10.so.1")
    paths = [str(p) for p in tmp_path.iterdir()]
    assert pf.pick_newest(paths) == str(tmp_path / "libLLVM.so.19.1")
    assert pf.pick_newest([str(tmp_path / n) for n in names[:2]]) == \
        str(tmp_path / "libLLVM-10.so.1")
    assert pf.pick_newest([str(tmp_path / "libLLVM-20.so.1")]) == \
        str(tmp_path / "libLLVM-20.so.1")
    assert pf.pick_newest([]) is None


@pytest.mark.slow
def test03_default_environment_finds_llvm17_or_newer():
    # As the project runs: whatever DRJIT_LIBLLVM_PATH the caller has (usually none)
    r = report(os.environ.get("DRJIT_LIBLLVM_PATH"))
    assert r["error"] is None, r["error"]
    assert r["path"] and os.path.isfile(r["path"])
    assert r["version"][0] >= 17, r


@pytest.mark.slow
@needs_llvm15
def test04_llvm15_via_env_refused():
    r = report(LLVM15)
    assert r["path"] == LLVM15
    assert r["version"] == [15]
    assert r["source"] == "DRJIT_LIBLLVM_PATH"
    message = r["error"]
    assert message is not None
    for needle in (LLVM15, "LLVM 15", "DRJIT_LIBLLVM_PATH", "libllvm19", "fminimum"):
        assert needle in message, (needle, message)


@pytest.mark.slow
def test05_missing_env_path_refused(tmp_path):
    missing = str(tmp_path / "no" / "libLLVM.so.19.1")
    r = report(missing)
    assert r["path"] == missing and r["version"] is None
    assert "does not exist" in r["error"]
    assert missing in r["error"]
    assert "libllvm19" in r["error"]


@pytest.mark.slow
def test06_fake_llvm12_refused_by_name(tmp_path):
    # Not a library at all: the version must come from the name, without loading it
    fake = tmp_path / "libLLVM-12.so.1"
    fake.write_bytes(b"not an ELF file")
    r = report(str(fake))
    assert r["version"] == [12]
    assert r["source"] == "DRJIT_LIBLLVM_PATH"
    assert "LLVM 12" in r["error"] and str(fake) in r["error"]


@pytest.mark.slow
def test07_unnamed_version_probed_in_subprocess(tmp_path):
    # A file whose name tells nothing is loaded in a subprocess; one that cannot be
    # loaded is refused, with the loader's reason
    fake = tmp_path / "libLLVM.so"
    fake.write_bytes(b"not an ELF file")
    r = report(str(fake))
    assert r["version"] is None
    assert "cannot be loaded" in r["error"]


@pytest.mark.slow
def test08_probe_version():
    pf = load_preflight()
    r = report()
    version, detail = pf.probe_version(r["path"])
    assert version is not None and version[0] == r["version"][0], (version, detail)
    if os.path.exists(LLVM15):
        version, detail = pf.probe_version(LLVM15)
        assert version is None and "older than LLVM 16" in detail


@pytest.mark.slow
def test09_check_does_not_load_llvm_or_drjit():
    proc = run_py("""
        preflight.check_llvm()
        maps = open("/proc/self/maps").read()
        print(json.dumps({"llvm_mapped": "libLLVM" in maps,
                          "imported": [m for m in ("drjit", "mitsuba") if m in sys.modules]}))
    """, os.environ.get("DRJIT_LIBLLVM_PATH"))
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r == {"llvm_mapped": False, "imported": []}


@pytest.mark.slow
@needs_llvm15
def test10_loaded_in_process_wins():
    # Dr.Jit reuses a libLLVM that is already loaded, whatever DRJIT_LIBLLVM_PATH says
    good = report()["path"]
    r = report(good, prelude=f"import ctypes; ctypes.CDLL({LLVM15!r})\n")
    assert r["source"] == "loaded in process"
    assert r["version"] == [15]
    assert "loaded into the process by another library" in r["error"]


def test11_check_is_cached():
    pf = load_preflight()
    calls = []
    real_find = pf.find_llvm

    def counting_find():
        calls.append(1)
        return real_find()

    pf.find_llvm = counting_find
    try:
        first = pf.check_llvm()
    except pf.LLVMVersionError:
        pytest.skip("no usable libLLVM here (test03 reports it)")
    assert pf.check_llvm() is first
    assert len(calls) == 1


@pytest.mark.slow
@needs_llvm15
def test12_set_variant_llvm15_raises_instead_of_aborting():
    proc = run_py("""
        try:
            preflight.set_variant("llvm_ad_rgb")
        finally:
            print("mitsuba imported:", "mitsuba" in sys.modules, file=sys.stderr)
    """, LLVM15)
    assert proc.returncode != -6, "SIGABRT: Dr.Jit got to the old libLLVM\n" + proc.stderr
    assert proc.returncode == 1, proc.stderr
    assert "LLVMVersionError" in proc.stderr
    assert "libllvm19" in proc.stderr
    assert "mitsuba imported: False" in proc.stderr


@pytest.mark.slow
def test13_set_variant_scalar_skips_llvm_check(tmp_path):
    # A broken DRJIT_LIBLLVM_PATH does not concern scalar variants
    proc = run_py("""
        preflight.set_variant("scalar_rgb")
        import mitsuba as mi
        print(mi.variant())
    """, str(tmp_path / "missing.so"))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "scalar_rgb"
