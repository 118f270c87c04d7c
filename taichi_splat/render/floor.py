"""The checker ground plane and the background, composited behind the objects."""

import taichi as ti


@ti.data_oriented
class Floor:
    """Mixin of a raster target: the ground plane (ray-plane hit, checker,
    fade with distance) and the background colour."""

    @ti.func
    def _ground_or_background(self, px: ti.i32, py: ti.i32, has_obj: ti.i32, zfront: ti.f32, obj: ti.math.vec3) -> ti.math.vec3:
        """Composite the object colour over the ground plane and background."""
        col = self.shade_col[0]
        if has_obj:
            col = obj
        if self.shade_par[3] > 0.5:
            dw = self._cam_to_world_dir(self._pixel_dir_cam(px, py))
            oy = self.cam_vec[0][1]
            gy = self.shade_par[4]
            if dw[1] * (gy - oy) > 0.0:  # the ray heads toward the plane
                t = (gy - oy) / dw[1]
                if t > self.cam_par[2] and (not has_obj or t < zfront):
                    hit = self.cam_vec[0] + t * dw
                    cs = self.shade_par[5]
                    parity = (ti.cast(ti.floor(hit[0] / cs), ti.i32) + ti.cast(ti.floor(hit[2] / cs), ti.i32)) & 1
                    base = self.shade_col[1]
                    if parity == 1:
                        base = self.shade_col[2]
                    nrm = ti.math.vec3(0.0, 1.0, 0.0)
                    if oy < gy:
                        nrm = -nrm
                    view = (-dw).normalized()
                    g = self._blinn_phong(nrm, base, view)
                    dist = t * dw.norm()
                    fade = ti.exp(-((dist / self.shade_par[6]) ** 2))
                    col = fade * g + (1.0 - fade) * self.shade_col[0]
        return col
