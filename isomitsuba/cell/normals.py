"""Compatibility re-exports: the normal estimators moved to :mod:`isomitsuba.normals`."""

from ..normals.exact import exact_gradient  # noqa: F401
from ..normals.grid import interpolated_gradient, vertex_gradients  # noqa: F401
from ..normals.smooth import virtual_voxel_gradient  # noqa: F401
