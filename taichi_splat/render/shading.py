"""Lights, shading parameters, and the Blinn-Phong model both rasterisers use."""

from dataclasses import dataclass
from typing import Sequence

import taichi as ti

__all__ = ["Light", "Shading", "DEFAULT_LIGHTS"]


@dataclass
class Light:
    """Directional light. `direction` points from the surface toward the light
    (world space, need not be unit); `color` is its RGB intensity."""

    direction: Sequence[float] = (-0.4, 0.8, 0.6)
    color: Sequence[float] = (0.85, 0.85, 0.85)


DEFAULT_LIGHTS = (
    Light((-0.45, 0.85, 0.55), (0.85, 0.84, 0.80)),
    Light((0.6, 0.25, -0.5), (0.25, 0.27, 0.32)),
)


@dataclass
class Shading:
    """Material and scene parameters shared by both renderers."""

    ambient: float = 0.22
    specular: float = 0.25
    shininess: float = 40.0
    background: Sequence[float] = (0.93, 0.94, 0.96)
    ground_y: float | None = None
    checker_size: float = 0.25
    ground_colors: tuple = ((0.78, 0.78, 0.80), (0.55, 0.56, 0.60))
    ground_fade: float = 30.0  # view distance (world units) over which the ground fades into the background
    default_interior: Sequence[float] = (0.85, 0.25, 0.2)


@ti.data_oriented
class BlinnPhong:
    """Mixin of a raster target: Blinn-Phong over its light fields."""

    @ti.func
    def _blinn_phong(self, n: ti.math.vec3, albedo: ti.math.vec3, view: ti.math.vec3) -> ti.math.vec3:
        """n: unit normal facing the viewer; view: unit vector toward the eye."""
        c = self.shade_par[0] * albedo
        for k in range(self.n_lights[None]):
            ldir = self.light_dir[k]
            ndl = n.dot(ldir)
            if ndl > 0.0:
                h = (ldir + view).normalized()
                spec = ti.pow(ti.max(n.dot(h), 0.0), self.shade_par[2])
                c += self.light_col[k] * (albedo * ndl + self.shade_par[1] * spec)
        return c
