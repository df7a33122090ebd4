"""Fuzz targets of every volume reader (hypothesis): hostile files must fail cleanly.

Each target starts from a small valid file written by the format's own writer and
mutates it: bit flips, truncation, bytes overwritten or inserted, header fields
overwritten with extreme integers (0, -1, 2^31, ...), numbers in text headers
replaced (``2147483648``, ``nan``, ``1e308``), or the whole file replaced by random
bytes. For every mutant, ``read_volume`` must

- return a :class:`Volume` or raise an :class:`IsoError` (``FileNotFoundError``
  allowed too), nothing else: no other exception type, no crash;
- finish within :data:`HANG_S` seconds (a hang is a failure, not a slow test);
- allocate (``tracemalloc`` peak) no more than :data:`ALLOC_FACTOR` times the input
  size plus :data:`ALLOC_SLACK` -- for gzip-compressed targets, times the deflate
  bound :data:`DEFLATE_RATIO` as well -- and return samples of at most 4 bytes (float32)
  per input byte plus a constant.

``tests/test_fuzz_readers.py`` runs :data:`EXAMPLES` derandomized examples per target (a
few seconds in all); ``scripts/fuzz_readers.py`` runs the same targets longer, at random.
Needs ``hypothesis`` (the ``dev`` extra).
"""

from __future__ import annotations

import importlib
import logging
import os
import re
import signal
import struct
import tracemalloc
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ..errors import IsoError
from ..volume import Volume, read_volume

EXAMPLES = 100           # per target in the default suite
DEADLINE_MS = 1000       # hypothesis deadline per example (tracemalloc slows things)
HANG_S = 10.0            # wall-clock alarm per read
ALLOC_FACTOR = 16        # peak allocation <= factor * input size + slack
ALLOC_SLACK = 4 << 20
DEFLATE_RATIO = 1032     # the most deflate can expand its input
EXTREME_INTS = [0, 1, -1, 2, 255, 256, 32767, -32768, 65535, 2**31 - 1, -2**31, 2**31,
                2**32 - 1, 2**40, 2**63 - 1]
EXTREME_TEXT = [b"0", b"-1", b"1", b"2147483648", b"4294967296", b"99999999999999999999",
                b"nan", b"inf", b"-inf", b"1e308", b"", b" ", b"none", b"\\"]
FIELD_CODES = ["<h", ">h", "<H", "<i", ">i", "<I", "<q", "<f", "<d"]


@dataclass
class Target:
    """A seed file to mutate, where to write it, and how to read the result."""

    name: str
    seed: bytes
    header_len: int                  # mutations of header fields land in [0, header_len)
    filename: str
    compressed: bool = False
    options: dict = field(default_factory=dict)
    setup: object = None             # setup(workdir) -> folder to read (DICOM) or None
                                     # (read the file), after writing companion files
    seeds: tuple = ()                # alternative seeds (the "sniff" target)
    shape: tuple = (5, 4, 3)         # the seed's volume (X, Y, Z)


# ------------------------------------------------------------------ seed files
def _ramp(dtype=np.uint8, nz=3, ny=4, nx=5):
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    return ((10 * k + 3 * j + i) % 100).astype(dtype)


def _bytes_of(write, suffix: str, workdir: Path) -> bytes:
    path = workdir / f"seed{suffix}"
    write(path)
    out = path.read_bytes()
    path.unlink()
    return out


