"""DICOM series in real-world folders (issue 14): one series chosen by
SeriesInstanceUID while other series' files (JPEG 2000 ones included) are ignored,
nested export trees searched, several series listed, Siemens MOSAIC images un-tiled
(or refused with the reason).
Uses pydicom's and nibabel's shipped test files where present."""

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from isomitsuba.errors import VolumeDataError, VolumeFormatError
from isomitsuba.volume import read_volume

pydicom = pytest.importorskip("pydicom")
from isomitsuba.volume.dicom import write_dicom_series  # noqa: E402


def ramp(nz=4, ny=5, nx=6):
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    return (100 * k + 10 * j + i).astype(np.int16)


def shipped(name: str) -> Path:
    from pydicom.data import get_testdata_file
    path = get_testdata_file(name)
    if path is None:
        pytest.skip(f"pydicom's test file {name} is not installed")
    return Path(path)


def test01_other_series_compressed_files_ignored(tmp_path):
    """A JPEG 2000 file and a JPEG one of other series in the folder: reading one
    file of ours reads our series; the folder alone lists all three series."""
    paths = write_dicom_series(tmp_path, ramp(), series_uid="1.2.3.4")
    for name in ("JPEG2000.dcm", "MR_small_jp2klossless.dcm"):
        shutil.copy(shipped(name), tmp_path / name)
    v = read_volume(paths[2])
    np.testing.assert_array_equal(v.data, ramp())
    assert v.source_dtype == "int16"                  # what `info` prints as the type
    with pytest.raises(VolumeDataError) as e:
        read_volume(tmp_path)
    message = str(e.value)
    assert "folder holds 3 DICOM series" in message and "1.2.3.4: 4 files" in message
    assert "give one file of the series you want" in message
    assert str(tmp_path / "JPEG2000.dcm") in message          # a file of each series
    # Reading the compressed one itself says what is wrong with it
    with pytest.raises(VolumeFormatError, match=r"JPEG2000\.dcm: DICOM transfer syntax "
                                                r"1\.2\.840\.10008\.1\.2\.4\.91 .* not "
                                                r"supported"):
        read_volume(tmp_path / "JPEG2000.dcm")


def test02_pydicoms_own_folder(tmp_path):
    """pydicom's test folder (86 files: many series, compressed, deflated, odd):
    CT_small.dcm is refused for what it is -- a single slice -- not for its
    neighbours."""
    with pytest.raises(VolumeDataError, match=r"CT_small\.dcm: DICOM series has 1 slice: "
                                              r"expected at least 2"):
        read_volume(shipped("CT_small.dcm"))


def test03_nested_export_tree(tmp_path):
    """patient/study/series/...: the folder tree is searched; two series in
    sub-folders are listed; a tree without images says it looked deeper."""
    root = tmp_path / "export"
    write_dicom_series(root / "PAT1" / "STUDY1" / "SER1", ramp(), series_uid="1.2.5")
    (root / "DICOMDIR").write_bytes(b"not an image")
    v = read_volume(root)
    np.testing.assert_array_equal(v.data, ramp())
    write_dicom_series(root / "PAT1" / "STUDY1" / "SER2", ramp(nz=3), series_uid="1.2.6")
    with pytest.raises(VolumeDataError, match=r"holds 2 DICOM series \(1\.2\.5: 4 files, "
                                              r"1\.2\.6: 3 files\).*SER2"):
        read_volume(root)
    assert read_volume(root / "PAT1" / "STUDY1" / "SER2").shape_xyz == (6, 5, 3)
    (tmp_path / "empty" / "a" / "b").mkdir(parents=True)
    (tmp_path / "empty" / "a" / "b" / "notes.txt").write_text("x")
    with pytest.raises(VolumeFormatError, match=r"no DICOM image slices found among 1 "
                                                r"files \(searched the folder and its "
                                                r"sub-folders\)"):
        read_volume(tmp_path / "empty")


def test04_unreadable_neighbour_named_when_it_matters(tmp_path):
    """A corrupt file beside a series is skipped; if the series then fails (here: a
    gap where that file was a slice), the error names the skipped file."""
    paths = write_dicom_series(tmp_path, ramp(nz=5))
    paths[2].write_bytes(paths[2].read_bytes()[:200])      # a slice, cut short
    with pytest.raises(VolumeDataError, match=r"not evenly spaced.*1 other file\(s\) could "
                                              r"not be read and were skipped, e\.g\. .*"
                                              r"slice0002\.dcm"):
        read_volume(paths[0])


