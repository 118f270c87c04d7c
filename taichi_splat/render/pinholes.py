"""Screen-space pinhole filling for the splat rasteriser (splats.py).

Where the surface turns away within a spacing (a thin rim, a fold seen nearly
edge-on) single pixel rays can pass between disks that cover the surface, and
a closed object's back faces are culled: background shows through one pixel
surrounded by the object. Screen-space hole filling, as point renderers do
(Grossman & Dally 1998; Pintus et al. 2011), closes such a pixel from its
neighbours: one whose uncovered neighbours, of its 8, are at most two and next
to each other: a lone pixel, a pair, or the foot of a notch one pixel wide in an
outline (a step of it: where a view ray grazes a curved splat near its rim, or
the surface has a bump finer than the spacing). A gap a pixel wide between two
objects or pieces has its uncovered neighbours on opposite sides, a straight or
convex outline and a square concave corner have three or more: all are left open.
Two passes, so that a pixel next to a filled one is filled too. It works on the
high-res (supersampled) pixels.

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
        """The mask of marked pixels (1 found by the first pass, 2 by the second; the
        first pass writes every pixel's), the list of them and its lengths after each pass. A pass
        whose list would run past its capacity (1/16 of the pixels) fills none, and an
        overflowing first pass skips the second, so that which ones are filled never
        depends on the order of the threads."""
        self.pinhole = ti.field(ti.i32, shape=(self.wi, self.hi))
        self.pinhole_capacity = self.wi * self.hi // 16 + 1024
        self.pinhole_list = ti.field(ti.i32, shape=self.pinhole_capacity)
        self.pinhole_count = ti.field(ti.i32, shape=2)

    def _fill_pinholes(self) -> None:
        self._find_pinholes()
        self._fill_marked_pinholes(1)
        self._find_pinholes_beside_filled()   # a pixel can qualify now only next to one just filled
        self._fill_marked_pinholes(2)

    @ti.func
    def _is_pinhole(self, px: ti.i32, py: ti.i32) -> ti.i32:
        """Uncovered, off the border, and its uncovered neighbours at most two and next
        to each other. Most pixels are covered or have an uncovered edge neighbour on
        each side (two of the four edge neighbours uncovered are never next to each
        other), and are left after one or two reads."""
        found = 0
        if 0 < px < self.wi - 1 and 0 < py < self.hi - 1 and self._covered_hi(px, py) == 0:
            edge = self._covered_hi(px - 1, py) + self._covered_hi(px + 1, py)
            if edge >= 1:
                edge += self._covered_hi(px, py - 1) + self._covered_hi(px, py + 1)
                if edge >= 3:
                    # the 8 neighbours in order around the pixel; the uncovered ones are
                    # one run when covered -> uncovered happens once around the ring
                    ring = ti.Vector([self._covered_hi(px + dx, py + dy) for dx, dy in ti.static(
                        ((-1, -1), (0, -1), (1, -1), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0)))])
                    runs = 0
                    for k in ti.static(range(8)):
                        runs += ring[k] * (1 - ring[(k + 1) % 8])
                    found = ti.select(ring.sum() >= 6 and runs <= 1, 1, 0)
        return found

    @ti.kernel
    def _find_pinholes(self):
        """The first pass: mark (1) and list every pinhole, unmark every other pixel."""
        self.pinhole_count[0] = 0
        for px, py in self.pinhole:
            found = self._is_pinhole(px, py)
            self.pinhole[px, py] = found
            if found:
                k = ti.atomic_add(self.pinhole_count[0], 1)
                if k < self.pinhole_capacity:
                    self.pinhole_list[k] = px * self.hi + py
        self.pinhole_count[1] = self.pinhole_count[0]

    @ti.kernel
    def _find_pinholes_beside_filled(self):
        """The second pass: the neighbours of the pixels the first one filled that now
        qualify, listed after them and marked 2 (the mark taken atomically: a pixel beside two filled
        ones is listed once)."""
        first = self.pinhole_count[0]
        for k in range(ti.select(first > self.pinhole_capacity, 0, first)):
            px, py = self.pinhole_list[k] // self.hi, self.pinhole_list[k] % self.hi
            for dx, dy in ti.static(ti.ndrange((-1, 2), (-1, 2))):
                if ti.static(dx != 0 or dy != 0):
                    qx, qy = px + dx, py + dy
                    if self._is_pinhole(qx, qy):
                        if ti.atomic_max(self.pinhole[qx, qy], 2) == 0:
                            j = ti.atomic_add(self.pinhole_count[1], 1)
                            if j < self.pinhole_capacity:
                                self.pinhole_list[j] = qx * self.hi + qy

    @ti.kernel
    def _fill_marked_pinholes(self, mark: ti.i32):
        """A pixel listed by pass `mark` takes the mean colour of its covered
        neighbours (edges weigh 1, corners 1/2), and the id and depth of the nearest.
        It reads only covered pixels not marked by this pass, which no thread writes
        (an uncovered neighbour marked too, being written, is skipped by its mark), so
        the result does not depend on the order of the threads or of the list."""
        lo = ti.select(mark == 1, 0, self.pinhole_count[0])
        hi = self.pinhole_count[mark - 1]
        if hi > self.pinhole_capacity:
            hi = lo   # more than the list holds: none (which were listed depends on the threads)
        for k in range(lo, hi):
            px, py = self.pinhole_list[k] // self.hi, self.pinhole_list[k] % self.hi
            acc = ti.math.vec3(0.0)
            wsum = 0.0
            best_z = ti.i32(DEPTH_FAR_BITS)
            best_x, best_y = px, py
            for dx, dy in ti.static(ti.ndrange((-1, 2), (-1, 2))):
                if ti.static(dx != 0 or dy != 0):
                    qx, qy = px + dx, py + dy
                    if self._covered_hi(qx, qy) == 1 and self.pinhole[qx, qy] != mark:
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
