"""Orbit / pan / zoom camera of the viewer, producing Mitsuba sensor ``to_world`` matrices.

Conventions: world units throughout; angles in radians; a turntable around the world
axis ``up`` (the one of +-X, +-Y, +-Z closest to the scene camera's up vector), so the
horizon stays level. Matrices follow Mitsuba's ``look_at``: columns (left, up, forward,
origin), the camera looking along its local +Z. Mouse deltas are in CSS pixels.
"""

from __future__ import annotations

import numpy as np

ORBIT_RATE = 0.01          # radians per pixel of drag
PAN_RATE = 0.0015          # distances to the target per pixel of drag
ZOOM_RATE = 0.0015         # log-distance per wheel unit (one notch is ~100 units)
MAX_ELEVATION = np.radians(89.0)


def look_at(origin, target, up) -> np.ndarray:
    """Mitsuba's ``ScalarTransform4f().look_at(origin, target, up)`` as a float64 4x4."""
    origin, target, up = (np.asarray(v, dtype=np.float64) for v in (origin, target, up))
    forward = target - origin
    forward /= np.linalg.norm(forward)
    left = np.cross(up, forward)
    left /= np.linalg.norm(left)
    new_up = np.cross(forward, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, forward, origin
    return m


class OrbitCamera:
    """A camera orbiting ``target`` at ``distance``, ``azimuth`` around and ``elevation``
    above the plane normal to the world axis ``up``."""

    def __init__(self, to_world: np.ndarray, center):
        """Start from a sensor's ``to_world`` (4x4) looking at the scene around ``center``
        (e.g. the centre of its bounding box): the target is the point of the view axis
        closest to ``center``."""
        m = np.asarray(to_world, dtype=np.float64)
        origin, forward, cam_up = m[:3, 3], m[:3, 2], m[:3, 1]
        forward = forward / np.linalg.norm(forward)
        axis = int(np.argmax(np.abs(cam_up)))
        self.up = np.zeros(3)
        self.up[axis] = np.sign(cam_up[axis])
        depth = max(float(np.dot(np.asarray(center, dtype=np.float64) - origin, forward)),
                    1e-3 * (1 + np.linalg.norm(origin)))
        self.target = origin + depth * forward
        self.distance = depth
        # A reference direction in the turntable plane, for the azimuth
        ref = np.roll(self.up, 1)
        self._e1 = ref - np.dot(ref, self.up) * self.up
        self._e1 /= np.linalg.norm(self._e1)
        self._e2 = np.cross(self.up, self._e1)
        back = -forward
        self.elevation = float(np.arcsin(np.clip(np.dot(back, self.up), -1, 1)))
        self.elevation = float(np.clip(self.elevation, -MAX_ELEVATION, MAX_ELEVATION))
        self.azimuth = float(np.arctan2(np.dot(back, self._e2), np.dot(back, self._e1)))

    # ------------------------------------------------------------ state
    def origin(self) -> np.ndarray:
        ce = np.cos(self.elevation)
        back = (ce * np.cos(self.azimuth) * self._e1 + ce * np.sin(self.azimuth) * self._e2
                + np.sin(self.elevation) * self.up)
        return self.target + self.distance * back

    def to_world(self) -> np.ndarray:
        """The sensor's ``to_world``, float64 4x4."""
        return look_at(self.origin(), self.target, self.up)

    # ------------------------------------------------------------ gestures
    def orbit(self, dx: float, dy: float):
        """Drag by (dx, dy) pixels: right turns the scene right, down tilts it down."""
        self.azimuth -= ORBIT_RATE * dx
        self.elevation = float(np.clip(self.elevation + ORBIT_RATE * dy,
                                       -MAX_ELEVATION, MAX_ELEVATION))

    def pan(self, dx: float, dy: float):
        """Move the target (and camera) in the image plane, the scene following the drag."""
        m = self.to_world()
        left, up = m[:3, 0], m[:3, 1]
        self.target = self.target + PAN_RATE * self.distance * (dx * left + dy * up)

    def zoom(self, amount: float):
        """Wheel ``amount`` (positive: away from the target) scales the distance."""
        self.distance *= float(np.exp(ZOOM_RATE * np.clip(amount, -1000, 1000)))
