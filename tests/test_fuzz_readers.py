"""Fuzz tests of every volume reader (hypothesis): hostile files fail cleanly.

The targets, mutations and the contract each mutant must meet (a Volume or an IsoError,
no hang, allocation bounded by the input size) are in :mod:`isomitsuba.study.fuzz`;
this runs :data:`~isomitsuba.study.fuzz.EXAMPLES` derandomized examples per target (a
few seconds in all), ``scripts/fuzz_readers.py`` the same targets longer, at random.
"""

import pytest

pytest.importorskip("hypothesis")
from isomitsuba.study.fuzz import EXAMPLES, TARGETS, build_targets, fuzz  # noqa: E402
from isomitsuba.volume import read_volume  # noqa: E402


# ------------------------------------------------------------------ tests


@pytest.fixture(scope="module")
def targets(tmp_path_factory):
    return build_targets(tmp_path_factory.mktemp("fuzz-seeds"))


@pytest.mark.parametrize("name", TARGETS)
def test_fuzz_reader(targets, tmp_path, name):
    if name not in targets:
        pytest.skip(f"{name}: its optional library is not installed")
    fuzz(targets[name], tmp_path, EXAMPLES)


def test_seeds_are_valid(targets, tmp_path):
    """The unmutated seeds read back: the fuzz starts from files the readers accept."""
    assert set(targets) <= set(TARGETS)
    for target in targets.values():
        for seed in target.seeds or (target.seed,):
            workdir = tmp_path / target.name
            path = workdir / target.filename
            path.parent.mkdir(parents=True, exist_ok=True)
            read_path = (target.setup(path.parent) or path) if target.setup else path
            path.write_bytes(seed)
            v = read_volume(read_path, **target.options)
            assert v.shape_xyz == target.shape, target.name
