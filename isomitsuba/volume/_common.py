"""Helpers shared by the readers: optional libraries, size checks, bounded reads.

Every reader follows one order: parse and check the header, check that the file holds
exactly the bytes the header implies (or, for compressed data, decompress no more
than that), and only then allocate. These helpers keep the messages alike.
"""

from __future__ import annotations

import copy
import importlib
import os
from contextlib import contextmanager
from typing import Iterator

import numpy as np

from ..errors import VolumeDataError, VolumeFormatError
from .volume import Volume, check_fits

# Decompressed data are produced in chunks of at most this many bytes.
_CHUNK = 1 << 20


class MissingReaderError(VolumeFormatError, ImportError):
    """The library a volume format needs is not installed (an optional extra).

    Both a :class:`VolumeFormatError` (the file was refused) and an
    :class:`ImportError` (what is missing is a module).
    """


def require(module: str, *, package: str, extra: str, what: str, action="reading"):
    """Import ``module`` or raise :class:`MissingReaderError` naming the extra."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingReaderError(
            f"{action} {what} needs the Python package {package!r}, which is not "
            f"installed: pip install 'isomitsuba[{extra}]' (or pip install {package})"
        ) from e


def check_samples(path, shape, what: str, axes: str = "X, Y, Z", itemsize: int = 4) -> int:
    """Refuse a shape with a non-positive axis, or one whose samples (``itemsize``
    bytes each as read) cannot fit in memory (:func:`~.volume.check_fits`: the bytes
    needed and available are named); return the number of samples. ``axes`` names the
    order of ``shape`` in messages.

    Python integers throughout: no overflow, whatever the header claims.
    """
    shape = tuple(int(n) for n in shape)
    if min(shape) < 1:
        raise VolumeFormatError(
            f"{path}: invalid {what} dimensions: expected >= 1 sample on every axis "
            f"({axes}), found {shape}")
    count = 1
    for n in shape:
        count *= n
    check_fits(count, itemsize, f"{path}: {what} dimensions {shape} ({axes})")
    return count


def check_size(path, *, expected: int, found: int, what: str, trailing_ok=False):
    """Refuse a file (or data block) whose size is not the one its header implies."""
    if found < expected:
        raise VolumeFormatError(
            f"{path}: truncated {what}: expected {expected} bytes, found {found}")
    if found > expected and not trailing_ok:
        raise VolumeFormatError(
            f"{path}: {what} is {found - expected} bytes too long: expected {expected} "
            f"bytes, found {found} (does the header under-state the dimensions or the "
            f"sample type?)")


def regular_file_size(path) -> int:
    """Size of a regular file; devices, pipes and directories are refused (reading
    ``/dev/zero`` would never end)."""
    st = os.stat(path)
    if not os.path.isfile(path):
        raise VolumeFormatError(f"{path}: not a regular file (mode {st.st_mode:o})")
    return st.st_size


def decompress(path, fileobj, encoding: str, n_bytes: int, *, at_most=False) -> bytes:
    """The first ``n_bytes`` decompressed from ``fileobj`` ('gzip' or 'bzip2'); fewer
    is an error unless ``at_most``.

    The decompressor is never asked for more than the bytes still missing, so a
    compression bomb costs at most ``n_bytes`` (which the caller has bounded).
    """
    import bz2
    import zlib
    if encoding == "gzip":
        dec = zlib.decompressobj(zlib.MAX_WBITS | 32)  # gzip or zlib header
    elif encoding == "bzip2":
        dec = bz2.BZ2Decompressor()
    else:
        raise ValueError(f"unknown encoding {encoding!r}")
    out = bytearray()
    pending = b""
    try:
        while len(out) < n_bytes:
            if not pending:
                if getattr(dec, "eof", False):
                    break
                pending = fileobj.read(_CHUNK)
                if not pending:
                    break
            want = min(_CHUNK, n_bytes - len(out))
            if isinstance(dec, bz2.BZ2Decompressor):
                out += dec.decompress(pending, max_length=want)
                pending = b""  # the decompressor keeps what it did not consume
                while len(out) < n_bytes and not dec.eof and not dec.needs_input:
                    out += dec.decompress(b"", max_length=min(_CHUNK, n_bytes - len(out)))
            else:
                out += dec.decompress(pending, want)
                pending = dec.unconsumed_tail
                if dec.eof:
                    break
    except (zlib.error, OSError, EOFError, ValueError) as e:
        raise VolumeFormatError(f"{path}: corrupt {encoding} data: {e}") from e
    if len(out) < n_bytes and not at_most:
        raise VolumeFormatError(
            f"{path}: truncated {encoding} data: expected {n_bytes} bytes after "
            f"decompression, found {len(out)}")
    return bytes(out)


def map_samples(path, dtype, count: int, offset: int, shape, order: str = "C"):
    """The ``count`` samples of ``dtype`` at byte ``offset`` of the file ``path`` as a
    read-only memory map of shape ``shape`` (``np.memmap``, mode ``'r'``): nothing is
    read until touched, and the pages touched stay the kernel's page cache, which the
    readers and the grid store release behind them (:func:`~.volume.release_pages`).
    The caller has checked the file's size. An empty selection is an empty array (the
    Volume refuses it with its own message).

    A mapped file must not be rewritten in place while its Volume lives (the samples
    would change under it, or vanish: a truncated file's pages fault); tools that write
    a new file and rename it over the old one are safe."""
    dtype = np.dtype(dtype)
    if count == 0:
        return np.empty(shape, dtype)
    try:
        return np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=tuple(shape),
                         order=order)
    except (ValueError, OSError, OverflowError) as e:
        raise VolumeFormatError(f"{path}: cannot map the samples: {e}") from e


@contextmanager
def naming(path) -> Iterator[None]:
    """Prefix a :class:`VolumeDataError` raised inside with the file's path (the same
    type and attributes, e.g. :class:`NonFiniteError`'s ``count``)."""
    try:
        yield
    except VolumeDataError as e:
        if str(e).startswith(f"{path}:"):
            raise
        named = copy.copy(e)
        named.args = (f"{path}: {e}",)
        raise named from e


def make_volume(path, data: np.ndarray, source_dtype=None, **geometry) -> Volume:
    """``Volume(data, **geometry)``, with the path in any error; ``source_dtype`` names
    the file's sample type where ``data`` was already converted (DICOM slices)."""
    with naming(path):
        volume = Volume(data, **geometry)
    if source_dtype is not None:
        object.__setattr__(volume, "source_dtype", str(np.dtype(source_dtype)))
    return volume


def channel_index(path, n: int, channel: int | None, what: str) -> int:
    """The entry to take along a non-spatial axis of size ``n``: 0 when ``n == 1``,
    else ``channel`` (multi-channel data are refused when that is None)."""
    if channel is None:
        if n == 1:
            return 0
        raise VolumeDataError(
            f"{path}: {what} has {n} channels (a non-spatial axis of size {n}); "
            f"isomitsuba needs a scalar field: pass channel=0..{n - 1} to read one")
    if isinstance(channel, bool) or not isinstance(channel, (int, np.integer)):
        raise VolumeFormatError(f"{path}: channel must be an integer, got {channel!r}")
    if not 0 <= channel < n:
        raise VolumeDataError(
            f"{path}: channel {channel} out of range: {what} has {n} channels "
            f"(0..{n - 1})")
    return int(channel)


def no_channels(path, channel, what: str) -> None:
    """Refuse ``channel`` for data that turned out to have none."""
    if channel is not None and channel != 0:
        raise VolumeDataError(
            f"{path}: channel {channel} requested, but {what} is a single scalar field "
            f"(only channel 0 exists)")


def drop_size1(path, shape, what: str, spatial: int = 3) -> tuple[int, ...]:
    """``shape`` without its size-1 axes, the leading ones first, until ``spatial``
    remain (as NIfTI's size-1 t axis is dropped); more axes left is an error."""
    kept = [int(n) for n in shape]
    while len(kept) > spatial and 1 in kept:
        kept.remove(1)
    if len(kept) != spatial:
        raise VolumeDataError(
            f"{path}: expected a {spatial}-D {what}, found {len(shape)}-D with shape "
            f"{tuple(shape)} (size-1 axes beyond {spatial} are dropped)")
    return tuple(kept)


# The most a compressed stream can expand: deflate's bound (1032:1); other codecs of
# the library-read formats (TIFF's LZW, ...) are held to 4096:1
DEFLATE_RATIO = 1032
CODEC_RATIO = 4096


def check_claim(path, *, claimed: int, stored: int, ratio: int = 1, what: str) -> None:
    """Refuse a header that claims more sample bytes than ``stored`` bytes can hold
    (``ratio`` > 1 for compressed data): checked before a library allocates them."""
    if claimed > stored * ratio:
        how = "" if ratio == 1 else f" {ratio} times (the most its compression expands)"
        raise VolumeFormatError(
            f"{path}: {what} claims {claimed} bytes of samples, more than the {stored} "
            f"bytes of its data{how} can hold (truncated, or a header that lies)")


def library_error(path, what: str, error: Exception) -> VolumeFormatError:
    """A library's refusal of a file, as one :class:`VolumeFormatError` naming it."""
    return VolumeFormatError(f"{path}: unreadable {what}: {type(error).__name__}: {error}")
