"""The ``isosurface`` shape's reader parameters: from scene properties to a Volume.

The shape (``mi.Properties`` from XML, or a dict), ``isomitsuba info`` and
:func:`isomitsuba.autoscene.volume_scene` read a volume from the same parameters,
spelled alike everywhere (XML, Python, and ``--NAME`` on the command line):

- ``filename`` (a file, a DICOM folder, a data-set name, or ``FILE:PART`` for one array
  of an ``.npz`` or one dataset of an HDF5 file; found by
  :func:`isomitsuba.data.resolve_data_file`) or ``data`` (a (Z, Y, X) tensor);
- ``spacing``: one number or ``X,Y,Z`` (a vector, a list or a string ``"1,1,2"``);
  ``origin``: ``X,Y,Z``, the position of node (0, 0, 0); both replace the file's;
- ``dims`` (``"X,Y,Z"`` or ``"XxYxZ"``), ``dtype``, ``byteorder``: raw files;
- ``channel``: multi-channel files;
- ``nan``: the value of NaN / +-inf samples, a number or ``min`` (the smallest finite
  sample); default: refused; any format;
- ``cap``: close surfaces at the grid boundary (:meth:`Volume.capped`), files and
  ``data`` alike.

Importing this module needs no Mitsuba variant.
"""

from __future__ import annotations

import re
import weakref
from pathlib import Path

import numpy as np

from ..data import resolve_data_file
from ..errors import ParameterError
from .readers import read_volume
from .volume import Volume

# Options of the file readers (docs/volumes.md), passed on where the format takes them
READER_PARAMETERS = ("dims", "dtype", "byteorder", "channel", "origin", "nan", "cap")


def get(props, name, default=None):
    """Read one property from a ``mi.Properties`` or a plain dict."""
    if isinstance(props, dict):
        return props.get(name, default)
    return props[name] if name in props else default


def _numbers(name: str, value, count: int, kind=float) -> tuple:
    """A parameter given as a number, a vector or a string such as ``"1,1,2"`` /
    ``"64x80x48"``: ``count`` finite values of type ``kind`` (a single float is
    repeated)."""
    try:
        text = value if isinstance(value, str) else ",".join(
            repr(float(v)) for v in np.array(value, dtype=np.float64).reshape(-1))
        separators = r"[,x\s]+" if kind is int else r"[,\s]+"    # "64x80x48": dims
        values = [float(v) for v in re.split(separators, text.strip()) if v]
    except (TypeError, ValueError):
        values = []
    if kind is float and len(values) == 1 and name == "spacing":
        values *= count
    if not (len(values) == count and np.all(np.isfinite(values))
            and (kind is float or all(v == int(v) for v in values))):
        what = ("integers X,Y,Z" if kind is int and count == 3 else "an integer" if kind
                is int else "a number or three numbers X,Y,Z" if name == "spacing" else
                "three numbers X,Y,Z" if count == 3 else
                "a number or min" if name == "nan" else "a number")
        raise ParameterError(f'isosurface: {name} must be {what}, got "{value}"')
    return tuple(kind(v) for v in values)


def _resolve(name: str) -> str:
    """The file's path, found like a scene's files; a ``FILE:PART`` suffix kept."""
    if ":" in name and not Path(name).exists():
        base, _, part = name.partition(":")
        return f"{resolve_data_file(base)}:{part}"
    return resolve_data_file(name)