def build_targets(workdir: str | os.PathLike) -> dict[str, Target]:
    """Every fuzz target, its seed written by the format's own writer in ``workdir``."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    from ..volume.den import write_den
    from ..volume.raw import write_raw
    from ..volume.vol import write_vol
    data = _ramp()
    t = {}
    t["den"] = Target("den", _bytes_of(lambda p: write_den(p, data), ".den", workdir), 62,
                      "f.den")
    t["vol"] = Target("vol", _bytes_of(lambda p: write_vol(p, Volume(data)), ".vol",
                                       workdir), 48, "f.vol")
    t["npy"] = Target("npy", _bytes_of(lambda p: np.save(p, data.astype("<i2")), ".npy",
                                       workdir), 128, "f.npy")
    t["raw"] = Target("raw", _bytes_of(lambda p: write_raw(p, data.astype("<u2")), ".raw",
                                       workdir), 0, "f_5x4x3_uint16.raw")
    t["raw-explicit"] = Target("raw-explicit", t["raw"].seed, 0, "f.bin",
                               options=dict(dims=(5, 4, 3), dtype="int16",
                                            byteorder=">"))
    try:
        import nrrd
    except ImportError:
        nrrd = None
    if nrrd is not None:
        lps = {"space": "left-posterior-superior", "space origin": np.array([1.0, 2, 3]),
               "space directions": np.array([[0.5, 0, 0], [0, 0.5, 0.1], [0, 0, 2.0]])}
        for enc in ("raw", "gzip", "ascii"):
            seed = _bytes_of(lambda p: nrrd.write(str(p), data.astype("<i2"),
                                                  {"encoding": enc, **lps},
                                                  index_order="C"), ".nrrd", workdir)
            t[f"nrrd-{enc}"] = Target(f"nrrd-{enc}", seed, seed.index(b"\n\n") + 2,
                                      "f.nrrd", compressed=enc == "gzip")
        seed = _bytes_of(lambda p: nrrd.write(str(p), np.stack([data, data], -1),
                                              {"kinds": ["vector", "domain", "domain",
                                                         "domain"], "encoding": "raw"},
                                              index_order="C"), ".nrrd", workdir)
        t["nrrd-channels"] = Target("nrrd-channels", seed, seed.index(b"\n\n") + 2,
                                    "f.nrrd", options=dict(channel=1))
    try:
        import nibabel as nib
    except ImportError:
        nib = None
    if nib is not None:
        affine = np.array([[0, -0.8, 0, 10], [1.2, 0, 0, -5], [0, 0, 2, 3], [0, 0, 0, 1.0]])
        img = nib.Nifti1Image(data.transpose(2, 1, 0).astype(np.int16), affine)
        img.header.set_slope_inter(0.5, 1.0)
        t["nifti"] = Target("nifti", img.to_bytes(), 352, "f.nii")
        t["nifti2"] = Target("nifti2", nib.Nifti2Image(data.transpose(2, 1, 0),
                                                       affine).to_bytes(), 544, "f.nii")
        t["nifti-gz"] = Target("nifti-gz", _bytes_of(lambda p: nib.save(img, str(p)),
                                                     ".nii.gz", workdir), 24, "f.nii.gz",
                               compressed=True)
    try:
        import pydicom  # noqa: F401
    except ImportError:
        pydicom = None
    if pydicom is not None:
        from ..volume.dicom import write_dicom_series
        series = workdir / "dicom-seed"
        paths = write_dicom_series(series, data.astype(np.int16), spacing=(0.5, 0.7, 1.5),
                                   slope=2, intercept=-4)
        others = {p.name: p.read_bytes() for p in paths[:-1]}

        def setup(folder, others=others):
            folder.mkdir(parents=True, exist_ok=True)
            for name, blob in others.items():
                (folder / name).write_bytes(blob)
            return folder

        seed = paths[-1].read_bytes()
        t["dicom"] = Target("dicom", seed, len(seed) - data[0].nbytes, "series/last.dcm",
                            setup=setup)
    t.update(_library_targets(workdir, data))
    # Content sniffing: any seed, under a name that says nothing
    sniffable = ("den", "vol", "npy", "nrrd-raw", "nifti", "nifti2", "hdf5", "tiff",
                 "metaimage")
    t["sniff"] = Target("sniff", t["npy"].seed, 128, "f.dat",
                        seeds=tuple(t[n].seed for n in sniffable if n in t))
    return t


def _companion(files: dict):
    """A ``setup`` that writes fixed companion files (a data file beside a header)."""
    def setup(folder):
        folder.mkdir(parents=True, exist_ok=True)
        for name, blob in files.items():
            (folder / name).write_bytes(blob)
        return None
    return setup


def _optional(module: str):
    """The module, or None where its library is not installed."""
    try:
        return importlib.import_module(module)
    except ImportError:
        return None


def _mosaic_seed(nib) -> bytes | None:
    """nibabel's Siemens DWI mosaic (48 tiles of 128 x 128, CSA header), if shipped."""
    import gzip
    import io
    source = Path(nib.__file__).parent / "nicom" / "tests" / "data" / \
        "siemens_dwi_1000.dcm.gz"
    pydicom = _optional("pydicom")
    if pydicom is None or not source.exists():
        return None
    ds = pydicom.dcmread(gzip.open(source))
    ds.PixelData = (np.arange(896 * 896, dtype=np.uint16) % 4096).tobytes()
    out = io.BytesIO()
    ds.save_as(out)
    return out.getvalue()


