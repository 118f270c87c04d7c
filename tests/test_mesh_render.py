"""render --draw mesh: the skinned meshes with the splats' camera, floor and tools."""
import numpy as np
import trimesh

from conftest import tiny_scene
from taichi_splat import scene
from taichi_splat.pipeline import SceneRenderer
from taichi_splat.render import iou, mesh_silhouette

# A probe beside the ball (a tool drawn in both images), the checker floor under it.
PROBE = """
[[tools.probes]]
radius = 0.08
keyframes = [[0.0, 0.45, 0.5, 0.0]]
"""


def test_mesh_drawing_matches_the_mesh_and_shares_the_scene_with_the_splats(tmp_path):
    trimesh.creation.icosphere(subdivisions=2, radius=0.3).export(tmp_path / "ico.obj")  # low-poly: 320 faces
    path = tmp_path / "tiny.toml"
    path.write_text(tiny_scene(extra=PROBE).replace('shape = "sphere"', 'mesh = "ico.obj"').replace("size = 0.3", ""))
    built = scene.build(scene.load_scene_dict(path), resolution=(96, 72))
    splat_r = SceneRenderer(built, supersample=1)
    mesh_r = SceneRenderer(built, supersample=1, draw="mesh")
    splat_img, mesh_img = splat_r.render(), mesh_r.render()
    mesh = built.sim.model.bodies[0].mesh
    mask = mesh_r.mesh.mask()
    exact = mesh_silhouette(mesh.vertices, mesh.faces, built.camera, 96, 72)
    assert exact.sum() > 500
    assert iou(mask, exact) > 0.995  # the rasteriser draws the mesh where a ray caster sees it
    assert iou(mask, splat_r.splats.mask()) > 0.9  # and where the splats are
    neither = ~mask & ~splat_r.splats.mask()
    assert np.array_equal(mesh_img[neither], splat_img[neither])  # the same floor, background and probe
    splat_r.draw_tools = False
    probe = np.abs(splat_img.astype(int) - splat_r.render()).sum(2) > 30
    assert (probe & neither).sum() > 20  # the probe is drawn, in both
    # Shaded, not flat: the lit side brighter than the other.
    lum = mesh_img.astype(float).sum(axis=2)[mask]
    assert lum.max() - lum.min() > 150