def load_volume(props) -> Volume:
    """The :class:`Volume` an ``isosurface`` description (``mi.Properties`` or a dict)
    names: ``filename`` read with the reader parameters, or ``data``, with ``spacing``."""
    filename, data = get(props, "filename"), get(props, "data")
    if (filename is None) == (data is None):
        raise ParameterError('isosurface: give exactly one of "filename" and "data"')
    spacing, origin = get(props, "spacing"), get(props, "origin")
    if spacing is not None:
        spacing = _numbers("spacing", spacing, 3)
    if origin is not None:
        origin = _numbers("origin", origin, 3)
    nan = get(props, "nan")
    if nan is not None and not (isinstance(nan, str) and nan.strip() == "min"):
        nan = _numbers("nan", nan, 1)[0]
    elif nan is not None:
        nan = "min"
    if filename is not None:
        dims = get(props, "dims")
        channel = get(props, "channel")
        path = _resolve(str(filename))
        options = dict(
            spacing=spacing, origin=origin, nan=nan,
            dims=None if dims is None else _numbers("dims", dims, 3, int),
            dtype=get(props, "dtype"), byteorder=get(props, "byteorder"),
            channel=None if channel is None else _numbers("channel", channel, 1, int)[0],
            level=get(props, "level"), memory=get(props, "memory"))   # Zarr (info --level)
        volume = _read_shared(path, options)
    else:
        volume = _data_shared(data, dict(spacing=1.0 if spacing is None else spacing,
                                         origin=origin, nan=nan))
    return volume.capped() if _flag("cap", get(props, "cap", False)) else volume


# Volumes read by load_volume, while any shape holds them: several iso-surfaces of one
# file (same reader options, file unchanged) share one Volume, hence one grid store
# (IsoSurface._build_grid keeps its grid store per Volume)
_SHARED = weakref.WeakValueDictionary()


def _read_shared(path, options: dict) -> Volume:
    """``read_volume(path, **options)``, or the Volume already read for the same path,
    options, size and modification time while it is alive."""
    import os
    try:
        st = os.stat(path)
        key = (os.path.realpath(path), st.st_size, st.st_mtime_ns, repr(sorted(
            options.items())))
    except (OSError, TypeError):
        return read_volume(path, **options)
    volume = _SHARED.get(key)
    if volume is None:
        volume = read_volume(path, **options)
        _SHARED[key] = volume
    return volume


def host_array(data) -> np.ndarray:
    """``data`` (a Dr.Jit tensor or array, a numpy array, anything array-like) as a numpy
    array, without a copy where the memory allows: a Dr.Jit tensor of the LLVM backend
    is host memory, and ``.numpy()`` gives a zero-copy view of it (CUDA tensors are
    copied to the host: the min-max bricks are built on the CPU).

    The view is taken through a second reference to the tensor's Dr.Jit variable, which
    the view keeps alive: a later in-place write to the caller's tensor (``t[...] = x``,
    ``dr.scatter``) then copies the variable first (Dr.Jit's copy on write) and leaves
    these samples, and the shape built from them, as they were."""
    if not (type(data).__module__.startswith("drjit") and hasattr(data, "numpy")):
        return np.asarray(data)
    import drjit as dr
    array = getattr(data, "array", None)
    if array is None or dr.backend_v(array) != dr.JitBackend.LLVM:
        return data.numpy()
    held = type(array)(array)              # the same variable, one more reference
    return held.numpy().reshape(tuple(data.shape))


# Volumes made from ``data`` by load_volume, while any shape holds them: several
# iso-surfaces of one tensor (same options) share one Volume, hence one grid store. Only
# Volumes whose samples are the tensor's memory (no conversion) are shared: they keep the
# tensor alive, so its Dr.Jit variable index (or id) cannot name another one meanwhile.
_SHARED_DATA = weakref.WeakValueDictionary()


def _data_shared(data, options: dict) -> Volume:
    """``Volume(data, **options)`` (no copy where :func:`host_array` gives a view in a
    stored type), or the Volume already made from the same tensor and options."""
    host = host_array(data)
    array = getattr(data, "array", None)
    ident = (type(data).__name__, getattr(array, "index", None), id(data)
             if array is None else None, host.shape, repr(sorted(options.items())))
    volume = _SHARED_DATA.get(ident)
    if volume is not None and np.may_share_memory(volume.data, host):
        return volume
    volume = Volume(host, **options)
    if host.size and np.may_share_memory(volume.data, host):
        _SHARED_DATA[ident] = volume
    return volume


def _flag(name: str, value) -> bool:
    """A boolean parameter (``true`` / ``false`` also as strings)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in ("true", "false"):
        return value.strip().lower() == "true"
    raise ParameterError(f'isosurface: {name} must be true or false, got "{value}"')


