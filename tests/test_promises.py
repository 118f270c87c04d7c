"""Behaviours the README and docs/ promise that no other file's subject holds (#27):
what becomes of splats a cut leaves in no cluster (the `orphans` policies). Each
builds one tiny scene (conftest)."""
import tomllib

import numpy as np

from conftest import tiny_scene
from taichi_splat import scene
from taichi_splat.metrics import best_rigid_fit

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
    drop: in no cluster, they stop where they were cut (but for a slow creep, below);
    reattach (the default): each joins the nearest cluster on its side of the cut and
    moves with that half (within 0.3 mm of where the half's rigid motion carries it
    after 1 s; the other policies leave them 8-60 cm off). One simulation, reset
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
            assert carried.min() > 0.05, carried  # not carried along: 8-60 cm off
        if policy == "free":
            assert x[orphans, 1].max() < 1e-3, x[orphans, 1]  # fallen to the ground
        if policy == "drop":
            assert not sim.state.velocities()[orphans].any()
            # Where they were cut, but for a creep: a dropped splat's velocity is zeroed
            # after each substep's move, so it still sinks h^2 g a substep (h g per second
            # of time: 7.9 cm over the 29 frames here, against 47-52 cm falling free).
            h = 1.0 / (fps * substeps)
            moved = np.linalg.norm(x[orphans] - cut_at[orphans], axis=1)
            assert moved.max() <= 1.01 * (fps - 1) * substeps * h * h * 9.81, moved

