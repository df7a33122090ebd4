"""Volumes: the :class:`Volume` type, one reader per file format, and the registry.

Formats (see ``docs/volumes.md``): VolPack ``.den``, Mitsuba ``.vol``, NumPy ``.npy``,
raw dumps, and -- with their optional extras -- NRRD (``isomitsuba[nrrd]``), NIfTI
(``isomitsuba[nifti]``) and DICOM series (``isomitsuba[dicom]``). The optional
libraries are imported only when such a file is read.
"""

from .volume import Volume, check_fits, memory_available
from .readers import FORMATS, OPTIONS, READERS, MissingReaderError, format_of, read_volume

__all__ = ["Volume", "check_fits", "memory_available", "read_volume", "format_of", "READERS", "FORMATS",
           "OPTIONS", "MissingReaderError"]