def _library_targets(workdir: Path, data: np.ndarray) -> dict[str, Target]:
    """Targets of the readers of issue 14 (.npz, HDF5, TIFF, MetaImage, nibabel's MGH /
    Analyze), each only where its library is installed."""
    t = {}
    npz = {"plain": np.savez, "compressed": np.savez_compressed}
    for kind, save in npz.items():
        name = "npz" if kind == "plain" else "npz-compressed"
        t[name] = Target(name, _bytes_of(lambda p: save(p, v=data.astype("<i2")), ".npz",
                                         workdir), 160, "f.npz",
                         compressed=kind == "compressed")
    h5py = _optional("h5py")
    if h5py is not None:
        def write_h5(p):
            with h5py.File(p, "w") as f:
                f.create_dataset("v", data=data.astype("<i2")).attrs["spacing"] = (1, 2, 3)
        t["hdf5"] = Target("hdf5", _bytes_of(write_h5, ".h5", workdir), 2048, "f.h5")
    tifffile = _optional("tifffile")
    if tifffile is not None:
        t["tiff"] = Target("tiff", _bytes_of(
            lambda p: tifffile.imwrite(p, data, photometric="minisblack"), ".tif",
            workdir), 256, "f.tif")
        t["tiff-imagej"] = Target("tiff-imagej", _bytes_of(
            lambda p: tifffile.imwrite(p, data.astype("<u2"), imagej=True,
                                       resolution=(2.0, 4.0),
                                       metadata={"spacing": 2.5, "axes": "ZYX"}),
            ".tif", workdir), 512, "f.tif")
    sitk = _optional("SimpleITK")
    if sitk is not None:
        img = sitk.GetImageFromArray(data.astype(np.int16))
        img.SetSpacing((0.5, 0.6, 2.0))
        t["metaimage"] = Target("metaimage", _bytes_of(
            lambda p: sitk.WriteImage(img, str(p)), ".mha", workdir), 400, "f.mha")
        sitk.WriteImage(img, str(workdir / "seed.mhd"))
        header = (workdir / "seed.mhd").read_bytes()
        raw = (workdir / "seed.raw").read_bytes()
        t["metaimage-mhd"] = Target("metaimage-mhd", header, len(header), "seed.mhd",
                                    setup=_companion({"seed.raw": raw}))
    nib = _optional("nibabel")
    if nib is not None:
        affine = np.array([[0, -0.8, 0, 10], [1.2, 0, 0, -5], [0, 0, 2, 3], [0, 0, 0, 1.0]])
        mgh = nib.MGHImage(data.transpose(2, 1, 0).astype(np.float32), affine)
        t["mgh"] = Target("mgh", _bytes_of(lambda p: nib.save(mgh, str(p)), ".mgh",
                                           workdir), 284, "f.mgh")
        t["mgz"] = Target("mgz", _bytes_of(lambda p: nib.save(mgh, str(p)), ".mgz",
                                           workdir), 24, "f.mgz", compressed=True)
        analyze = nib.AnalyzeImage(data.transpose(2, 1, 0).astype(np.int16), affine)
        nib.save(analyze, str(workdir / "seed.hdr"))
        t["analyze"] = Target("analyze", (workdir / "seed.hdr").read_bytes(), 348,
                              "seed.hdr", setup=_companion(
                                  {"seed.img": (workdir / "seed.img").read_bytes()}))
        mosaic = _mosaic_seed(nib)
        if mosaic is not None:
            t["dicom-mosaic"] = Target("dicom-mosaic", mosaic, len(mosaic) - 896 * 896 * 2,
                                       "mosaic.dcm", shape=(128, 128, 48))
    return t


