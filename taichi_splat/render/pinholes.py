"""Screen-space pinhole filling for the splat rasteriser (splats.py).

Where the surface turns away within a spacing (a thin rim, a fold seen nearly
edge-on) single pixel rays can pass between disks that cover the surface, and
a closed object's back faces are culled: background shows through one pixel
surrounded by the object. Screen-space hole filling, as point renderers do
(Grossman & Dally 1998; Pintus et al. 2011), closes such a pixel from its
neighbours: one with at least 3 of its 4 edge neighbours and 7 of its 8
neighbours covered (a lone pixel or a pair). A gap a pixel wide between two
objects, or a notch in an outline, has fewer and is left open.

A mixin of `SplatRenderer`: its methods use the buffers `RasterTarget` and `SplatRenderer` allocate."""
import taichi as ti

from .constants import DEPTH_FAR_BITS, NO_ID


class PinholeFill:
    @ti.func
    def _covered_hi(self, px: ti.i32, py: ti.i32) -> ti.i32:
        idv = 0
        if ti.static(self.ss == 1):
            idv = self.ids[px, py]   # empty tiles write only the outputs
        else:
            idv = ti.select(self.id_hi[px, py] == NO_ID, -1, self.id_hi[px, py])
        return ti.select(idv >= 0, 1, 0)

    @ti.kernel
    def _find_pinholes(self):
        for px, py in self.pinhole:
            mark = 0
            if 0 < px < self.wi - 1 and 0 < py < self.hi - 1 and self._covered_hi(px, py) == 0:
                edge = (self._covered_hi(px - 1, py) + self._covered_hi(px + 1, py) + self._covered_hi(px, py - 1)
                        + self._covered_hi(px, py + 1))
                corner = (self._covered_hi(px - 1, py - 1) + self._covered_hi(px + 1, py - 1)
                          + self._covered_hi(px - 1, py + 1) + self._covered_hi(px + 1, py + 1))
                if edge >= 3 and edge + corner >= 7:
                    mark = 1
            self.pinhole[px, py] = mark

    @ti.kernel
    def _fill_marked_pinholes(self):
        """A marked pixel takes the mean colour of its covered neighbours (edges
        weigh 1, corners 1/2), and the id and depth of the nearest. Its neighbours
        are never marked (marked pixels have at most one uncovered neighbour, and
        two marked neighbours read only covered pixels), so the result does not
        depend on the order of the threads."""
        for px, py in self.pinhole:
            if self.pinhole[px, py] != 0:
                acc = ti.math.vec3(0.0)
                wsum = 0.0
                best_z = ti.i32(DEPTH_FAR_BITS)
                best_x, best_y = px, py
                for dx, dy in ti.static(ti.ndrange((-1, 2), (-1, 2))):
                    if ti.static(dx != 0 or dy != 0):
                        qx, qy = px + dx, py + dy
                        if self._covered_hi(qx, qy) == 1 and self.pinhole[qx, qy] == 0:
                            w = ti.static(1.0 if dx == 0 or dy == 0 else 0.5)
                            if ti.static(self.ss == 1):
                                acc += w * self.image[qx, qy]
                            else:
                                acc += w * self.color_hi[qx, qy]
                            wsum += w
                            zq = self.depth[qx, qy]
                            if ti.static(self.ss == 1):
                                zq = ti.bit_cast(self.depth_out[qx, qy], ti.i32)
                            if zq < best_z:
                                best_z, best_x, best_y = zq, qx, qy
                colr = acc / wsum
                self.depth[px, py] = best_z
                self.id_hi[px, py] = self.id_hi[best_x, best_y]
                if ti.static(self.ss == 1):
                    self.image[px, py] = colr
                    self.ids[px, py] = self.ids[best_x, best_y]
                    self.depth_out[px, py] = ti.bit_cast(best_z, ti.f32)
                else:
                    self.color_hi[px, py] = colr

