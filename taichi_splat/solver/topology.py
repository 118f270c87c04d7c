"""Topology changes on the device: tearing a splat's worst membership (fracture) and removing the memberships a cut crosses.

A mixin of `Solver` (core.py): its methods read the fields of `self.model`, `self.state` and
`self.env` and call one another through `self`."""
import numpy as np
import taichi as ti



class Topology:
    @ti.func
    def tear_worst_membership(self, i, start, end, x, eps):
        """Tear splat i from the cluster whose goal is farther from it, when two of
        its clusters disagree by more than eps times their mean proxy radius."""
        active = 0
        for jj in range(start, end):
            active += self.state.mem_active[self.state.splat_mem[jj]]
        worst = -1
        worst_d = 0.0
        if active > 1:
            for a in range(start, end):
                ja = self.state.splat_mem[a]
                if self.state.mem_active[ja]:
                    for b in range(a + 1, end):
                        jb = self.state.splat_mem[b]
                        if self.state.mem_active[jb]:
                            gap = (self.mem_goal[ja] - self.mem_goal[jb]).norm()
                            limit = eps * 0.5 * (self.state.proxy_radius[self.state.mem_cluster[ja]] + self.state.proxy_radius[self.state.mem_cluster[jb]])
                            if gap > limit and gap > worst_d:
                                worst_d = gap
                                worst = ja
                                if (self.mem_goal[jb] - x).norm() > (self.mem_goal[ja] - x).norm():
                                    worst = jb
        if worst >= 0:
            self.state.mem_active[worst] = 0
            self.state.topology_dirty[None] = 1

    @ti.kernel
    def cut_memberships(self, point: ti.types.vector(3, ti.f32), normal: ti.types.vector(3, ti.f32),
                        radius: ti.f32, dual_edge: ti.types.vector(3, ti.f32),
                        dual_sweep: ti.types.vector(3, ti.f32), blade: ti.i32) -> ti.i32:
        """Remove memberships whose splat and cluster centre lie on opposite sides
        of the plane; with radius > 0, only where the crossing is within radius of
        point; with `blade`, only where it lies in the parallelogram point + s edge
        + u sweep (0 <= s, u <= 1) a blade edge sweeps, s and u being the crossing's
        dot products with the dual vectors of edge and sweep."""
        removed = 0
        for j in range(self.model.membership_capacity):
            if j < self.state.cluster_offset[self.model.k] and self.state.mem_active[j]:
                x = self.state.position[self.state.mem_splat[j]]
                c = self.state.cm[self.state.mem_cluster[j]]
                dx = (x - point).dot(normal)
                dc = (c - point).dot(normal)
                if dx * dc < 0:
                    t = dx / (dx - dc)
                    crossing = x + t * (c - x)
                    inside = radius <= 0 or (crossing - point).norm() <= radius
                    if blade:
                        s_, u_ = (crossing - point).dot(dual_edge), (crossing - point).dot(dual_sweep)
                        inside = 0.0 <= s_ <= 1.0 and 0.0 <= u_ <= 1.0
                    if inside:
                        self.state.mem_active[j] = 0
                        removed += 1
        if removed > 0:
            self.state.topology_dirty[None] = 1
        return removed


def plane_separates(x, c, point, normal, radius, blade=None) -> np.ndarray:
    """Per pair: x and c lie on opposite sides of the plane through `point`, the
    crossing within `radius` of it (if > 0), or inside a blade's swept
    parallelogram (dual vectors of its edge and sweep), as cut_memberships tests."""
    dx, dc = (x - point) @ normal, (c - point) @ normal
    cross = dx * dc < 0
    t = np.where(cross, dx / np.where(cross, dx - dc, 1.0), 0.0)
    crossing = x + t[:, None] * (c - x) - point
    if radius > 0:
        cross &= np.linalg.norm(crossing, axis=1) <= radius
    if blade is not None:
        s_, u_ = crossing @ blade[0], crossing @ blade[1]
        cross &= (s_ >= 0) & (s_ <= 1) & (u_ >= 0) & (u_ <= 1)
    return cross
