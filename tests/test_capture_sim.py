"""A capture simulated like any object (issue 24): it has no mesh, so its pieces,
cuts and solid come from its splats (a shell)."""
import numpy as np

from taichi_splat import captures as C
from taichi_splat import geometry, scene


def test_capture_cut_physical_and_contact(tmp_path):
    mesh, label = geometry.load_mesh("sphere", size=0.3)
    splats = geometry.sample_splats(mesh, count=400, seed=0, label=label)
    C.write_capture(tmp_path / "ball.ply", C.mesh_gaussians(splats, sh_degree=1))
    (tmp_path / "s.toml").write_text("""
[scene]
substeps = 2
[render]
fps = 20
[[objects]]
name = "cut"
splats = "ball.ply"
position = [0.0, 0.3, 0.0]
clusters = 8
[[objects]]
name = "rubber"
splats = "ball.ply"
position = [1.5, 0.6, 0.0]
clusters = 8
[objects.material]
preset = "silicone"
[[tools.cuts]]
time = 0.05
point = [0.0, 0.3, 0.0]
normal = [1.0, 0.0, 0.0]
""")
    built = scene.build(scene.load_scene_dict(tmp_path / "s.toml"))
    sim = built.sim
    assert sim.model.bodies[1].material.physical() and sim.model.bodies[0].gaussians is not None
    pieces0 = sim.n_pieces
    sim.step(8)
    x = sim.positions()
    assert np.isfinite(x).all()
    assert sim.n_pieces >= pieces0 + 1              # the plane cut the first capture in two
    n = len(splats)
    piece = np.asarray(sim.state.splat_pieces())[:n]
    left, right = x[:n, 0] < 0, x[:n, 0] > 0
    assert not set(piece[left]) & set(piece[right])  # along the plane
    assert x[n:, 1].min() > -0.02                    # the physical one fell onto the ground, not through it
    assert x[n:, 1].min() < 0.6 - 0.3 - 0.05
