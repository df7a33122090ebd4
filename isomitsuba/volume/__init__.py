"""Volumes: the :class:`Volume` type and one reader per file format."""

from .volume import Volume
from .readers import read_volume, READERS

__all__ = ["Volume", "read_volume", "READERS"]
