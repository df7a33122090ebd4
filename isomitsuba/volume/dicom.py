"""DICOM series: single-frame image slices, read with pydicom.

What is read: given a folder, every file in it **and its sub-folders** (a nested export
tree) that is a DICOM Part-10 file (``DICM`` at byte 128) holding pixel data; others
(``DICOMDIR``, notes, ...) are skipped. The files are grouped by
``SeriesInstanceUID``: one series is read; a folder holding several is refused with
each series listed (UID, description, one of its files). Given a single file, the
files of its folder with the same ``SeriesInstanceUID`` are read and **files of other
series are ignored**, compressed ones included (their data sets are parsed for the
UID, their pixel data never decoded). The chosen series must use an uncompressed
transfer syntax (implicit or explicit VR little endian, explicit VR big endian);
compressed ones are refused with a message, as are a deflated data set in any file
(it is not inflated to read its UID), multi-frame files and colour
(``SamplesPerPixel > 1``) images. A Siemens MOSAIC image (the slices of one volume
tiled in one image) is a volume of its own, un-tiled by :mod:`.mosaic` (nibabel).

Slice order and geometry (all in DICOM patient coordinates, LPS millimetres, then
converted to **RAS+**, the frame shared with the NIfTI and NRRD readers):

- ``ImageOrientationPatient`` gives the row direction ``r`` (the direction in which
  the column index, grid X, grows) and the column direction ``c`` (grid Y); slices are
  sorted by ``ImagePositionPatient`` projected on the normal ``r x c``, never by file
  name or ``InstanceNumber``.
- ``PixelSpacing`` is (row spacing, column spacing) = (step along Y, step along X).
- The step between slices (grid Z) is ``(last position - first position) / (n - 1)``:
  with a gantry tilt it is oblique to the normal, and the affine is sheared to match.
  Slices must be evenly spaced along one line (tolerance: 1 % of the step);
  a missing slice, a duplicate position or a scattered series is refused.
- Grid -> LPS affine: columns ``r * dx``, ``c * dy``, ``step``, translation = first
  position; RAS+ = LPS with x and y negated (``Volume.to_object``).
- Every slice must share size, orientation and pixel spacing; samples are
  ``stored * RescaleSlope + RescaleIntercept`` (per slice; default 1 and 0).
"""

from __future__ import annotations

import io
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from ._common import check_samples, make_volume, require
from .mosaic import mosaic_slices, read_mosaic
from .volume import Volume

PREAMBLE = 128
MAGIC = b"DICM"
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
# Relative tolerance on orientation, pixel spacing and slice spacing consistency.
TOLERANCE = 1e-2
_DEFLATED = ("1.2.840.10008.1.2.1.99",)
# Files looked at in a folder tree at most (a DICOM export of a whole archive is not
# a volume); more is refused with the count
MAX_FILES = 100_000
_UNCOMPRESSED = {"1.2.840.10008.1.2": "Implicit VR Little Endian",
                 "1.2.840.10008.1.2.1": "Explicit VR Little Endian",
                 "1.2.840.10008.1.2.2": "Explicit VR Big Endian"}


def sniff(head: bytes) -> bool:
    """Whether ``head`` (the first bytes of a file) starts a DICOM Part-10 file."""
    return head[PREAMBLE:PREAMBLE + 4] == MAGIC


@dataclass
class _Slice:
    """What the series reader needs from one file."""

    path: Path
    dataset: object
    series: str
    rows: int
    columns: int
    orientation: np.ndarray  # (2, 3): row direction r, column direction c
    position: np.ndarray     # (3,)
    pixel_spacing: np.ndarray  # (row spacing dy, column spacing dx)
    slope: float
    intercept: float


