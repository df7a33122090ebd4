"""The reader registry: which reader reads a path, and with which options.

A format is a :class:`Format` in :data:`FORMATS`: its reader, its file extensions, a
content test for files whose extension is missing or unknown, and the options its
reader accepts. Adding one is a module with a reader function plus one entry here.

How :func:`read_volume` chooses:

1. a folder is a Zarr / OME-Zarr store if it holds Zarr metadata, else a DICOM series;
2. a known extension (case-insensitive; the longest wins: ``.nii.gz`` before ``.gz``)
   picks its format;
3. otherwise the first bytes decide (magic numbers: ``\\x93NUMPY``, ``NRRD``, ``VOL``,
   NIfTI's ``sizeof_hdr`` 348/540 with its magic, ``DICM`` at byte 128, a ``.den``
   header whose ``map_length`` matches the file size), or explicit raw options
   (``dims`` and ``dtype``) make it a raw file.

Readers of NRRD, NIfTI and DICOM need optional libraries (extras ``nrrd``, ``nifti``,
``dicom``); they are imported only when such a file is read, and a missing one raises
:class:`MissingReaderError` saying which extra to install.
"""

from __future__ import annotations

import errno
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from ..errors import VolumeFormatError
from ._common import MissingReaderError
from .den import HEADER_SIZE as DEN_HEADER_SIZE, read_den
from .dicom import read_dicom, sniff as sniff_dicom
from .hdf5 import MAGIC as HDF5_MAGIC, read_hdf5
from .metaimage import read_metaimage, sniff as sniff_metaimage
from .nibabel_formats import EXTENSIONS as NIBABEL_EXTENSIONS, read_nibabel
from .npz import read_npz
from .tiff import MAGICS as TIFF_MAGICS, read_tiff
from .nifti import read_nifti, sniff as sniff_nifti
from .npy import MAGIC as NPY_MAGIC, read_npy
from .omezarr import is_store as is_zarr_store, read_zarr
from .nrrd import MAGIC as NRRD_MAGIC, read_nrrd
from .raw import read_raw
from .vol import MAGIC as VOL_MAGIC, VERSION as VOL_VERSION, read_vol
from .volume import Volume

__all__ = ["FORMATS", "READERS", "OPTIONS", "Format", "MissingReaderError",
           "read_volume", "format_of"]

# Bytes read to recognise a file by its content.
SNIFF_BYTES = 1024


def _sniff_den(head: bytes, size: int) -> bool:
    """A .den header: magic 1 in either byte order, map_length == data size."""
    if len(head) < DEN_HEADER_SIZE:
        return False
    for order in "<>":
        if struct.unpack(order + "h", head[:2])[0] == 1:
            return struct.unpack_from(order + "i", head, 58)[0] == size - DEN_HEADER_SIZE
    return False


@dataclass(frozen=True)
class Format:
    """One volume file format, as the registry knows it."""

    name: str                                  # in messages: "NRRD"
    reader: Callable[..., Volume]              # reader(path, **options) -> Volume
    extensions: tuple[str, ...]                # lower case, with the dot
    sniff: Callable[[bytes, int], bool] | None  # (first bytes, file size) -> is it?
    options: tuple[str, ...] = ()              # keyword options the reader takes
    extra: str | None = None                   # pip extra with its library
    members: bool = False                      # FILE:MEMBER names a part (reader's member=)


FORMATS: tuple[Format, ...] = (
    Format("NumPy .npy", read_npy, (".npy",), lambda h, n: h.startswith(NPY_MAGIC)),
    Format("NRRD", read_nrrd, (".nrrd", ".nhdr"), lambda h, n: h.startswith(NRRD_MAGIC),
           options=("channel",), extra="nrrd"),
    Format("NIfTI", read_nifti, (".nii", ".nii.gz"), lambda h, n: sniff_nifti(h),
           options=("channel",), extra="nifti"),
    Format("Mitsuba .vol", read_vol, (".vol",),
           lambda h, n: h[:3] == VOL_MAGIC and h[3:4] == bytes([VOL_VERSION])),
    Format("DICOM", read_dicom, (".dcm", ".dicom", ".ima"), lambda h, n: sniff_dicom(h),
           extra="dicom"),
    Format("VolPack .den", read_den, (".den",), _sniff_den),
    Format("raw", read_raw, (".raw",), None, options=("dims", "dtype", "byteorder")),
    Format("NumPy .npz", read_npz, (".npz",), None, members=True),
    Format("HDF5", read_hdf5, (".h5", ".hdf5", ".hdf", ".he5"),
           lambda h, n: h.startswith(HDF5_MAGIC), extra="hdf5", members=True),
    Format("TIFF", read_tiff, (".tif", ".tiff"), lambda h, n: h[:4] in TIFF_MAGICS,
           options=("channel",), extra="tiff"),
    Format("MetaImage", read_metaimage, (".mha", ".mhd"), lambda h, n: sniff_metaimage(h),
           options=("channel",)),
    Format("nibabel (MGH, MINC, Analyze, PAR/REC)", read_nibabel, NIBABEL_EXTENSIONS,
           None, options=("channel",), extra="nifti"),
    # Stores are folders: recognised by their metadata files (omezarr.is_store)
    Format("Zarr", read_zarr, (".zarr",), None, options=("level", "memory"), extra="dask"),
)
_BY_NAME = {f.name: f for f in FORMATS}
DICOM = _BY_NAME["DICOM"]
ZARR = _BY_NAME["Zarr"]
RAW = _BY_NAME["raw"]

