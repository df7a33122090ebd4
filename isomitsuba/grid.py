"""The grid store: a volume's samples on the device, and the one copy of the per-cell maths
that cell methods, normal estimators, traversals and error bounds share.

Grid space: node (i, j, k) sits at the point (i, j, k) (point order X, Y, Z); cell
(i, j, k) spans ``[i, i+1] x [j, j+1] x [k, k+1]``. Samples are stored flat in tensor order
(Z, Y, X), x fastest. A *node index* is ``i + nx * (j + ny * k)``: a hit reports the node
index of its cell's lowest corner as ``prim_index``, and :meth:`GridStore.cell_of` turns it
back into the cell. Corner values are ordered ``c[i + 2j + 4k]`` for the corner at local
offset ``(i, j, k)`` (:data:`CORNERS`), local points ``u`` lie in ``[0, 1]^3``.

Importable without a Mitsuba variant: Mitsuba types are looked up when called.
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
import numpy as np

from .volume.volume import release_pages

# Corner offsets in the order c[i + 2j + 4k]
CORNERS = [(i, j, k) for k in (0, 1) for j in (0, 1) for i in (0, 1)]


def gather(source, index, active, dtype=None):
    """``dr.gather`` of one value per lane (``mi.Float`` unless ``dtype``); in scalar
    variants (one ray at a time) a plain indexed read, as Dr.Jit has no scalar gather
    into a Python number."""
    if dr.is_jit_v(mi.Float):
        return dr.gather(mi.Float if dtype is None else dtype, source, index, active)
    return source[index] if active else 0


# Samples whose largest magnitude lies outside [2^-VALUE_EXP, 2^VALUE_EXP] are scaled by
# a power of two into [1, 2) on upload (exact; see GridStore.value_scale): products and
# squares of corner values and gradients then stay inside float32's range
VALUE_EXP = 32


def pow2_scale(magnitude, lo_exp: int, hi_exp: int):
    """Per element of ``magnitude`` (array-like, >= 0), the power of two (float32) that
    maps it into ``[1, 2)`` where it lies outside ``[2^lo_exp, 2^hi_exp)``, else 1 (also
    for zero or non-finite magnitudes). Multiplying float32 values by it is exact
    (barring underflow of values 2^-126 below the largest)."""
    magnitude = np.asarray(magnitude, dtype=np.float64)
    exp = np.frexp(magnitude)[1] - 1               # magnitude in [2^exp, 2^(exp + 1))
    keep = (exp >= lo_exp) & (exp < hi_exp) | ~np.isfinite(magnitude) | (magnitude == 0)
    return np.where(keep, 1.0, np.ldexp(1.0, -exp)).astype(np.float32)


def upload(array: np.ndarray):
    """A flat float32 Dr.Jit buffer of ``array`` in JIT variants, a dynamic array in
    scalar variants. On the LLVM backend a float32 C-contiguous array is mapped, not
    copied (Dr.Jit keeps it alive; ``dr.copy`` of a mapped array returns the same
    variable: measured, docs/volumes.md "Memory"); other types are converted once."""
    flat = np.ascontiguousarray(array, dtype=np.float32).ravel()
    if dr.is_jit_v(mi.Float):
        return dr.copy(mi.Float(flat))
    return dr.scalar.ArrayXf(flat)


# Bytes per sample of the device buffer, per stored sample type. Samples narrower than
# 32 bits are packed into UInt32 words, 4 (8-bit) or 2 (16-bit) per word: Dr.Jit 1.5 has
# no 16-bit integer arrays, and 32-bit gathers are native instructions where byte and
# half gathers are not (LLVM emits one scalar load per lane: uint8 frames took ~1.6x as
# long as uint16 ones with UInt8 gathers, float16 ones 1.9x as long as float32 ones with
# Float16 gathers). Sample i sits in bits [b (i % k), b (i % k + 1)) of word i // k,
# b = 8 or 16 (little-endian hosts)
SAMPLE_BYTES = {"uint8": 1, "int8": 1, "uint16": 2, "int16": 2, "float16": 2, "float32": 4}


# Samples are copied to the device in chunks of about this many bytes: a memory-mapped
# file's pages are released after each chunk (release_pages), so that the file's pages
# and the device buffer are not both resident
CHUNK_BYTES = 16 << 20


def upload_samples(array: np.ndarray):
    """``(buffer, dtype)``: the samples ``array`` on the device in their own type
    (:data:`SAMPLE_BYTES` bytes each; ``dtype`` the type's name), widened to float32 by
    :meth:`GridStore.value`. Types not listed, and every type in scalar variants, are
    stored as float32 (:func:`upload`).

    At most one copy in JIT variants:

    - samples in host memory already in the buffer's layout (C-contiguous, little-endian,
      a whole number of 32-bit words for the packed types; e.g. a ``data`` tensor's
      zero-copy view) become the buffer without a copy: on the LLVM backend a Dr.Jit
      array made from a numpy array maps its memory (and keeps it alive);
    - otherwise (a memory-mapped file, another byte order, a partial last word) the
      Dr.Jit buffer is allocated once (``dr.empty``) and filled through its zero-copy
      numpy view, :data:`CHUNK_BYTES` at a time, releasing a memory map's pages behind
      each chunk: the buffer owns the samples, and rewriting the file cannot reach it.
    """
    name = np.dtype(array.dtype).name
    if not dr.is_jit_v(mi.Float):
        return upload(array), "float32"
    if name not in SAMPLE_BYTES:
        name = "float32"
    flat = array.reshape(-1)            # a view: the Volume's samples are C-contiguous
    n = flat.size
    # ---- No copy: host memory already laid out as the buffer
    packed = name != "float32"
    per_word = 4 // SAMPLE_BYTES[name] if packed else 1
    mapped = getattr(array, "_mmap", None) is not None
    layout = (flat.dtype == np.dtype(name).newbyteorder("<") and flat.flags.c_contiguous
              and n % per_word == 0 and dr.backend_v(mi.Float) == dr.JitBackend.LLVM)
    if layout and not mapped:
        if name == "float32":
            return mi.Float(flat), name
        return mi.UInt32(flat.view("<u4")), name
    # ---- One copy, chunk by chunk, into a buffer of Dr.Jit's own (on the LLVM backend
    # its numpy view is the buffer; elsewhere a host array that Dr.Jit then copies over)
    kind, word = (mi.UInt32, np.uint32) if packed else (mi.Float, np.float32)
    width = -(-n // per_word)
    llvm = dr.backend_v(mi.Float) == dr.JitBackend.LLVM
    buffer = dr.empty(kind, width) if llvm else None
    words = buffer.numpy() if llvm else np.empty(width, word)
    # Sample i in bits [b (i % k), b (i % k + 1)) of word i // k: the little-endian view
    # of the words as samples (whatever the host's order)
    view = words.view(np.dtype(name).newbyteorder("<")) if packed else words
    view[n:] = flat[-1]                 # padding of the last word: the last sample
    step = max(1, CHUNK_BYTES // max(1, flat.dtype.itemsize))
    with np.errstate(over="ignore"):    # float64 beyond float32's range -> +-inf
        for start in range(0, n, step):
            stop = min(n, start + step)
            view[start:stop] = flat[start:stop]
            release_pages(flat, start, stop)
    return (buffer if llvm else kind(words)), name


def host_samples(values, dtype: str, shape_zyx) -> np.ndarray | None:
    """A read-only zero-copy numpy view of the device samples ``values`` (of stored type
    ``dtype``, :func:`upload_samples`) as a (Z, Y, X) array of that type, where the
    device memory is host memory (LLVM); None elsewhere. What is built on the CPU from
    the samples (min-max bricks, precomputed normals) reads this, not the file again."""
    if not (dr.is_jit_v(mi.Float) and dr.backend_v(mi.Float) == dr.JitBackend.LLVM):
        return None
    n = int(np.prod(shape_zyx))
    view = values.numpy()
    if dtype != "float32":
        view = view.view(np.dtype(dtype).newbyteorder("<"))
    view = view[:n].reshape(shape_zyx)
    view.flags.writeable = False
    return view


def half_to_float(h):
    """The IEEE half-precision numbers with bit patterns ``h`` (``mi.UInt32``, in the
    low 16 bits) as ``mi.Float``, exactly: normal halves by moving the exponent and
    mantissa into float32's fields, subnormal ones (and zeros) as ``mantissa * 2^-24``,
    the sign copied (so -0 stays -0). Infinities and NaNs are not decoded (samples are
    checked finite when the volume is read)."""
    mag = h & 0x7FFF
    sign = (h & 0x8000) << 16
    normal = dr.reinterpret_array(mi.Float, ((mag << 13) + 0x38000000) | sign)
    small = mi.Float(mag) * (2.0 ** -24)
    small = dr.select(sign != 0, -small, small)
    return dr.select(mag >= 0x0400, normal, small)


def trilinear(c, u):
    """The trilinear interpolant of the corner values ``c`` (``c[i + 2j + 4k]``) at the
    local point ``u`` in ``[0, 1]^3``: along x, then y, then z."""
    x = [dr.lerp(c[2 * m], c[2 * m + 1], u.x) for m in range(4)]
    y = [dr.lerp(x[2 * m], x[2 * m + 1], u.y) for m in range(2)]
    return dr.lerp(y[0], y[1], u.z)


@dataclass
class GridStore:
    """Device-side samples of one grid, as every stage after the volume reads them.

    ``values``: the node samples, flat in (Z, Y, X) order, in their stored type
    ``dtype`` (:func:`upload_samples`; :meth:`value` widens them); ``shape_xyz``: nodes along X,
    Y, Z; ``gradients``: per-node data a normal estimator asked for (``grid`` normals:
    (Z, Y, X, 3) vertex gradients), else None. Traversal structures (bricks, pyramids)
    belong to the traversal, not here.

    Every field is a dataclass field: Dr.Jit rebuilds dataclasses from their fields when
    it traces a loop, and would drop anything else.
    """
    values: object
    shape_xyz: tuple             # nodes along X, Y, Z
    gradients: object = None     # (Z, Y, X, 3) vertex gradients, only for 'grid' normals
    dtype: str = "float32"       # the samples' type in ``values`` (upload_samples)

    def value(self, index, active):
        """The sample at node ``index`` as ``mi.Float``: gathered in its stored type
        (:func:`upload_samples`), widened in registers (exact for every stored type)."""
        if self.dtype == "float32":
            return gather(self.values, index, active)
        # Packed samples: word index // k, then shift the sample to the top bits and
        # back down (arithmetic shift for the signed types: sign extension)
        bits = 8 if self.dtype in ("uint8", "int8") else 16
        log_k = 2 if bits == 8 else 1
        word = gather(self.values, index >> log_k, active, mi.UInt32)
        top = word << (32 - bits - ((index & ((1 << log_k) - 1)) * bits))
        if self.dtype == "float16":
            return half_to_float(top >> 16)
        if self.dtype[0] == "u":
            return mi.Float(top >> (32 - bits))
        return mi.Float(dr.reinterpret_array(mi.Int32, top) >> (32 - bits))

    def node_index(self, idx):
        """Node index of the grid point ``idx`` (a cell's lowest corner), ``mi.UInt32``."""
        nx, ny, _ = self.shape_xyz
        return mi.UInt32(idx.x) + nx * (mi.UInt32(idx.y) + ny * mi.UInt32(idx.z))

    def cell_of(self, index):
        """The cell (``mi.Vector3i``) whose lowest corner has node index ``index``: the
        inverse of :meth:`node_index`."""
        nx, ny, _ = self.shape_xyz
        return mi.Vector3i(index % nx, (index // nx) % ny, index // (nx * ny))

    def corners(self, idx, iso, active):
        """The 8 corner values of cell ``idx`` minus ``iso``, ordered c[i + 2j + 4k]."""
        nx, ny, _ = self.shape_xyz
        base = self.node_index(idx)
        return [self.value(base + (i + nx * (j + ny * k)), active) - iso
                for i, j, k in CORNERS]

    def corner_gradients(self, idx, active):
        """The 8 stored vertex gradients of cell ``idx``: ``g[m] = (gx, gy, gz)``."""
        nx, ny, _ = self.shape_xyz
        base = self.node_index(idx)
        return [[gather(self.gradients, 3 * (base + (i + nx * (j + ny * k))) + a, active)
                 for a in range(3)] for i, j, k in CORNERS]

    def sample(self, p, active):
        """The trilinear interpolant at grid-space points ``p``, clamped to the grid."""
        hi = mi.Vector3f([n - 1 for n in self.shape_xyz])
        p = dr.clip(p, 0, hi)
        cell = dr.clip(mi.Vector3i(dr.floor(p)), 0, mi.Vector3i(hi) - 1)
        return trilinear(self.corners(cell, 0, active), p - mi.Vector3f(cell))
