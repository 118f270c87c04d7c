"""Solver constants and the struct types of its scratch fields (imported by every solver module)."""
import taichi as ti

from ..model import MOMENTS, mat3, vec3, vec6


ROTATION_ITERATIONS = 16       # at most, per cluster per substep, warm-started (stops when converged)
CONVERGE_ITERATIONS = 80       # at most, first substep after a reset or a state/topology change
ROTATION_TOLERANCE = 3.0e-7    # radians: an update below this ends the rotation extraction
SPLAT_ROTATION_ITERATIONS = 8  # per drawn splat frame, warm-started
SPLAT_ROTATION_TOLERANCE = 1.0e-4  # radians: a drawn frame's rotation (only drawn, never fed back)
MAX_VOLUME_SCALE = 1.5
FRAME_CREASE_COS = 0.77       # cos 40 deg: neighbours across a sharper crease do not shape a drawn frame
FRAME_REACH2 = 25.0            # a neighbour 5x farther than at rest is torn away: it shapes no drawn frame
SERIAL_PIECES = 32             # on the CPU, up to this many pieces are fitted in one thread (match_pieces)
CONTACT_WEIGHT = 200.0         # extra weight of a held splat in its piece's fit (match_piece)
CLUSTER_MOMENTS, SPLAT_MOMENTS = MOMENTS["cluster"], MOMENTS["splat"]  # Model.obj_moments values


mat36 = ti.types.matrix(3, 6, ti.f32)
mat6 = ti.types.matrix(6, 6, ti.f32)
# Sums of a piece's fit over a block of its splats (Solver.sum_piece_block): masses
# m and contact weights w; offsets y (position), v (velocity) and rest offsets q.
PieceSums = ti.types.struct(msum=ti.f32, wsum=ti.f32, ym=vec3, qm=vec3, yw=vec3, qw=vec3, vw=vec3, lw=vec3,
                            ayq=mat3, aqq=mat3, ayy=mat3)
# ... and, in quadratic mode, of its bending fit (weights f, lift s = quad(q / L)).
PieceBendSums = ti.types.struct(fw=ti.f32, fy=vec3, fq=vec3, fyq=mat3, fqq=mat3, ys=mat36, qs=mat36, ss=mat6,
                                fs=vec6, sw=vec6)
PIECE_SUM_NAMES, PIECE_BEND_SUM_NAMES = list(PieceSums.members), list(PieceBendSums.members)