def _floats(path, ds, keyword: str, n: int) -> np.ndarray:
    """A multi-valued numeric attribute as n finite floats."""
    value = ds.get(keyword)
    if value is None:
        raise VolumeFormatError(
            f"{path}: DICOM slice lacks {keyword}: cannot place it in the series")
    values = (list(value) if hasattr(value, "__iter__") and not isinstance(value, (str, bytes))
              else [value])
    try:
        arr = np.array([float(v) for v in values], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise VolumeFormatError(f"{path}: DICOM {keyword} is not numeric: {value!r}") from e
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise VolumeFormatError(
            f"{path}: DICOM {keyword} must be {n} finite numbers, found {value!r}")
    return arr


@dataclass
class _File:
    """A parsed DICOM image file, before the checks of its series."""

    path: Path
    dataset: object
    syntax: str
    series: str
    description: str


def _syntax_error(pydicom, path, syntax: str) -> VolumeFormatError:
    try:
        name = pydicom.uid.UID(syntax).name
    except Exception:  # noqa: BLE001 (a malformed UID: just echo it)
        name = "unknown"
    return VolumeFormatError(
        f"{path}: DICOM transfer syntax {syntax} ({name}) is not supported: "
        f"expected an uncompressed one ({', '.join(_UNCOMPRESSED.values())}); "
        f"decompress the series first (e.g. gdcmconv --raw, dcmdjpeg)")


def _parse(pydicom, path: Path) -> _File | None:
    """Parse one file's data set (from memory: a lying element length cannot allocate
    more than the file); None if it is not a DICOM image. Compressed pixel data stay
    encapsulated bytes (nothing is decoded), so files of other series may be
    compressed; a deflated data set is refused before anything is inflated."""
    with open(path, "rb") as f:
        if not sniff(f.read(PREAMBLE + len(MAGIC))):
            return None
    blob = path.read_bytes()
    from pydicom import filereader
    try:
        # ---------------- File meta first: a deflated data set is not inflated
        buf = io.BytesIO(blob)
        filereader.read_preamble(buf, False)
        meta = filereader._read_file_meta_info(buf)
        syntax = str(meta.get("TransferSyntaxUID", ""))
        if not syntax:
            raise VolumeFormatError(
                f"{path}: DICOM file meta lacks TransferSyntaxUID (0002,0010): cannot "
                f"tell how the data set is encoded")
        if syntax in _DEFLATED:
            raise _syntax_error(pydicom, path, syntax)
        ds = pydicom.dcmread(io.BytesIO(blob))
        if "PixelData" not in ds:
            return None
        return _File(path, ds, syntax, str(ds.get("SeriesInstanceUID", "")),
                     str(ds.get("SeriesDescription", "")))
    except VolumeFormatError:
        raise
    except Exception as e:  # noqa: BLE001 -- pydicom on hostile bytes: anything
        raise VolumeFormatError(f"{path}: unreadable DICOM file: "
                                f"{type(e).__name__}: {e}") from e


def _read_slice(pydicom, file: _File) -> _Slice:
    """Check one image of the chosen series; what it contributes to the volume."""
    path, ds, syntax = file.path, file.dataset, file.syntax
    if syntax not in _UNCOMPRESSED:
        raise _syntax_error(pydicom, path, syntax)
    try:
        info = dict(
            rows=int(ds.Rows), columns=int(ds.Columns),
            samples=int(ds.get("SamplesPerPixel", 1)),
            frames=int(ds.get("NumberOfFrames", 1) or 1),
            bits=int(ds.BitsAllocated),
            pixel_bytes=len(ds.PixelData),
            slope=float(ds.get("RescaleSlope", 1.0)),
            intercept=float(ds.get("RescaleIntercept", 0.0)))
        orientation = _floats(path, ds, "ImageOrientationPatient", 6).reshape(2, 3)
        position = _floats(path, ds, "ImagePositionPatient", 3)
        pixel_spacing = _floats(path, ds, "PixelSpacing", 2)
    except VolumeFormatError:
        raise
    except Exception as e:  # noqa: BLE001 -- pydicom on hostile bytes: anything
        raise VolumeFormatError(f"{path}: unreadable DICOM file: "
                                f"{type(e).__name__}: {e}") from e

    # ---------------- One slice: checks that need no other file
    if info["samples"] != 1:
        raise VolumeDataError(
            f"{path}: DICOM image has {info['samples']} samples per pixel (colour); "
            f"isomitsuba needs a scalar (grey-level) series")
    if info["frames"] != 1:
        raise VolumeFormatError(
            f"{path}: multi-frame DICOM file ({info['frames']} frames) is not supported: "
            f"expected a series of single-frame slices")
    if info["bits"] not in (8, 16, 32):
        raise VolumeFormatError(
            f"{path}: DICOM BitsAllocated {info['bits']} is not supported: expected 8, "
            f"16 or 32")
    check_samples(path, (info["columns"], info["rows"], 1), "DICOM slice")
    expected = info["rows"] * info["columns"] * info["bits"] // 8
    found = info["pixel_bytes"]
    if found < expected:
        raise VolumeFormatError(
            f"{path}: truncated DICOM pixel data: expected {expected} bytes for "
            f"{info['columns']} x {info['rows']} {info['bits']}-bit pixels, found {found}")
    if not (np.isfinite(info["slope"]) and np.isfinite(info["intercept"])):
        raise VolumeFormatError(
            f"{path}: DICOM RescaleSlope / RescaleIntercept must be finite, found "
            f"{info['slope']} / {info['intercept']}")
    r, c = orientation
    if not (abs(np.linalg.norm(r) - 1) < TOLERANCE and abs(np.linalg.norm(c) - 1)
            < TOLERANCE and abs(r @ c) < TOLERANCE):
        raise VolumeFormatError(
            f"{path}: DICOM ImageOrientationPatient must be two orthogonal unit vectors, "
            f"found {orientation.ravel().tolist()}")
    if not np.all(pixel_spacing > 0):
        raise VolumeFormatError(
            f"{path}: DICOM PixelSpacing must be positive, found {pixel_spacing.tolist()}")
    return _Slice(path=path, dataset=ds, series=file.series, rows=info["rows"],
                  columns=info["columns"], orientation=orientation, position=position,
                  pixel_spacing=pixel_spacing, slope=info["slope"],
                  intercept=info["intercept"])


def _files(path: Path) -> tuple[list[Path], Path | None]:
    """The candidate files and, for a single-file argument, that file: a folder's
    whole tree (sorted, symbolic links to folders not followed), or the folder of a
    single file (its siblings)."""
    if not path.is_dir():
        return sorted(p for p in path.parent.iterdir() if p.is_file()), path
    found = []
    for root, dirs, names in os.walk(path):
        dirs.sort()
        found += [Path(root) / n for n in sorted(names)]
        if len(found) > MAX_FILES:
            raise VolumeFormatError(
                f"{path}: more than {MAX_FILES} files under this folder: give the "
                f"folder of one series (or one file of it)")
    return [p for p in found if p.is_file()], None


def _choose_series(path, files: list[_File], chosen: _File | None) -> list[_File]:
    """The files of one series: the chosen file's, or the folder's only one; several
    series without a choice are refused with each series listed."""
    if chosen is not None:
        return [chosen] + [f for f in files if f is not chosen and f.series == chosen.series]
    series = sorted({f.series for f in files})
    if len(series) <= 1:
        return files
    counts = ", ".join(f"{u or '(none)'}: {sum(f.series == u for f in files)} files"
                       for u in series)
    listing = "; ".join(
        f"{u or '(no SeriesInstanceUID)'}"
        + (f" ({desc})" if (desc := next(f.description for f in files if f.series == u))
           else "")
        + f" e.g. {next(f.path for f in files if f.series == u)}" for u in series)
    raise VolumeDataError(
        f"{path}: folder holds {len(series)} DICOM series ({counts}); expected one: "
        f"give one file of the series you want (its series is read, the others are "
        f"ignored): {listing}")


def _check_consistent(path, slices: list[_Slice]) -> None:
    """Every slice alike in size, orientation and pixel spacing."""
    first = slices[0]
    for s in slices[1:]:
        if (s.rows, s.columns) != (first.rows, first.columns):
            raise VolumeDataError(
                f"{path}: inconsistent DICOM series: {first.path.name} is {first.columns} "
                f"x {first.rows} pixels but {s.path.name} is {s.columns} x {s.rows}")
        if not np.allclose(s.orientation, first.orientation, atol=TOLERANCE * 0.1):
            raise VolumeDataError(
                f"{path}: inconsistent DICOM series: ImageOrientationPatient of "
                f"{first.path.name} is {first.orientation.ravel().tolist()} but that of "
                f"{s.path.name} is {s.orientation.ravel().tolist()}")
        if not np.allclose(s.pixel_spacing, first.pixel_spacing, rtol=TOLERANCE * 0.1):
            raise VolumeDataError(
                f"{path}: inconsistent DICOM series: PixelSpacing of {first.path.name} is "
                f"{first.pixel_spacing.tolist()} but that of {s.path.name} is "
                f"{s.pixel_spacing.tolist()}")


def _slice_step(path, slices: list[_Slice], normal: np.ndarray) -> np.ndarray:
    """The step between consecutive (sorted) slices; checks even spacing on a line."""
    positions = np.array([s.position for s in slices])
    depth = positions @ normal
    gaps = np.diff(depth)
    if np.any(gaps <= 1e-6 * max(1.0, float(np.abs(depth).max()))):
        k = int(np.argmin(gaps))
        raise VolumeDataError(
            f"{path}: DICOM slices {slices[k].path.name} and {slices[k + 1].path.name} "
            f"lie at the same position {positions[k].tolist()}: expected one slice per "
            f"position (two series mixed?)")
    n = len(slices)
    step = (positions[-1] - positions[0]) / (n - 1)
    expected = positions[0] + np.arange(n)[:, None] * step
    error = np.linalg.norm(positions - expected, axis=1)
    if error.max() > TOLERANCE * np.linalg.norm(step):
        raise VolumeDataError(
            f"{path}: DICOM slices are not evenly spaced along one line: expected a "
            f"step of {np.linalg.norm(step):.6g} mm, found gaps from {gaps.min():.6g} to "
            f"{gaps.max():.6g} mm along the normal (a missing slice?)")
    return step


def read_dicom(path: str | os.PathLike, *, nan=None) -> Volume:
    """Read a DICOM series (a folder, or one file of it) into a :class:`Volume`.

    See the module docstring for slice order, geometry (RAS+) and what is refused.
    """
    pydicom = require("pydicom", package="pydicom", extra="dicom", what="DICOM series")
    path = Path(path)
    files, chosen = _files(path)
    with warnings.catch_warnings():  # pydicom warns on every oddity of hostile files
        warnings.simplefilter("ignore")
        own = None
        if chosen is not None:
            own = _parse(pydicom, chosen)
            if own is None:
                raise VolumeFormatError(
                    f"{path}: not a DICOM image: expected 'DICM' at byte {PREAMBLE} "
                    f"and pixel data")
        # Other files that cannot be parsed (deflated, corrupt) are skipped: they may
        # belong to other series; errors below name them, in case one was a slice
        parsed, skipped = [] if own is None else [own], []
        for p in files:
            if p == chosen:
                continue
            try:
                f = _parse(pydicom, p)
            except VolumeFormatError as e:
                skipped.append(e)
                continue
            if f is not None:
                parsed.append(f)
    try:
        return _read_series(pydicom, path, files, parsed, own, nan)
    except (VolumeFormatError, VolumeDataError) as e:
        if not skipped:
            raise
        raise type(e)(f"{e} ({len(skipped)} other file(s) could not be read and were "
                      f"skipped, e.g. {skipped[0]})") from e


def _read_series(pydicom, path, files, parsed: list[_File], own: _File | None,
                 nan) -> Volume:
    """The volume of one series among the parsed files (see :func:`read_dicom`)."""
    # ---------------- One series (others ignored), each of its images checked
    if not parsed:
        raise VolumeFormatError(
            f"{path}: no DICOM image slices found among {len(files)} files"
            + (" (searched the folder and its sub-folders)" if own is None else "")
            + f" (expected Part-10 files, 'DICM' at byte {PREAMBLE}, with pixel data)")
    series = _choose_series(path, parsed, own)
    # ---------------- A Siemens MOSAIC file is a whole volume (slices tiled): the one
    # named, or the only file of its series
    if own is not None and mosaic_slices(own.dataset):
        series = [own]
    mosaics = [f for f in series if mosaic_slices(f.dataset)]
    if mosaics:
        if len(series) > 1:
            raise VolumeDataError(
                f"{path}: DICOM series of {len(series)} files, {len(mosaics)} of them "
                f"Siemens MOSAIC images (each a whole volume, e.g. a time point): give "
                f"one file, e.g. {mosaics[0].path}")
        if series[0].syntax not in _UNCOMPRESSED:
            raise _syntax_error(pydicom, series[0].path, series[0].syntax)
        return read_mosaic(series[0].path, series[0].dataset, nan=nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        slices = [_read_slice(pydicom, f) for f in series]

    if len(slices) < 2:
        raise VolumeDataError(
            f"{path}: DICOM series has {len(slices)} slice: expected at least 2 (a "
            f"volume needs 2 samples along every axis)")
    _check_consistent(path, slices)
    first = slices[0]
    check_samples(path, (first.columns, first.rows, len(slices)), "DICOM series")

    # ---------------- Order by position along the normal, then geometry
    r, c = first.orientation
    normal = np.cross(r, c)
    slices.sort(key=lambda s: float(s.position @ normal))
    step = _slice_step(path, slices, normal)
    dy, dx = first.pixel_spacing
    lps = np.eye(4)
    lps[:3, 0], lps[:3, 1], lps[:3, 2], lps[:3, 3] = r * dx, c * dy, step, \
        slices[0].position
    to_object = LPS_TO_RAS @ lps

    # ---------------- Samples: (rows, columns) = (Y, X) per slice, stacked along Z
    data = np.empty((len(slices), first.rows, first.columns), dtype=np.float32)
    for k, s in enumerate(slices):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                pixels = s.dataset.pixel_array
        except Exception as e:  # noqa: BLE001 -- pydicom's decoders: anything
            raise VolumeFormatError(f"{s.path}: undecodable DICOM pixel data: "
                                    f"{type(e).__name__}: {e}") from e
        if pixels.shape != (first.rows, first.columns):
            raise VolumeFormatError(
                f"{s.path}: DICOM pixel data decode to shape {pixels.shape}: expected "
                f"(rows, columns) = {(first.rows, first.columns)}")
        data[k] = pixels.astype(np.float64) * s.slope + s.intercept
        stored = pixels.dtype
        s.dataset = None  # free as we go
    rescaled = any(s.slope != 1 or s.intercept != 0 for s in slices)
    return make_volume(path, data, to_object=to_object, frame="RAS", nan=nan,
                       source_dtype=None if rescaled else stored)


def write_dicom_series(directory: str | os.PathLike, data, *, spacing=(1.0, 1.0, 1.0),
                       origin=(0.0, 0.0, 0.0), orientation=((1, 0, 0), (0, 1, 0)),
                       slope: float = 1.0, intercept: float = 0.0,
                       series_uid: str | None = None, order=None) -> list[Path]:
    """Write ``data`` ((Z, Y, X) order, integers) as a CT series of 16-bit slices.

    ``spacing`` is (X, Y, Z) in mm, ``origin`` the LPS position of the first slice's
    first pixel, ``orientation`` the row and column directions (LPS). Slice ``k`` lies
    at ``origin + k * spacing[2] * (r x c)``; stored values are
    ``(data - intercept) / slope``, rounded. ``order`` permutes the file names (a
    shuffled series must read back the same). Uncompressed explicit VR little endian;
    meant for tests and round trips, not as a complete CT writer.
    """
    require("pydicom", package="pydicom", extra="dicom", what="DICOM series",
            action="writing")
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid
    from pydicom.valuerep import DSfloat

    arr = np.asarray(data)
    nz, ny, nx = arr.shape
    stored = np.rint((arr.astype(np.float64) - intercept) / slope)
    if stored.min() < -32768 or stored.max() > 32767:
        raise VolumeDataError("stored values must fit int16: adjust slope / intercept")
    r, c = (np.asarray(v, dtype=np.float64) for v in orientation)
    normal = np.cross(r, c)
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or generate_uid(entropy_srcs=[str(directory), "series"])
    ds_list = lambda values: [DSfloat(float(v), auto_format=True) for v in values]
    names = list(range(nz)) if order is None else list(order)
    paths = []
    for k in range(nz):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid(entropy_srcs=[series_uid, str(k)])
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        path = directory / f"slice{names[k]:04d}.dcm"
        ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * PREAMBLE)
        ds.SOPClassUID = CTImageStorage
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.Modality = "CT"
        ds.StudyInstanceUID = generate_uid(entropy_srcs=[series_uid, "study"])
        ds.SeriesInstanceUID = series_uid
        ds.FrameOfReferenceUID = generate_uid(entropy_srcs=[series_uid, "frame"])
        ds.InstanceNumber = int(names[k]) + 1
        ds.Rows, ds.Columns = ny, nx
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 16, 15
        ds.PixelRepresentation = 1
        ds.PixelSpacing = ds_list((spacing[1], spacing[0]))  # (row, column) spacing
        ds.ImageOrientationPatient = ds_list([*r, *c])
        ds.ImagePositionPatient = ds_list(np.asarray(origin) + k * spacing[2] * normal)
        ds.SliceThickness = DSfloat(float(spacing[2]), auto_format=True)
        ds.RescaleSlope = DSfloat(float(slope), auto_format=True)
        ds.RescaleIntercept = DSfloat(float(intercept), auto_format=True)
        ds.PixelData = stored[k].astype("<i2").tobytes()
        ds.save_as(path, enforce_file_format=True)
        paths.append(path)
    return paths
