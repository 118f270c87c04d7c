"""Screen-space pinhole filling for the splat rasteriser (splats.py).

Where the surface turns away within a spacing (a thin rim, a fold seen nearly
edge-on) single pixel rays can pass between disks that cover the surface, and
a closed object's back faces are culled: background shows through one pixel
surrounded by the object. Screen-space hole filling, as point renderers do
(Grossman & Dally 1998; Pintus et al. 2011), closes such a pixel from its
neighbours: one with at most one of its 8 neighbours uncovered (a lone pixel or
a pair). A gap a pixel wide between two objects, or a notch in an outline, has
more and is left open. It works on the high-res (supersampled) pixels.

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

    def _init_pinholes(self) -> None:
        """The mask of marked pixels (zero between frames) and the list of them; a
        frame with more pinholes than the list holds (1/16 of its pixels) fills none,
        so that which ones are filled never depends on the order of the threads."""
        self.pinhole = ti.field(ti.i32, shape=(self.wi, self.hi))
        self.pinhole_capacity = self.wi * self.hi // 16 + 1024
        self.pinhole_list = ti.field(ti.i32, shape=self.pinhole_capacity)
        self.pinhole_count = ti.field(ti.i32, shape=())

    def _fill_pinholes(self) -> None:
        self._find_pinholes()
        self._fill_marked_pinholes()
        self._clear_pinhole_marks()

    @ti.kernel
    def _find_pinholes(self):
        """List and mark every pinhole. Most pixels are covered or have an uncovered
        edge neighbour on each side, and are left after one or two reads."""
        self.pinhole_count[None] = 0
        for px, py in self.pinhole:
            if 0 < px < self.wi - 1 and 0 < py < self.hi - 1:
                if self._covered_hi(px, py) == 0:
                    edge = self._covered_hi(px - 1, py) + self._covered_hi(px + 1, py)
                    if edge >= 1:
                        edge += self._covered_hi(px, py - 1) + self._covered_hi(px, py + 1)
                        if edge >= 3:  # implied by the test below; an early exit
                            corner = (self._covered_hi(px - 1, py - 1) + self._covered_hi(px + 1, py - 1)
                                      + self._covered_hi(px - 1, py + 1) + self._covered_hi(px + 1, py + 1))
                            if edge + corner >= 7:
                                k = ti.atomic_add(self.pinhole_count[None], 1)
                                if k < self.pinhole_capacity:
                                    self.pinhole_list[k] = px * self.hi + py
                                    self.pinhole[px, py] = 1

    @ti.kernel
    def _clear_pinhole_marks(self):
        for k in range(ti.min(self.pinhole_count[None], self.pinhole_capacity)):
            q = self.pinhole_list[k]
            self.pinhole[q // self.hi, q % self.hi] = 0

    @ti.kernel
    def _fill_marked_pinholes(self):
        """A listed pixel takes the mean colour of its covered neighbours (edges
        weigh 1, corners 1/2), and the id and depth of the nearest. It reads only
        covered, unmarked pixels, which no thread writes (a marked pixel has at most
        one uncovered edge neighbour, which may be marked too and is skipped), so the
        result does not depend on the order of the threads or of the list."""
        listed = self.pinhole_count[None]
        for k in range(ti.select(listed > self.pinhole_capacity, 0, listed)):
            px, py = self.pinhole_list[k] // self.hi, self.pinhole_list[k] % self.hi
            acc = ti.math.vec3(0.0)
            wsum = 0.0
            best_z = ti.i32(DEPTH_FAR_BITS)
            best_x, best_y = px, py
            for dx, dy in ti.static(ti.ndrange((-1, 2), (-1, 2))):
                if ti.static(dx != 0 or dy != 0):
                    qx, qy = px + dx, py + dy
                    if self._covered_hi(qx, qy) == 1 and self.pinhole[qx, qy] == 0:
                        w = ti.static(1.0 if dx == 0 or dy == 0 else 0.5)
                        zq = 0
                        if ti.static(self.ss == 1):
                            acc += w * self.image[qx, qy]
                            zq = ti.bit_cast(self.depth_out[qx, qy], ti.i32)
                        else:
                            acc += w * self.color_hi[qx, qy]
                            zq = self.depth[qx, qy]
                        wsum += w
                        if zq < best_z:  # positive floats order as their bits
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
