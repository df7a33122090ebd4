"""The isosurface shape reads every volume format, with the reader options as shape
parameters (raw dimensions / dtype / byte order, the channel of multi-channel files)."""

import numpy as np
import pytest

from isomitsuba.study.fields import ball


def hit_t(mi, shape):
    ray = mi.Ray3f(mi.Point3f(5.5, 5.5, -20), mi.Vector3f(0, 0, 1))
    return float(np.array(shape.isosurface.ray_intersect_preliminary(ray).t)[0])


def test01_raw_with_explicit_options(mi, tmp_path):
    v = ball(12)
    path = tmp_path / "ball.bin.raw"          # the name does not give the layout
    v.astype(">f4").tofile(path)
    shape = mi.load_dict({"type": "isosurface", "filename": str(path), "iso": 0.0,
                          "dims": "12,12,12", "dtype": "float32",
                          "byteorder": ">"})
    ref = mi.load_dict({"type": "isosurface", "data": mi.TensorXf(v), "iso": 0.0})
    assert hit_t(mi, shape) == pytest.approx(hit_t(mi, ref), abs=1e-6)
    # "XxYxZ" works too; without the options the reader says what it needs
    mi.load_dict({"type": "isosurface", "filename": str(path), "iso": 0.0,
                  "dims": "12x12x12", "dtype": "float32", "byteorder": ">"})
    with pytest.raises(RuntimeError, match=r"dims must be integers X,Y,Z"):
        mi.load_dict({"type": "isosurface", "filename": str(path), "dims": "12,12"})
    with pytest.raises(RuntimeError, match=r"ball\.bin\.raw"):
        mi.load_dict({"type": "isosurface", "filename": str(path)})


def test02_named_raw_and_nrrd_channel(mi, tmp_path):
    nrrd = pytest.importorskip("nrrd")
    v = ball(12)
    named = tmp_path / "ball_12x12x12_float32.raw"
    v.tofile(named)
    t_named = hit_t(mi, mi.load_dict({"type": "isosurface", "filename": str(named),
                                      "iso": 0.0}))
    # Two channels (the second is the ball): the slowest axis of the C-order array
    two = np.stack([np.zeros_like(v), v])                 # (C, Z, Y, X)
    path = tmp_path / "two.nrrd"
    # NRRD header fields list the axes fastest first: X, Y, Z, then the channel
    nrrd.write(str(path), two, {"kinds": ["domain", "domain", "domain", "vector"]},
               index_order="C")
    shape = mi.load_dict({"type": "isosurface", "filename": str(path), "iso": 0.0,
                          "channel": 1})
    # The channel's samples (the geometry is the NRRD's own: docs/volumes.md)
    assert np.array_equal(shape.isosurface.volume.data, v)
    assert np.isfinite(t_named) and np.isfinite(hit_t(mi, shape))
    with pytest.raises(RuntimeError, match=r"channel"):
        mi.load_dict({"type": "isosurface", "filename": str(path), "iso": 0.0})