def test05_mosaic_tag_without_csa_refused(tmp_path):
    """A slice marked MOSAIC without Siemens' CSA header: in a series, named as the
    odd one out; alone, refused with nibabel's reason (it cannot be un-tiled)."""
    pytest.importorskip("nibabel")
    paths = write_dicom_series(tmp_path, ramp())
    ds = pydicom.dcmread(paths[1])
    ds.ImageType = ["ORIGINAL", "PRIMARY", "M", "MOSAIC"]
    ds.save_as(paths[1])
    with pytest.raises(VolumeDataError, match=r"series of 4 files, 1 of them Siemens "
                                              r"MOSAIC images .*give one file, e\.g\. "
                                              r".*slice0001\.dcm"):
        read_volume(tmp_path)
    with pytest.raises(VolumeFormatError, match=r"slice0001\.dcm: unreadable Siemens MOSAIC "
                                                r"image \(tile count unknown; not un-tiled\): "
                                                r"ValueError: nibabel does not see a MOSAIC"):
        read_volume(paths[1])


def _siemens_mosaic(tmp_path) -> Path:
    """nibabel's Siemens DWI mosaic (48 tiles of 128 x 128 in 896 x 896, CSA header),
    its zeroed pixel data replaced by a pattern that names each tile: the value of
    pixel (r, c) of tile t is 80 t + 10 (r % 4) + (c % 10) (12 bits: BitsStored)."""
    import gzip
    nib = pytest.importorskip("nibabel")
    source = Path(os.path.dirname(nib.__file__)) / "nicom" / "tests" / "data" / \
        "siemens_dwi_1000.dcm.gz"
    if not source.exists():
        pytest.skip("nibabel's siemens_dwi_1000.dcm.gz is not installed")
    ds = pydicom.dcmread(gzip.open(source))
    mosaic = np.zeros((896, 896), np.uint16)
    r, c = np.mgrid[0:128, 0:128]
    for t in range(48):
        row, col = divmod(t, 7)
        mosaic[128 * row:128 * (row + 1), 128 * col:128 * (col + 1)] = \
            80 * t + 10 * (r % 4) + c % 10
    ds.PixelData = mosaic.tobytes()
    path = tmp_path / "dwi.dcm"
    ds.save_as(path)
    return path


def test06_mosaic_untiled(tmp_path):
    """Each tile becomes one slice, in tile order, rows along grid Y and columns
    along X; the geometry is nibabel's (CSA slice normal, corrected position) in RAS."""
    nib = pytest.importorskip("nibabel")
    from nibabel.nicom import dicomwrappers
    path = _siemens_mosaic(tmp_path)
    v = read_volume(path)
    assert v.shape_xyz == (128, 128, 48) and v.frame == "RAS"
    r, c = np.mgrid[0:128, 0:128]
    for t in (0, 1, 7, 47):
        np.testing.assert_array_equal(v.data[t], 80 * t + 10 * (r % 4) + c % 10)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w = dicomwrappers.wrapper_from_data(pydicom.dcmread(path))
    # Node (x = column, y = row, z = slice) sits where nibabel puts voxel (row, col, z)
    lps = w.affine @ [5, 3, 7, 1]                       # row 5, column 3, slice 7
    np.testing.assert_allclose(v.grid_to_object() @ [3, 5, 7, 1],
                               [-lps[0], -lps[1], lps[2], 1], atol=1e-9)
    # Slices 3 mm apart along the CSA normal, pixels 1.797 mm
    assert v.spacing == pytest.approx((1.796875, 1.796875, 3.0), rel=1e-5)


def test07_mosaic_series_and_broken_mosaic(tmp_path):
    path = _siemens_mosaic(tmp_path)
    shutil.copy(path, tmp_path / "dwi2.dcm")
    with pytest.raises(VolumeDataError, match=r"2 of them Siemens MOSAIC images \(each a "
                                              r"whole volume.*give one file"):
        read_volume(tmp_path)
    assert read_volume(tmp_path / "dwi2.dcm").shape_xyz == (128, 128, 48)
    nib = pytest.importorskip("nibabel")
    broken = Path(os.path.dirname(nib.__file__)) / "tests" / "data" / "0.dcm"
    if broken.exists():   # 48 tiles in 256 x 256: tiles of 36.57 pixels, nibabel refuses
        with pytest.raises(VolumeFormatError, match=r"0\.dcm: unreadable Siemens MOSAIC "
                                                    r"image \(48 tiles; not un-tiled\)"):
            read_volume(broken)