# ------------------------------------------------------------------ mutations
@st.composite
def mutants(draw, target: Target) -> bytes:
    """A mutated copy of the target's seed (or of one of its alternative seeds)."""
    seed = draw(st.sampled_from(target.seeds)) if target.seeds else target.seed
    if draw(st.integers(0, 19)) == 0:  # 5 %: random bytes, no structure
        return draw(st.binary(max_size=2 * len(seed)))
    data = bytearray(seed)
    n_ops = draw(st.integers(1, 4))
    for _ in range(n_ops):
        op = draw(st.sampled_from(["flip", "truncate", "field", "text", "overwrite",
                                   "insert", "delete"]))
        size = len(data)
        head = max(1, min(size, target.header_len or size))
        if op == "flip" and size:
            pos = draw(st.integers(0, head - 1) if draw(st.booleans())
                       else st.integers(0, size - 1))
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "truncate":
            del data[draw(st.integers(0, size)):]
        elif op == "field" and size:
            code = draw(st.sampled_from(FIELD_CODES))
            value = draw(st.sampled_from(EXTREME_INTS))
            try:
                packed = struct.pack(code, value)
            except struct.error:
                packed = struct.pack(code[0] + "q", value)[:struct.calcsize(code)]
            pos = draw(st.integers(0, head - 1))
            data[pos:pos + len(packed)] = packed
        elif op == "text":
            runs = [m.span() for m in re.finditer(rb"-?\d+(\.\d+)?", bytes(data[:head]))]
            if runs:
                a, b = draw(st.sampled_from(runs))
                data[a:b] = draw(st.sampled_from(EXTREME_TEXT))
        elif op == "overwrite" and size:
            pos = draw(st.integers(0, size - 1))
            blob = draw(st.binary(min_size=1, max_size=16))
            data[pos:pos + len(blob)] = blob
        elif op == "insert":
            pos = draw(st.integers(0, size))
            data[pos:pos] = draw(st.binary(min_size=1, max_size=64))
        elif op == "delete" and size:
            pos = draw(st.integers(0, size - 1))
            del data[pos:pos + draw(st.integers(1, 64))]
    return bytes(data)


# ------------------------------------------------------------------ one check
class Hang(Exception):
    """A read ran past HANG_S."""


def _alarm(signum, frame):
    raise Hang(f"read_volume ran longer than {HANG_S} s")


def check_mutant(target: Target, workdir: Path, blob: bytes) -> None:
    """Write ``blob`` as the target's file, read it, assert the contract (module doc)."""
    path = workdir / target.filename
    path.parent.mkdir(parents=True, exist_ok=True)
    read_path = (target.setup(path.parent) or path) if target.setup else path
    path.write_bytes(blob)
    inputs = sum(p.stat().st_size for p in path.parent.iterdir() if p.is_file()) \
        if target.setup else len(blob)
    budget = ALLOC_FACTOR * inputs * (DEFLATE_RATIO if target.compressed else 1) \
        + ALLOC_SLACK

    logging.getLogger("nibabel").setLevel(logging.CRITICAL)  # it logs every header fix
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, HANG_S)
    tracemalloc.start()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = read_volume(read_path, **target.options)
    except (IsoError, FileNotFoundError) as e:
        result = e
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert peak <= budget, (
        f"{target.name}: reading a {inputs}-byte input allocated {peak} bytes at peak, "
        f"more than the budget of {budget}; result: {result!r}")
    if isinstance(result, Volume):
        limit = 4 * inputs * (DEFLATE_RATIO if target.compressed else 1) + 4096
        assert result.data.nbytes <= limit, (
            f"{target.name}: {result.data.nbytes} bytes of samples from {inputs} bytes "
            f"of input (limit {limit})")
        assert result.data.dtype == np.float32 and np.isfinite(result.data).all()


def fuzz(target: Target, workdir: Path, examples: int, *, derandomize: bool = True,
         deadline_ms: int | None = DEADLINE_MS) -> None:
    """Run ``examples`` mutants of ``target`` through :func:`check_mutant`."""
    @settings(max_examples=examples, deadline=deadline_ms, database=None,
              derandomize=derandomize, print_blob=True,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                     HealthCheck.large_base_example])
    @given(blob=mutants(target))
    def run(blob):
        check_mutant(target, workdir, blob)

    run()



# Every target's name (build_targets leaves out those whose library is missing)
TARGETS = ["den", "vol", "npy", "raw", "raw-explicit", "nrrd-raw", "nrrd-gzip",
           "nrrd-ascii", "nrrd-channels", "nifti", "nifti2", "nifti-gz", "dicom",
           "npz", "npz-compressed", "hdf5", "tiff", "tiff-imagej", "metaimage",
           "metaimage-mhd", "mgh", "mgz", "analyze", "dicom-mosaic", "sniff"]
