"""Shared fixtures of the test suite.

- ``variant``: sets ``llvm_ad_rgb`` through :func:`isomitsuba.set_variant` (which checks
  the libLLVM first) for the tests that ask for it; ``mi`` and ``dr`` are the Mitsuba
  and Dr.Jit modules with that variant set. Modules whose every test needs the variant
  say ``pytestmark = pytest.mark.usefixtures("variant")``.
- ``ISOMITSUBA_MEMORY`` is set to 8 GiB (unless set): the memory that refusals of
  volumes too large to fit compare with, the same on every machine.
- ``brain``: the BrainSmall samples, float32 (Z, Y, X); skips where the data set is
  missing (``make setup`` installs it).

Shared fields and rays are importable functions, not fixtures, because tests call them
with arguments: :func:`isomitsuba.study.fields.sample` (a function on the nodes),
:func:`~isomitsuba.study.fields.ball` (``radius - |p|`` on ``[-1, 1]^3``), Marschner-Lobb
(:func:`~isomitsuba.study.fields.ml_volume`), :func:`isomitsuba.study.rays.brain_rays`.

**Skips are not passes in CI.** A test that needs something the setup installs (a reader
library, BrainSmall, mricron-data, libLLVM >= 17, Chromium) skips where it is absent, so
that a partial development install can still run the rest; with
``ISOMITSUBA_STRICT_SKIPS=1``, which ``make test`` (the README's command and ``.ci/run``)
sets, every skip, at collection or in a test, is reported as a failure with its reason.

Tests that start subprocesses or run a whole script or render end to end carry
``@pytest.mark.slow``: ``make test-quick`` (``pytest -m "not slow"``) leaves them out,
``make test`` runs everything.
"""

import os

import pytest

import isomitsuba

# Refusals of volumes that cannot fit in memory compare with this many bytes (not the
# machine's MemAvailable), so that they do not depend on what else runs: 8 GiB
os.environ.setdefault("ISOMITSUBA_MEMORY", str(8 << 30))

VARIANT = "llvm_ad_rgb"

# Set by `make test`: a skip fails the run (see the module doc)
STRICT_SKIPS = os.environ.get("ISOMITSUBA_STRICT_SKIPS", "") not in ("", "0")


def _strict(report):
    """Turn a skip (not an expected failure) into a failure that keeps its reason."""
    if STRICT_SKIPS and report.skipped and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else report.longrepr
        report.outcome = "failed"
        report.longrepr = (f"skipped, but ISOMITSUBA_STRICT_SKIPS is set (make test): "
                           f"{reason}; the setup (scripts/bootstrap.sh) installs what "
                           f"the tests need")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    _strict((yield).get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    _strict((yield).get_result())


@pytest.fixture(scope="module")
def variant():
    """The variant of the in-process tests, set once per module."""
    isomitsuba.set_variant(VARIANT)
    return VARIANT


@pytest.fixture(scope="module")
def mi(variant):
    """The ``mitsuba`` module with :data:`VARIANT` set."""
    import mitsuba
    return mitsuba


@pytest.fixture(scope="module")
def dr(variant):
    """The ``drjit`` module (with :data:`VARIANT` set)."""
    import drjit
    return drjit


@pytest.fixture(scope="module")
def brain():
    """BrainSmall (128 x 128 x 84 nodes, 8-bit), as float32 (Z, Y, X)."""
    from isomitsuba.data import brainsmall_path
    from isomitsuba.volume import read_volume
    try:
        return read_volume(brainsmall_path()).data
    except FileNotFoundError as e:          # `make setup` installs it
        pytest.skip(str(e))
