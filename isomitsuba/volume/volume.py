"""The :class:`Volume` type: scalar samples on a node-centred regular grid.

Conventions (used everywhere in isomitsuba, converted only at boundaries):

- ``data`` is a C-contiguous array in *tensor order* ``(Z, Y, X)``: x varies fastest in
  memory, as in VolPack ``.den``, Mitsuba ``.vol`` and Dr.Jit tensors. Samples are kept
  as read when their type is one of :data:`STORED_DTYPES` (uint8, int8, uint16, int16,
  float16, float32; native byte order), so an 8-bit MRI takes one byte per sample; any
  other type is converted to float32 (float64: rounded to the nearest float32, a
  relative loss of at most 2^-24, values beyond float32's range become +-inf; 32/64-bit
  integers beyond 2^24 in magnitude lose their low bits; bool becomes 0 / 1). The grid
  store widens them to float32 in registers (:mod:`isomitsuba.grid`), exactly.
- ``spacing`` and ``origin`` are in *point order* ``(X, Y, Z)``, world units.
- Samples are **node-centred**: ``data[k, j, i]`` lies at ``origin + (i, j, k) * spacing``.
  A grid of ``nx`` samples along x spans ``(nx - 1) * spacing[0]`` and has ``nx - 1``
  cells. (Mitsuba's ``sdfgrid`` is node-centred too; ``gridvolume``/``Texture3f`` are
  cell-centred, with sample i at ``(i + 1/2) / n``.)
- "Grid space" (cell units) is the frame where node ``(i, j, k)`` sits at point
  ``(i, j, k)``: ``p_grid = (p_world_local - origin) / spacing``.

Placement (grid space -> object space), :meth:`Volume.grid_to_object`:

- ``to_object is None`` (the axis-aligned case): ``translate(origin) @ scale(spacing)``.
- ``to_object`` a 4x4 float64 affine: used as is, for grids that spacing and origin
  cannot place -- rotated, sheared or mirrored axes (a NIfTI affine, DICOM orientation
  cosines, NRRD space directions). It maps homogeneous grid points ``(i, j, k, 1)``
  (point order: ``i`` indexes X, the *last* tensor axis) to object space. ``spacing``
  and ``origin`` are then *derived* from it: the lengths of its three columns (the
  step between neighbouring nodes along each grid axis) and its translation (node
  ``(0, 0, 0)``). An affine that is axis-aligned with a positive diagonal is stored as
  plain spacing/origin (``to_object`` becomes ``None``), so both forms compare alike.
"""

from __future__ import annotations

import mmap
from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError, VolumeDataError

# Bytes per sample of what the shape builds beside the samples, the larger of the
# default traversal's two structures (docs/volumes.md, "Acceleration structures"):
# min-max bricks of 2^3 cells on the CPU (2 float32 per 8 samples: 1; 8- and 16-bit
# integer samples keep their own type, 0.25 / 0.5) and, with
# macrocell's two levels (volumes above 128^3), one uint64 word of codes per brick on
# the device (1) and the coarse level (8^3 or 16^3 cells: 0.02); one level instead
# keeps one distance byte per brick (0.125)
ACCELERATION_BYTES_PER_SAMPLE = 2.02
# Peak bytes per sample of the acceleration structures while the shape is built: the
# structures above plus the build's and the per-iso rebuild's temporaries (a slab of
# bricks at a time); the bound of tests/test_scale.py (peak RSS <= 1.25 x the sample
# bytes + this; measured at 256^3 with two levels: 2.5 beyond the samples)
ACCELERATION_PEAK_BYTES_PER_SAMPLE = 2.5
# Environment variable that overrides the memory a volume may take (bytes), e.g. to
# refuse early on a shared machine; default: MemAvailable of /proc/meminfo
MEMORY_ENV = "ISOMITSUBA_MEMORY"
# Sample types kept as read (the grid store gathers them in their own type); any other
# is converted to float32
STORED_DTYPES = ("uint8", "int8", "uint16", "int16", "float16", "float32")
# A to_object whose axes are closer to coplanar than this (|det| / product of the
# column lengths, 1 for orthogonal axes) is refused: rays could not be mapped into it.
MIN_AXIS_INDEPENDENCE = 1e-6
# Named object-space frames (Volume.frame); None: the file names none
FRAMES = (None, "RAS")


