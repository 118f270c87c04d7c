"""Behaviours the README and docs/ promise that no other file's subject holds (#27):
what becomes of splats a cut leaves in no cluster (the `orphans` policies), and the
torn-neighbour rule of the drawn frames. Each builds one tiny scene (conftest)."""
import tomllib

import numpy as np

from conftest import tiny_scene
from taichi_splat import scene
from taichi_splat.metrics import best_rigid_fit
from taichi_splat.solver.constants import SPLAT_ROTATION_ITERATIONS

# A vertical cut at t = 0 through the middle of the tiny sphere resting on the ground:
# the splats beside the plane whose clusters all lie across it are left in none.
MID_CUT = """above_ground = 0.0
[[tools.cuts]]
point = [0.0, 0.3, 0.0]
normal = [1.0, 0.0, 0.0]
"""


def test_orphans_policies_do_what_they_say():
    """`orphans` (docs/scene-format.md: splats cut from every cluster). free: they stay
    in no cluster and move on their own (here they fall to the ground, up to 0.52 down);
    drop: in no cluster, they stop where they were cut;
    reattach (the default): each joins the nearest cluster on its side of the cut and
    moves with that half (within 0.3 mm of where the half's rigid motion carries it
    after 1 s; the other policies leave them 4-60 cm off). One simulation, reset
    between the policies (the scene key sets `sim.orphans`)."""
    fps, substeps = 30, 4
    text = tiny_scene(substeps=substeps, fps=fps, extra=MID_CUT)
    text = text.replace('name = "tiny"', 'name = "tiny"\norphans = "free"')  # the scene key
    sim = scene.build(scene.parse_scene(tomllib.loads(text))).sim
    assert sim.orphans == "free"
    n, rest = sim.model.n, sim.model.host_rest_position
    right = rest[:, 0] >= 0.0  # the side of the cut (the cut comes before the first substep's move)
    orphans = None
    for policy in ("free", "drop", "reattach"):
        sim.reset()
        sim.orphans = policy
        sim.step(1)
        mem_splat, mem_cluster = sim.state.active_memberships()
        count = np.bincount(mem_splat, minlength=n)
        if orphans is None:
            orphans = np.flatnonzero(count == 0)
            assert 3 <= len(orphans) <= 30 and rest[orphans, 1].max() > 0.4, orphans  # 5 here, some high up
        cut_at = sim.positions()
        sim.step(fps - 1)
        x = sim.positions()
        carried = []  # how far each orphan is from where its half's rigid motion carries it
        for i in orphans:
            half = (right == right[i]) & (count > 0)
            half[orphans] = False
            r, t = best_rigid_fit(rest[half], x[half])
            carried.append(np.linalg.norm(r @ rest[i] + t - x[i]))
        carried = np.array(carried)
        if policy == "reattach":
            assert (count > 0).all()  # no splat left in no cluster
            assert (count[orphans] == 1).all(), count[orphans]
            cm = sim.state.cm.to_numpy()
            for i in orphans:
                assert ((cm[mem_cluster[mem_splat == i], 0] >= 0.0) == right[i]).all()  # a cluster on its side
            assert carried.max() < 0.005, carried  # moves with its half: 0.04-0.25 mm here
        else:
            assert (count[orphans] == 0).all()
            assert carried.min() > 0.02, carried  # not carried along: 4-60 cm off (reattached: < 0.3 mm)
        if policy == "free":
            assert x[orphans, 1].max() < 1e-3, x[orphans, 1]  # fallen to the ground
        if policy == "drop":
            assert not sim.state.velocities()[orphans].any()
            # Where they were cut: not moved since (before the fix a dropped splat's velocity
            # was zeroed after each substep's move, so it still sank h^2 g a substep: 7.9 cm
            # over the 29 frames here)
            moved = np.linalg.norm(x[orphans] - cut_at[orphans], axis=1)
            assert moved.max() <= 1e-6, moved


def test_a_neighbour_5x_farther_than_at_rest_shapes_no_drawn_frame():
    """solver/constants.py FRAME_REACH2: a splat's drawn frame (the axes the renderer
    gets) stretches towards a neighbour pulled 4.5x its rest distance away (4.9x along
    it, so that the disks still meet), but a neighbour pulled 6x away counts as torn:
    the frame stays as it was (to 4e-8 here)."""
    data = tomllib.loads(tiny_scene())
    data["scene"]["gravity"] = [0.0, 0.0, 0.0]
    data["environment"] = {"ground_enabled": False}
    sim = scene.build(scene.parse_scene(data)).sim
    sim.step(1)  # a match at rest: the goals the frames are formed from
    rest, x = sim.model.host_rest_position, sim.positions()
    i = int(np.argmax(rest[:, 1]))  # the top splat
    j = int(sim.model.host_shading_neighbours[i][0])  # its nearest neighbour
    normals = sim.model.rest_normal.to_numpy()
    assert j >= 0 and normals[i] @ normals[j] > 0.9  # not across a crease: only the reach decides
    towards = (rest[j] - rest[i]) / np.linalg.norm(rest[j] - rest[i])

    def drawn(pull):
        """Splat i's drawn axes and normal with neighbour j `pull` times as far as at rest."""
        y = x.copy()
        y[j] = x[i] + pull * (rest[j] - rest[i])
        sim.state.position.from_numpy(y.astype(np.float32))
        sim.solver.form_frames(SPLAT_ROTATION_ITERATIONS)  # from the same match, with j moved
        _, u, v, nrm, *_ = sim.render_fields()
        return u.to_numpy()[i].astype(np.float64), v.to_numpy()[i].astype(np.float64), nrm.to_numpy()[i]

    def reach(frame):
        """The disk's extent towards j."""
        return np.hypot(frame[0] @ towards, frame[1] @ towards)

    at_rest = drawn(1.0)
    radius = np.linalg.norm(at_rest[0])
    shaped = drawn(4.5)
    assert reach(shaped) > 3.0 * reach(at_rest), (reach(shaped), reach(at_rest))
    torn = drawn(6.0)
    for a, b in zip(torn, at_rest):
        assert np.abs(a - b).max() <= 1e-6 * max(radius, 1.0), (torn, at_rest)
