"""NumPy ``.npz`` archives: one array of the archive, ``file.npz:name``.

Without ``:name`` the archive must hold exactly one array (else the error lists them).
Each member is a ``.npy`` file: its header is checked as :mod:`.npy` checks one
(numeric dtype, at most ``MAX_SAMPLES`` samples, size-1 axes beyond three dropped), and
the member's stored size must be able to hold what the header claims (byte for byte,
or deflate's bound of 1032:1 for compressed members) before its data are decompressed.
Tensor order (Z, Y, X); no geometry (``spacing`` / ``origin`` options, else 1 and 0).
Pickles are never loaded.
"""

from __future__ import annotations

import os
import zipfile

import numpy as np

from ..errors import VolumeFormatError
from ._common import DEFLATE_RATIO, check_claim, library_error, make_volume
from .npy import _MAX_HEADER, _read_header, check_header
from .volume import Volume


def read_npz(path: str | os.PathLike, *, member: str | None = None, nan=None) -> Volume:
    """Read array ``member`` (the only one when None) of an ``.npz`` archive."""
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError, ValueError, NotImplementedError) as e:
        # NotImplementedError: a zip version (or feature) zipfile does not read
        raise library_error(path, ".npz archive", e) from e
    with archive:
        names = {n[:-4] if n.endswith(".npy") else n: n for n in archive.namelist()}
        if member is None:
            if len(names) != 1:
                raise VolumeFormatError(
                    f"{path}: .npz archive holds {len(names)} arrays "
                    f"({', '.join(sorted(names)) or 'none'}): name one as FILE.npz:NAME")
            member = next(iter(names))
        if member not in names:
            raise VolumeFormatError(
                f"{path}: no array {member!r} in the .npz archive; it holds: "
                f"{', '.join(sorted(names)) or 'none'}")
        where = f"{path}:{member}"
        info = archive.getinfo(names[member])
        try:
            with archive.open(info) as f:
                shape, dtype, offset = _read_header(where, f)
                spatial = check_header(where, shape, dtype)
                # numpy allocates the whole array before reading: the member must be
                # able to hold it (stored: byte for byte; deflated: deflate's bound)
                check_claim(where, claimed=int(np.prod(shape, dtype=object))
                            * dtype.itemsize, stored=info.compress_size,
                            ratio=1 if info.compress_type == zipfile.ZIP_STORED
                            else DEFLATE_RATIO, what=f".npz member of shape {shape} {dtype}")
                f.seek(0)
                data = np.lib.format.read_array(f, allow_pickle=False,
                                                max_header_size=_MAX_HEADER)
        except VolumeFormatError:
            raise
        except Exception as e:  # noqa: BLE001 -- zipfile / zlib on hostile bytes
            raise library_error(where, ".npz member", e) from e
    if data.size != int(np.prod(spatial, dtype=object)):
        raise VolumeFormatError(f"{where}: expected {spatial} samples, read {data.shape}")
    return make_volume(where, data.reshape(spatial), nan=nan)