def memory_available() -> int | None:
    """Bytes of memory a volume may take: ``$ISOMITSUBA_MEMORY`` if set, else the
    kernel's estimate of available memory (``MemAvailable``), else None (unknown)."""
    import os
    if os.environ.get(MEMORY_ENV):
        return int(float(os.environ[MEMORY_ENV]))
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_fits(count: int, itemsize: int, what: str) -> None:
    """Refuse, before anything is allocated, a volume of ``count`` samples of
    ``itemsize`` bytes (as read) that cannot fit in memory with its acceleration
    structures (:data:`ACCELERATION_BYTES_PER_SAMPLE`; types the volume converts to
    float32 add 4 bytes). ``what`` starts the message (``"x.raw: raw dimensions ..."``).
    Python integers: no overflow, whatever a header claims."""
    stored = itemsize if itemsize in (1, 2) else 4
    per_sample = itemsize + (0 if itemsize <= 4 else stored) + ACCELERATION_BYTES_PER_SAMPLE
    needed = int(count * per_sample)
    available = memory_available()
    if available is not None and needed > available:
        raise VolumeDataError(
            f"{what} give {count} samples, more than fit in memory: they need {needed} "
            f"bytes ({needed / 2**30:.3g} GiB: {itemsize} per sample as read + "
            f"{per_sample - itemsize:g} for the conversion and acceleration structures), "
            f"{available} bytes ({available / 2**30:.3g} GiB) are available"
            f"{' ($' + MEMORY_ENV + ')' if _env_memory() else ''}; crop or downsample it "
            f"first")


def _env_memory() -> bool:
    import os
    return bool(os.environ.get(MEMORY_ENV))


def _triple(name: str, value, *, positive: bool) -> tuple[float, float, float]:
    """Validate a per-axis (X, Y, Z) triple; a scalar is broadcast to all axes. A string
    such as ``"1,1,2"`` or ``"1 1 2"`` is read as its numbers."""
    if isinstance(value, str):
        value = [v for v in value.replace(",", " ").split()]
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise VolumeDataError(f"{name} must be a number or 3 numbers (X, Y, Z), got "
                              f"{value!r}") from e
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.size != 3:
        raise VolumeDataError(f"{name} must be a scalar or 3 values (X, Y, Z), got {value!r}")
    if not np.all(np.isfinite(arr)) or (positive and np.any(arr <= 0)):
        what = "positive and finite" if positive else "finite"
        raise VolumeDataError(f"{name} must be {what}, got {tuple(arr.tolist())}")
    return tuple(float(v) for v in arr)


def _affine(value) -> np.ndarray:
    """Validate a grid -> object affine: 4x4, finite, bottom row (0, 0, 0, 1), axes
    independent. Returns a read-only float64 copy."""
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise VolumeDataError(f"to_object must be a 4x4 array of numbers: {e}") from e
    if m.shape != (4, 4):
        raise VolumeDataError(f"to_object must be a 4x4 affine matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise VolumeDataError(f"to_object must be finite, got\n{m}")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise VolumeDataError(
            f"to_object must be affine: expected bottom row (0, 0, 0, 1), found "
            f"{tuple(m[3].tolist())}")
    lengths = np.linalg.norm(m[:3, :3], axis=0)
    independence = (abs(np.linalg.det(m[:3, :3])) / np.prod(lengths)
                    if np.all(lengths > 0) else 0.0)
    if not independence > MIN_AXIS_INDEPENDENCE:
        raise VolumeDataError(
            f"to_object must map the grid axes to independent directions: expected "
            f"|det| / (product of column lengths) > {MIN_AXIS_INDEPENDENCE}, found "
            f"{independence:.3g} (column lengths {tuple(lengths.tolist())})")
    m += 0.0  # no negative zeros (from mirrored frames) in printed matrices
    m.setflags(write=False)
    return m


def _is_axis_aligned(m: np.ndarray) -> bool:
    """Whether an affine is exactly ``translate @ scale`` with positive scales."""
    lin = m[:3, :3]
    return bool(np.all(np.diag(lin) > 0) and np.count_nonzero(lin - np.diag(np.diag(lin))) == 0)


# Samples are scanned (NaN / inf count, value range) this many bytes at a time: no
# array of the whole volume's size (a bool mask, a float32 copy) is ever made
SCAN_BYTES = 16 << 20