#: Extension -> reader, for every extension some format claims.
READERS: dict[str, Callable[..., Volume]] = {
    ext: f.reader for f in FORMATS for ext in f.extensions}
#: Every option :func:`read_volume` knows. ``spacing``, ``origin``, ``nan`` apply to all
#: formats (every reader takes ``nan``: the value of NaN / inf samples).
OPTIONS = ("spacing", "origin", "nan") + tuple(sorted({o for f in FORMATS for o in f.options}))


def _by_extension(path: Path) -> Format | None:
    """The format whose extension ends the file name (longest match)."""
    name = path.name.lower()
    matches = [(len(ext), f) for f in FORMATS for ext in f.extensions if name.endswith(ext)]
    return max(matches, key=lambda m: m[0])[1] if matches else None


def _by_content(path: Path) -> Format | None:
    """The format the file's first bytes announce, if any."""
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(SNIFF_BYTES)
    for fmt in FORMATS:
        if fmt.sniff is not None and fmt.sniff(head, size):
            return fmt
    return None


def format_of(path: str | os.PathLike, options=()) -> Format:
    """The format :func:`read_volume` would use for ``path`` (see module docstring).

    Raises FileNotFoundError for a missing path, :class:`VolumeFormatError` when
    neither the extension nor the content tells.
    """
    path, _ = split_member(path)
    if path.is_dir():
        return ZARR if is_zarr_store(path) else DICOM
    fmt = _by_extension(path)
    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, "volume file not found", str(path))
    if fmt is not None:
        return fmt
    fmt = _by_content(path) if path.is_file() else None
    if fmt is None and {"dims", "dtype"} <= set(options):
        return RAW
    if fmt is None:
        ext = path.suffix.lower()
        raise VolumeFormatError(
            f"{path}: unknown volume file extension {repr(ext) if ext else '(none)'} and "
            f"unrecognised content; supported: {', '.join(sorted(READERS))}, a DICOM "
            f"folder, or a raw file with the options dims and dtype given")
    return fmt


def read_volume(path: str | os.PathLike, **options) -> Volume:
    """Read a volume file (or DICOM folder), choosing the reader as the module says.

    Options (None means "not given"):

    - ``spacing``, ``origin`` (X, Y, Z), any format: replace the file's own (the grid
      axes keep their directions; see :meth:`Volume.with_geometry`);
    - ``nan``, any format: the value NaN and +-inf samples get (``Volume.nan``; their
      count is ``Volume.nonfinite``), instead of refusing them;
    - ``dims``, ``dtype``, ``byteorder``: raw files (see :mod:`.raw`);
    - ``channel``: NRRD and NIfTI files with a channel axis;
    - ``level``, ``memory``: Zarr / OME-Zarr stores (pyramid level, or a budget in bytes
      for the finest level that fits; see :mod:`.omezarr`).

    An option the chosen format does not take, or an unknown one, is refused with
    :class:`VolumeFormatError`; a missing file raises :class:`FileNotFoundError`
    naming the path; a missing optional library :class:`MissingReaderError`.
    """
    options = {k: v for k, v in options.items() if v is not None}
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        raise VolumeFormatError(
            f"{path}: unknown read_volume option(s) {', '.join(unknown)}; valid: "
            f"{', '.join(OPTIONS)}")
    fmt = format_of(path, options)
    path, member = split_member(path)
    if member is not None:
        if not fmt.members:
            raise VolumeFormatError(
                f"{path}: {fmt.name} files have no parts to name (':{member}'); FILE:PART "
                f"works for {', '.join(f.name for f in FORMATS if f.members)}")
        options["member"] = member
    spacing, origin = options.pop("spacing", None), options.pop("origin", None)
    nan = options.pop("nan", None)
    refused = sorted(set(options) - set(fmt.options) - {"member"})
    if refused:
        users = {o: [f.name for f in FORMATS if o in f.options] for o in refused}
        raise VolumeFormatError(
            f"{path}: option(s) {', '.join(refused)} do not apply to {fmt.name} files ("
            + "; ".join(f"{o}: {', '.join(u)} only" for o, u in users.items()) + ")")
    try:
        volume = fmt.reader(path, nan=nan, **options)
    except MissingReaderError:
        raise
    except VolumeFormatError as e:
        hint = _content_hint(path, fmt)
        if hint is None:
            raise
        raise VolumeFormatError(f"{e} ({hint})") from e
    return volume.with_geometry(spacing=spacing, origin=origin)


def split_member(path) -> tuple[Path, str | None]:
    """``(file, part)`` of ``FILE:PART`` (``scan.h5:/group/data``, ``arrays.npz:ct``)
    when ``FILE`` exists and the whole does not; else ``(path, None)``."""
    path = Path(path)
    text = str(path)
    if not path.exists() and ":" in text:
        base, member = text.split(":", 1)
        if member and Path(base).is_file():
            return Path(base), member
    return path, None


def _content_hint(path, fmt: Format) -> str | None:
    """When a reader chosen by extension refuses a file whose content announces
    another format, say so."""
    try:
        other = _by_content(Path(path)) if Path(path).is_file() else None
    except OSError:
        return None
    if other is None or other is fmt:
        return None
    return f"its content looks like a {other.name} file: rename it"
