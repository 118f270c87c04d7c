"""Rendering (METHOD.md section 7): a surface-splat rasteriser and the point
baseline, headless, in Taichi.

One module per job:

- ``camera``: the pinhole camera (framing, orbit, rays, projection);
- ``shading``: lights, shading parameters, Blinn-Phong;
- ``floor``: the checker ground plane and background behind the objects;
- ``target``: buffers, uniforms and outputs shared by both rasterisers;
- ``splats``: the EWA-style surface-splat rasteriser;
- ``points``: the point rasteriser (the baseline);
- ``frames``: splat axes and normals from rest frames and deformation;
- ``measure``: coverage, holes, IoU and ray-cast silhouettes (numpy).

Image convention: Taichi fields are indexed [x, y] with y = 0 the bottom row
(what ``ti.ui.Canvas.set_image`` expects); the ``*_numpy`` helpers return
arrays with row 0 the top of the image.
"""

from .camera import Camera
from .frames import fit_normal_gradients, normal_gradients, shading_neighbours, splat_axes_from_deformation, tangent_frame
from .measure import coverage_mask, hole_fraction, iou, mesh_silhouette, sphere_silhouette
from .points import PointRenderer
from .shading import DEFAULT_LIGHTS, Light, Shading
from .splats import SplatRenderer

__all__ = [
    "Camera",
    "Light",
    "Shading",
    "DEFAULT_LIGHTS",
    "SplatRenderer",
    "PointRenderer",
    "coverage_mask",
    "hole_fraction",
    "iou",
    "sphere_silhouette",
    "mesh_silhouette",
    "tangent_frame",
    "splat_axes_from_deformation",
    "shading_neighbours",
    "fit_normal_gradients",
    "normal_gradients",
]
