"""Pinhole camera: framing, orbit/zoom/pan, pixel rays and projection (numpy)."""

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = ["Camera"]


def _vec3(x) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(3)
    return a


def _normalize(a: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(a)
    if n == 0.0:
        raise ValueError("cannot normalise a zero vector")
    return a / n


@dataclass
class Camera:
    """Pinhole camera; y is up. Angles in degrees.

    ``position`` is the eye, ``target`` the look-at point (the orbit centre),
    ``fov_y`` the full vertical field of view.
    """

    position: Sequence[float] = (0.0, 0.0, 3.0)
    target: Sequence[float] = (0.0, 0.0, 0.0)
    up: Sequence[float] = (0.0, 1.0, 0.0)
    fov_y: float = 45.0
    near: float = 1e-3

    def __post_init__(self) -> None:
        self.position = _vec3(self.position)
        self.target = _vec3(self.target)
        self.up = _vec3(self.up)
        self.fov_y = float(self.fov_y)
        if np.allclose(self.position, self.target):
            raise ValueError("camera position and target coincide")

    # -- frame ---------------------------------------------------------------
    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(forward, right, up) unit vectors of the view."""
        f = _normalize(self.target - self.position)
        r = np.cross(f, self.up)
        if np.linalg.norm(r) < 1e-9:  # looking along up: pick any right vector
            alt = np.array([1.0, 0.0, 0.0]) if abs(f[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
            r = np.cross(f, alt)
        r = _normalize(r)
        u = np.cross(r, f)
        return f, r, u

    @property
    def distance(self) -> float:
        return float(np.linalg.norm(self.position - self.target))

    def tan_half_fov(self, aspect: float) -> tuple[float, float]:
        ty = math.tan(math.radians(self.fov_y) * 0.5)
        return ty * aspect, ty

    # -- motion --------------------------------------------------------------
    def look_at(self, target, position=None, up=None) -> "Camera":
        self.target = _vec3(target)
        if position is not None:
            self.position = _vec3(position)
        if up is not None:
            self.up = _vec3(up)
        return self

    def orbit(self, yaw_deg: float, pitch_deg: float) -> "Camera":
        """Rotate the eye about the target: yaw about world up, pitch about the
        view's right axis (positive pitch raises the eye). Pitch is clamped
        so the eye never passes over a pole. Mutates and returns self."""
        off = self.position - self.target
        dist = np.linalg.norm(off)
        upw = _normalize(self.up)
        # spherical coordinates relative to up
        elev = math.asin(float(np.clip(np.dot(off, upw) / dist, -1.0, 1.0)))
        elev = float(np.clip(elev + math.radians(pitch_deg), -math.radians(89.0), math.radians(89.0)))
        horiz = off - np.dot(off, upw) * upw
        if np.linalg.norm(horiz) < 1e-12:
            horiz = self.basis()[1]
        horiz = _normalize(horiz)
        yaw = math.radians(yaw_deg)
        # rotate horiz about up by yaw (Rodrigues, horiz is perpendicular to up)
        side = np.cross(upw, horiz)
        horiz = math.cos(yaw) * horiz + math.sin(yaw) * side
        self.position = self.target + dist * (math.cos(elev) * horiz + math.sin(elev) * upw)
        return self

    def zoom(self, factor: float) -> "Camera":
        """Move the eye toward the target: the distance is divided by factor
        (factor > 1 zooms in). Mutates and returns self."""
        if factor <= 0:
            raise ValueError("zoom factor must be positive")
        self.position = self.target + (self.position - self.target) / float(factor)
        return self

    def pan(self, dx: float, dy: float) -> "Camera":
        """Translate eye and target along the view's right/up axes (world units)."""
        _, r, u = self.basis()
        d = dx * r + dy * u
        self.position = self.position + d
        self.target = self.target + d
        return self

    def copy(self) -> "Camera":
        return Camera(self.position.copy(), self.target.copy(), self.up.copy(), self.fov_y, self.near)

    @classmethod
    def framing(
        cls,
        bounds_min,
        bounds_max,
        *,
        direction=(0.55, 0.4, 1.0),
        fov_y: float = 40.0,
        aspect: float = 4.0 / 3.0,
        margin: float = 1.15,
        up=(0.0, 1.0, 0.0),
    ) -> "Camera":
        """A camera looking at the box centre from `direction` (eye relative to
        centre), far enough that the box's bounding sphere fits the narrower
        field of view with `margin`."""
        lo, hi = _vec3(bounds_min), _vec3(bounds_max)
        centre = 0.5 * (lo + hi)
        radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
        tx, ty = math.tan(math.radians(fov_y) * 0.5) * aspect, math.tan(math.radians(fov_y) * 0.5)
        half = math.atan(min(tx, ty))
        dist = margin * radius / math.sin(half)
        d = _normalize(_vec3(direction))
        return cls(centre + dist * d, centre, up, fov_y, near=max(1e-4, 1e-4 * dist))

    # -- rays ----------------------------------------------------------------
    def pixel_rays(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """World ray origins (H, W, 3) and directions (H, W, 3) through pixel
        centres, row 0 the top. Directions have unit forward component, so the
        ray parameter is the view depth (same convention as the renderer)."""
        f, r, u = self.basis()
        tx, ty = self.tan_half_fov(width / height)
        xs = (2.0 * (np.arange(width) + 0.5) / width - 1.0) * tx
        ys = (2.0 * (np.arange(height) + 0.5) / height - 1.0) * ty
        ys = ys[::-1]  # row 0 is the top
        d = f[None, None, :] + xs[None, :, None] * r[None, None, :] + ys[:, None, None] * u[None, None, :]
        o = np.broadcast_to(self.position, d.shape).copy()
        return o, d

    def ray_through(self, u01: float, v01: float, aspect: float) -> np.ndarray:
        """World direction (unit forward component) through normalised image
        coordinates u, v in [0, 1] with v = 0 the bottom (GGUI cursor)."""
        f, r, u = self.basis()
        tx, ty = self.tan_half_fov(aspect)
        return f + (2.0 * u01 - 1.0) * tx * r + (2.0 * v01 - 1.0) * ty * u

    def project(self, points: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Pixel coordinates (x to the right, y down from the top, continuous,
        pixel centres at +0.5) and view depth of world points."""
        f, r, u = self.basis()
        tx, ty = self.tan_half_fov(width / height)
        d = np.asarray(points, dtype=np.float64) - self.position
        z = d @ f
        sx = (d @ r) / z / tx
        sy = (d @ u) / z / ty
        px = (sx + 1.0) * 0.5 * width
        py = (1.0 - (sy + 1.0) * 0.5) * height
        return px, py, z