def _chunks(arr: np.ndarray):
    """``(start, stop)`` flat index ranges of :data:`SCAN_BYTES` over ``arr``."""
    step = max(1, SCAN_BYTES // max(1, arr.dtype.itemsize))
    for start in range(0, arr.size, step):
        yield start, min(arr.size, start + step)


def release_pages(array: np.ndarray, start: int, stop: int) -> None:
    """Drop the resident pages behind elements ``[start, stop)`` of ``array`` in memory
    order (``array.reshape(-1)[start:stop]`` of a C-contiguous one) from this
    process if ``array`` is a read-only memory map of a file (``np.memmap``): they stay
    in the kernel's page cache and are read again from it if touched, but no longer
    count in the process's memory. A no-op for any other array (anonymous memory is
    never released: MADV_DONTNEED would zero it)."""
    mm = getattr(array, "_mmap", None)
    if (mm is None or not hasattr(mm, "madvise") or getattr(array, "mode", None) != "r"
            or stop <= start):
        return
    base = np.frombuffer(mm, dtype=np.uint8).ctypes.data
    item = array.dtype.itemsize
    lo = array.ctypes.data + start * item - base
    hi = array.ctypes.data + stop * item - base
    lo -= lo % mmap.PAGESIZE
    hi = min(len(mm), hi + -hi % mmap.PAGESIZE)
    if 0 <= lo < hi:
        mm.madvise(mmap.MADV_DONTNEED, lo, hi - lo)


def _converted(arr: np.ndarray, stored: np.dtype) -> np.ndarray:
    """``arr`` as a new C-contiguous array of type ``stored`` (float64 beyond float32's
    range becomes +-inf). A memory map in C or Fortran order is converted chunk by
    chunk, its pages released behind each (:func:`release_pages`): a big-endian,
    float64 or Fortran-order file is resident once, as the converted samples, not
    twice."""
    with np.errstate(over="ignore"):
        mapped = isinstance(arr, np.memmap)
        if mapped and arr.flags.c_contiguous:
            out = np.empty(arr.shape, stored)
            flat, dst = arr.reshape(-1), out.reshape(-1)
            for start, stop in _chunks(arr):
                dst[start:stop] = flat[start:stop]
                release_pages(flat, start, stop)
            return out
        if mapped and arr.flags.f_contiguous and arr.ndim == 3:
            # A Fortran-order file (X slowest): slabs of X planes, each a contiguous
            # part of the file, transposed into place, their pages released behind
            out = np.empty(arr.shape, stored)
            plane = arr.shape[0] * arr.shape[1]
            step = max(1, SCAN_BYTES // max(1, plane * arr.dtype.itemsize))
            for x0 in range(0, arr.shape[2], step):
                x1 = min(arr.shape[2], x0 + step)
                out[:, :, x0:x1] = arr[:, :, x0:x1]
                release_pages(arr, x0 * plane, x1 * plane)
            return out
        return np.ascontiguousarray(arr, dtype=stored)


def scan_samples(arr: np.ndarray) -> tuple[int, int, float, float]:
    """``(bad, first, lo, hi)`` of C-contiguous samples, chunk by chunk: the number of
    NaN / +-inf samples, the flat index of the first (-1: none), and the min and max of
    the finite ones (+inf / -inf if there are none). A memory-mapped file's pages are
    released behind each chunk (:func:`release_pages`): scanning a file
    leaves it in the page cache, not in the process's memory."""
    flat = arr.reshape(-1)
    bad, first, lo, hi = 0, -1, float("inf"), float("-inf")
    for start, stop in _chunks(arr):
        part = flat[start:stop]
        if part.dtype.kind == "f":
            finite = np.isfinite(part)
            n_bad = part.size - int(np.count_nonzero(finite))
            if n_bad:
                if first < 0:
                    first = start + int(np.argmin(finite))
                bad += n_bad
                if n_bad < part.size:
                    lo = min(lo, float(np.min(part, where=finite, initial=np.inf)))
                    hi = max(hi, float(np.max(part, where=finite, initial=-np.inf)))
                release_pages(flat, start, stop)
                continue
        lo, hi = min(lo, float(part.min())), max(hi, float(part.max()))
        release_pages(flat, start, stop)
    return bad, first, lo, hi


class NonFiniteError(VolumeDataError):
    """Samples are NaN or +-inf and no ``nan`` value was given; ``count`` says how
    many (``isomitsuba info`` reports it)."""

    def __init__(self, message: str, count: int = 0):
        super().__init__(message)
        self.count = count


@dataclass(frozen=True, eq=False)
class Volume:
    """Scalar samples on a node-centred grid (see the module docstring for conventions).

    Parameters
    ----------
    data : array_like, shape (nz, ny, nx)
        Samples in tensor order (Z, Y, X); kept in their own type if it is one of
        :data:`STORED_DTYPES` (C-contiguous, native byte order), else converted to
        float32 (see the module docstring for the loss).
    spacing : float or (sx, sy, sz), optional
        Distance between neighbouring nodes along X, Y, Z (world units). Default 1, or
        derived from ``to_object`` when that is given.
    origin : (ox, oy, oz), optional
        Position of node (0, 0, 0). Default (0, 0, 0), or derived from ``to_object``.
    to_object : (4, 4) array_like or None
        Grid -> object affine for axes that spacing and origin cannot express (rotated,
        sheared, mirrored). ``spacing`` / ``origin``, if also given, must agree with it.
        Default None: ``translate(origin) @ scale(spacing)``.
    frame : ``"RAS"`` or None
        What object space is: ``"RAS"`` for the patient frame of medical files (RAS+
        millimetres: x to the patient's right, y anterior, z superior; NIfTI, DICOM,
        NRRD patient spaces), None for a frame the file does not name.
    nan : float or ``"min"``, optional
        The value of NaN and +-inf samples (e.g. the background of a resampled scan
        whose outside of the field of view is NaN; ``"min"``: the smallest finite
        sample); their count is kept in ``nonfinite`` and the value used in ``nan``.
        Default None: such samples are refused (:class:`NonFiniteError`).

    Outcomes for awkward data (see ``docs/volumes.md``): NaN/inf samples, fewer than 2
    samples along an axis are refused
    (:class:`VolumeDataError`); a constant volume is a valid ``Volume``, but
    :meth:`check_iso` refuses every iso-value for it (no surface exists).
    """

    data: np.ndarray
    spacing: tuple[float, float, float] | float | None = None
    origin: tuple[float, float, float] | float | None = None
    to_object: np.ndarray | None = None
    frame: str | None = None
    nan: float | str | None = None
    #: How many samples were NaN or +-inf in the input (replaced by ``nan``)
    nonfinite: int = field(default=0, init=False)
    #: The samples' type as given (e.g. ``">u2"``, ``"float64"``), before any conversion
    source_dtype: str = field(default="float32", init=False)

    def __post_init__(self):
        # A memory map of a file stays one (np.asarray would drop what releases its
        # pages: release_pages)
        arr = self.data if isinstance(self.data, np.memmap) else np.asarray(self.data)
        if arr.ndim != 3:
            raise VolumeDataError(
                f"volume data must be a 3-D array in (Z, Y, X) order, got {arr.ndim}-D "
                f"with shape {arr.shape}")
        if min(arr.shape) < 2:
            raise VolumeDataError(
                f"volume needs at least 2 samples along every axis (one cell), got shape "
                f"(Z, Y, X) = {arr.shape}")
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise VolumeDataError(f"volume data must be numeric, got dtype {arr.dtype}")
        if np.iscomplexobj(arr):
            raise VolumeDataError(f"volume data must be real, got dtype {arr.dtype}")
        object.__setattr__(self, "source_dtype", str(arr.dtype))
        stored = arr.dtype.newbyteorder("=") if arr.dtype.name in STORED_DTYPES \
            else np.dtype(np.float32)
        if arr.dtype != stored or not arr.flags.c_contiguous:
            # The one conversion: another type, byte order or memory order (a memory
            # map of a file in the host's order and layout is kept as it is)
            arr = _converted(arr, stored)
        bad, first, lo, hi = scan_samples(arr)
        if bad:
            k, j, i = np.unravel_index(first, arr.shape)
            if self.nan is None:
                raise NonFiniteError(
                    f"volume contains {bad} NaN/inf samples (first at x={i}, "
                    f"y={j}, z={k}: {arr[k, j, i]}): give the option nan=VALUE to read "
                    f"them as VALUE (e.g. the background; nan=min: the smallest finite "
                    f"sample), or clean the data first (values beyond float32's range "
                    f"count as inf)", count=bad)
            if isinstance(self.nan, str) and self.nan == "min":
                if bad == arr.size:
                    raise VolumeDataError("nan=min: the volume has no finite sample")
                fill = lo
            else:
                try:
                    fill = float(self.nan)
                except (TypeError, ValueError):
                    fill = float("nan")
            with np.errstate(over="ignore"):
                finite = np.isfinite(arr.dtype.type(fill))
            if not finite:
                raise VolumeDataError(f"nan must be a finite {arr.dtype} value or 'min', "
                                      f"got {self.nan!r}")
            object.__setattr__(self, "nan", fill)
            arr = np.array(arr)  # never the caller's array (nor the file)
            flat = arr.reshape(-1)
            for start, stop in _chunks(arr):
                part = flat[start:stop]
                part[~np.isfinite(part)] = fill
            object.__setattr__(self, "nonfinite", bad)
            fill = float(arr.dtype.type(fill))
            lo, hi = min(lo, fill), max(hi, fill)
        if self.frame not in FRAMES:
            raise VolumeDataError(f"frame must be one of {FRAMES}, got {self.frame!r}")
        arr.setflags(write=False)
        object.__setattr__(self, "data", arr)
        # Cached: iso-value checks (every set_iso) must not rescan the samples
        object.__setattr__(self, "_range", (lo, hi))
        self._set_geometry()

    def _set_geometry(self):
        """Validate spacing / origin / to_object and store them in normal form."""
        if self.to_object is None:
            spacing = _triple("spacing", 1.0 if self.spacing is None else self.spacing,
                              positive=True)
            origin = _triple("origin", 0.0 if self.origin is None else self.origin,
                             positive=False)
            object.__setattr__(self, "spacing", spacing)
            object.__setattr__(self, "origin", origin)
            return
        m = _affine(self.to_object)
        derived = {"spacing": tuple(float(v) for v in np.linalg.norm(m[:3, :3], axis=0)),
                   "origin": tuple(float(v) for v in m[:3, 3])}
        for name, value in derived.items():
            given = getattr(self, name)
            if given is not None:
                given = _triple(name, given, positive=name == "spacing")
                if not np.allclose(given, value, rtol=1e-9, atol=1e-12):
                    raise VolumeDataError(
                        f"{name} {given} disagrees with to_object, whose "
                        f"{'column lengths' if name == 'spacing' else 'translation'} "
                        f"are {value}: give one or the other")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "to_object", None if _is_axis_aligned(m) else m)

    # ------------------------------------------------------------------ geometry
    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        """Number of samples along (X, Y, Z)."""
        nz, ny, nx = self.data.shape
        return nx, ny, nz

    @property
    def cells_xyz(self) -> tuple[int, int, int]:
        """Number of cells along (X, Y, Z): one fewer than samples."""
        return tuple(n - 1 for n in self.shape_xyz)

    @property
    def extent(self) -> tuple[float, float, float]:
        """Length of the grid's edges along its (X, Y, Z) axes, in object units
        (the box's size when ``to_object`` is None)."""
        return tuple(c * s for c, s in zip(self.cells_xyz, self.spacing))

    @property
    def value_range(self) -> tuple[float, float]:
        """(min, max) of the samples."""
        return self._range

    def grid_to_object(self) -> np.ndarray:
        """The 4x4 float64 grid -> object affine (a fresh, writable copy).

        ``to_object`` when set, else ``translate(origin) @ scale(spacing)``. Column c
        (c = 0, 1, 2 for X, Y, Z) is the step between neighbouring nodes along that
        grid axis; column 3 is the position of node (0, 0, 0).
        """
        if self.to_object is not None:
            return np.array(self.to_object, dtype=np.float64)
        m = np.diag([*self.spacing, 1.0])
        m[:3, 3] = self.origin
        return m

    def bounds(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """Object-space (X, Y, Z) corners ``(lo, hi)`` of the axis-aligned box around
        the grid's nodes (through :meth:`grid_to_object`)."""
        corners = np.array([[x, y, z, 1.0] for x in (0, self.cells_xyz[0])
                            for y in (0, self.cells_xyz[1]) for z in (0, self.cells_xyz[2])])
        world = (corners @ self.grid_to_object().T)[:, :3]
        return tuple(world.min(axis=0).tolist()), tuple(world.max(axis=0).tolist())

    @property
    def orientation(self) -> str | None:
        """The anatomical orientation code of the grid axes (X, Y, Z), e.g. ``"LAS"``:
        the direction each grid axis points *to* (nibabel's ``aff2axcodes``: R/L, A/P,
        S/I along the world axis it is closest to); None without a named frame."""
        if self.frame != "RAS":
            return None
        # Greedy on the normalised columns: the largest entry left picks its world axis
        # for its grid axis, so oblique grids still get three distinct letters
        lin = self.grid_to_object()[:3, :3] / np.asarray(self.spacing)
        weight, codes = np.abs(lin), [""] * 3
        for _ in range(3):
            world, grid = np.unravel_index(int(np.argmax(weight)), weight.shape)
            codes[grid] = ("RL", "AP", "SI")[world][0 if lin[world, grid] > 0 else 1]
            weight[world, :], weight[:, grid] = -1, -1
        return "".join(codes)

    def with_geometry(self, *, spacing=None, origin=None) -> "Volume":
        """A copy with new spacing and/or origin (None keeps the current value).

        The grid axes keep their directions: with a general ``to_object`` its columns
        are rescaled to the new lengths and its translation replaced.
        """
        if spacing is None and origin is None:
            return self
        spacing = self.spacing if spacing is None else _triple("spacing", spacing,
                                                               positive=True)
        origin = self.origin if origin is None else _triple("origin", origin,
                                                            positive=False)
        if self.to_object is None:
            return self._derived(self.data, spacing=spacing, origin=origin)
        m = self.grid_to_object()
        m[:3, :3] *= np.asarray(spacing) / np.asarray(self.spacing)
        m[:3, 3] = origin
        return self._derived(self.data, to_object=m)

    def capped(self) -> "Volume":
        """A copy padded by one node of the data minimum on every side, one grid step
        further out (the affine shifted by -1 node along each axis): every iso-surface
        that reaches the grid's boundary is closed there, in the new outer cells.

        The minimum lies outside every surface (iso-values are strictly above it, and
        the object is the higher-value side), and it keeps the value range, so the same
        iso-values stay valid. The surface inside the old grid is unchanged.
        """
        padded = np.pad(self.data, 1, mode="constant", constant_values=self.value_range[0])
        m = self.grid_to_object() @ np.array([[1.0, 0, 0, -1], [0, 1, 0, -1],
                                              [0, 0, 1, -1], [0, 0, 0, 1]])
        if self.to_object is None:
            return self._derived(padded, spacing=self.spacing, origin=tuple(m[:3, 3]))
        return self._derived(padded, to_object=m)

    def _derived(self, data, **geometry) -> "Volume":
        """A Volume of new data / geometry that keeps what was said of the input."""
        out = Volume(data, frame=self.frame, nan=self.nan, **geometry)
        object.__setattr__(out, "nonfinite", self.nonfinite)
        object.__setattr__(out, "source_dtype", self.source_dtype)
        return out

    # ---------------------------------------------------------------- iso-value
    def check_iso(self, iso: float) -> float:
        """Return ``iso`` as a float if it lies strictly inside the data range.

        An iso-value at or outside ``[min, max]`` defines no surface (or only a
        degenerate one); that is almost always a mistake, so it is refused. For a
        constant volume (min == max) every iso-value is refused.
        """
        iso = float(iso)
        lo, hi = self.value_range
        if not np.isfinite(iso) or not (lo < iso < hi):
            raise ParameterError(
                f"iso-value {iso} must lie strictly within the volume's data range "
                f"({lo}, {hi})" + ("; this volume is constant, so it has no iso-surface"
                                   if lo == hi else ""))
        return iso

    def __repr__(self) -> str:
        lo, hi = self.value_range
        place = ("" if self.to_object is None else
                 f", to_object={np.array2string(self.to_object, separator=', ')}")
        frame = "" if self.frame is None else f", frame={self.frame!r}"
        return (f"Volume(shape_xyz={self.shape_xyz}, spacing={self.spacing}, "
                f"origin={self.origin}{place}{frame}, range=[{lo:g}, {hi:g}])")
