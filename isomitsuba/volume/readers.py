"""The reader registry: file extension -> reader function.

A reader takes a path and returns a :class:`Volume`. Adding a format is one function
in its own module plus one line in :data:`READERS`.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path
from typing import Callable

from .den import read_den
from .npy import read_npy
from .vol import read_vol
from .volume import Volume
from ..errors import VolumeFormatError

READERS: dict[str, Callable[[str | os.PathLike], Volume]] = {
    ".den": read_den,  # VolPack, uint8
    ".vol": read_vol,  # Mitsuba 3 gridvolume, float32
    ".npy": read_npy,  # NumPy, any numeric dtype
}


def read_volume(path: str | os.PathLike, *, spacing=None, origin=None) -> Volume:
    """Read a volume file, choosing the reader by extension (case-insensitive).

    ``spacing`` and ``origin`` (X, Y, Z), when given, replace the file's own
    (a new :class:`Volume` is returned; the other value is kept from the file).
    Raises :class:`VolumeFormatError` for an unknown extension and
    :class:`FileNotFoundError` (naming the path) for a missing file.
    """
    ext = Path(path).suffix.lower()
    reader = READERS.get(ext)
    if reader is None:
        raise VolumeFormatError(
            f"{path}: unknown volume file extension {repr(ext) if ext else '(none)'}; "
            f"supported: {', '.join(sorted(READERS))}")
    if not Path(path).exists():
        raise FileNotFoundError(errno.ENOENT, "volume file not found", str(path))
    volume = reader(path)
    if spacing is None and origin is None:
        return volume
    return Volume(volume.data,
                  spacing=volume.spacing if spacing is None else spacing,
                  origin=volume.origin if origin is None else origin)
