"""Scenes of the study: cameras and placements shared by the scripts and the tests.

Conventions: world space is Mitsuba's; a perspective sensor looks down its local +z, its
local +x is the image's left and +y the image's top.
"""

from __future__ import annotations

import numpy as np


def project(mi, sensor, point):
    """Pixel ``(x, y)`` (continuous, origin at the top left corner) of the world
    ``point`` for a perspective ``sensor``."""
    params = mi.traverse(sensor)
    to_world = np.array(params["to_world"].matrix)[..., 0]
    q = np.linalg.inv(to_world) @ np.append(point, 1.0)
    w, h = (int(v) for v in sensor.film().size())
    tan = np.tan(np.radians(float(params["x_fov"][0])) / 2)
    x = w / 2 - w / 2 * (q[0] / q[2]) / tan
    y = h / 2 - w / 2 * (q[1] / q[2]) / tan
    return x, y
