"""Every method x normals x traversal rendered on BrainSmall and on Marschner-Lobb: what
one revision can prove about the matrix.

- every traversal that declares itself exact (all but ``march``) renders bit-identical
  images to ``dda``, for every method and normal estimator, on both data sets;
- every image is finite and non-negative and shows the surface;
- rendering is deterministic: the same scene renders bit-identical twice.

The registries drive the matrix (``METHODS``, ``NORMALS``, ``TRAVERSALS``): a method,
estimator or traversal added there is rendered and checked here without editing this
file. Bit-identity *across revisions* (a refactoring changes no pixel) is checked by
``scripts/render_matrix.py --rev REV`` and ``--compare``, with larger images.
"""

import numpy as np
import pytest

from isomitsuba.cell import METHODS
from isomitsuba.normals import NORMALS
from isomitsuba.study import scenes
from isomitsuba.study.fields import ml_to_world, ml_volume
from isomitsuba.traversal import TRAVERSALS

RES = 20
ML_N = 41

# 150 scenes rendered end to end (about 30 s of CPU): not in the quick tier
pytestmark = pytest.mark.slow


def scene_of(mi, name, **props):
    """The test scene ``name`` (``brain`` at iso 40, ``ml`` at iso 0.5) with shadows."""
    sc = scenes.scene_dict(mi, RES, shadows=True)
    if name == "brain":
        sc["iso"] = scenes.brain_shape(mi, iso=40.0, **props)
    else:
        sc["sensor"]["to_world"] = mi.ScalarTransform4f().look_at(
            origin=[1.5, -3.5, 2.0], target=[0, 0, 0], up=[0, 0, 1])
        sc["iso"] = {"type": "isosurface", "data": mi.TensorXf(ml_volume(ML_N)),
                     "iso": 0.5, "to_world": scenes.transform4f(mi, ml_to_world(ML_N)),
                     "bsdf": scenes.bsdf_dict(), **props}
    return mi.load_dict(sc)


def render(mi, name, **props):
    return np.array(mi.render(scene_of(mi, name, **props), seed=0), dtype=np.float32)


@pytest.fixture(scope="module")
def images(mi, brain):
    out = {}
    for name in ("brain", "ml"):
        for method in METHODS:
            for normals in NORMALS:
                for traversal in TRAVERSALS:
                    out[name, method, normals, traversal] = render(
                        mi, name, method=method, normals=normals, traversal=traversal)
    return out


@pytest.mark.timeout(600)
def test01_exact_traversals_are_bit_identical_to_dda(images):
    exact = [t for t, cls in TRAVERSALS.items() if cls.exact and t != "dda"]
    assert exact, "no exact traversal besides dda"
    for (name, method, normals, traversal), img in images.items():
        if traversal in exact:
            base = images[name, method, normals, "dda"]
            assert img.tobytes() == base.tobytes(), (name, method, normals, traversal,
                                                     int(np.count_nonzero(img != base)))


def test02_images_finite_and_show_the_surface(images):
    for key, img in images.items():
        assert img.shape == (RES, RES, 3), key
        assert np.all(np.isfinite(img)) and img.min() >= 0, key
        covered = np.mean(img.max(axis=2) > 0)
        assert 0.1 < covered < 0.9, (key, covered)


def test03_march_is_not_dda(images):
    """The stepping ray is a different traversal (it places hits by the segment rule),
    so its images differ from dda's somewhere: the matrix does render it."""
    differ = [key for key, img in images.items() if key[3] == "march"
              and img.tobytes() != images[key[:3] + ("dda",)].tobytes()]
    assert len(differ) >= len(METHODS) * len(NORMALS), len(differ)


def test04_deterministic(mi, images):
    for key in [("brain", "marmitt", "exact", "macrocell"), ("ml", "schwarze", "smooth",
                                                             "octree"),
                ("ml", "midpoint", "grid", "march")]:
        name, method, normals, traversal = key
        again = render(mi, name, method=method, normals=normals, traversal=traversal)
        assert again.tobytes() == images[key].tobytes(), key
