"""The deformed source mesh (skinning.py): rest, rigid motion, a press, a cut."""
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from taichi_splat import scene
from taichi_splat.skinning import Skinning, splat_surface_distance


def _built(objects, tools=None, gravity=(0.0, -9.81, 0.0), ground=True, fps=30):
    data = {"scene": {"substeps": 2, "gravity": list(gravity)}, "render": {"fps": fps, "resolution": [64, 48]},
            "environment": {"ground_enabled": ground}, "objects": objects}
    if tools:
        data["tools"] = tools
    return scene.build(scene.parse_scene(data, "<test>"))


def _ball(**kw):
    return dict({"shape": "blob", "size": 0.3, "position": [0.0, 0.5, 0.0], "count": 800, "clusters": 16}, **kw)


def test_rest_mesh_is_the_input_mesh_and_a_rigid_motion_moves_it_rigidly():
    """At rest the skinned mesh is the input mesh; the splats turned 70 degrees and
    moved, it is the input mesh moved the same way (the skinning reads the splats'
    positions alone), in the default mode and in FleX's cluster skinning."""
    sim = _built([_ball()], gravity=(0, 0, 0), ground=False).sim
    mesh = sim.model.bodies[0].mesh
    skins = [Skinning(sim, mode=mode) for mode in ("splats", "linear")]
    for sk in skins:
        (piece,) = sk.pieces()
        assert len(piece.faces) == len(mesh.faces)
        assert np.abs(piece.vertices - mesh.vertices[piece.source_vertices]).max() < 1e-6
        assert np.array_equal(piece.source_vertices[piece.faces], mesh.faces[piece.source_faces])
        assert np.abs(piece.normals - mesh.vertex_normals[piece.source_vertices]).max() < 1e-4
    matrix = trimesh.transformations.rotation_matrix(np.radians(70.0), [0.3, 1.0, 0.2], [0.1, 0.4, 0.0])
    matrix[:3, 3] += [0.4, -0.2, 0.7]
    x = trimesh.transform_points(sim.model.host_rest_position, matrix)
    sim.state.position.from_numpy(x.astype(np.float32))
    for sk in skins:
        (piece,) = sk.pieces()
        moved = trimesh.transform_points(mesh.vertices[piece.source_vertices], matrix)
        assert np.abs(piece.vertices - moved).max() < 1e-5
        turned = mesh.vertex_normals[piece.source_vertices] @ matrix[:3, :3].T
        assert np.abs(piece.normals - turned).max() < 1e-4


def test_pressed_mesh_stays_on_the_splat_surface():
    """A probe dents a clay ball by several splat spacings: the mesh follows the
    dent, within 0.25 of a spacing rms (measured 0.04-0.06)."""
    tools = {"probes": [{"radius": 0.15, "keyframes": [[0.0, 0.0, 1.0, 0.0], [0.5, 0.0, 0.68, 0.0]]}]}
    built = _built([_ball(shape="sphere", material={"preset": "clay"})], tools=tools)
    sim = built.sim
    sk = Skinning(sim)
    rest = sk.pieces()[0].vertices
    sim.step(15)
    (piece,) = sk.pieces()
    spacing = sim.model.bodies[0].splats.spacing
    moved = np.linalg.norm(piece.vertices - rest, axis=1).max() / spacing
    d = splat_surface_distance(sim, [piece])
    rms = float(np.sqrt(np.mean(d ** 2)))
    print(f"dent {moved:.1f} spacings, distance to the splats rms {rms:.3f} max {d.max():.2f} spacings")
    assert moved > 3.0
    assert rms < 0.25
    # Normals follow: no face turned against the splats next to it.
    tri = piece.vertices[piece.faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    frames = sim.frames()
    x = sim.state.position.to_numpy()
    _, idx = cKDTree(x).query(tri.mean(axis=1))
    inverted = np.einsum("fd,fd->f", face_n, frames["normal"][idx]) < 0
    assert inverted.sum() == 0


def test_cut_splits_the_mesh_into_pieces_with_no_triangle_across_the_gap():
    """A ball cut in two and its halves pulled apart: two meshes, every input
    triangle in exactly one, each on its own side, none stretched across."""
    sim = _built([_ball(material={"mode": "linear"})], gravity=(0, 0, 0), ground=False).sim
    sk = Skinning(sim)
    assert len(sk.pieces()) == 1
    centre = sim.model.host_rest_position.mean(axis=0)
    sim.cut_plane(centre, [1.0, 0.0, 0.0])
    assert sim.n_pieces == 2
    x = sim.state.position.to_numpy()
    side = np.sign(x[:, 0] - centre[0])
    sim.state.velocity.from_numpy((side[:, None] * [1.5, 0.0, 0.0]).astype(np.float32))
    sim.step(6)  # 0.2 s: the halves 0.6 apart
    pieces = sk.pieces()
    mesh = sim.model.bodies[0].mesh
    assert len(pieces) == 2
    faces = np.concatenate([p.source_faces for p in pieces])
    assert np.array_equal(np.sort(faces), np.arange(len(mesh.faces)))  # each triangle in one piece
    edges = mesh.edges_unique_length.max()
    for p in pieces:
        tri = p.vertices[p.faces]
        longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max()
        assert longest < 1.5 * edges  # nothing spans the 0.6 gap
        xs = p.vertices[:, 0] - centre[0]
        assert np.all(xs > 0.1) or np.all(xs < -0.1)  # each piece on its own side
    d = splat_surface_distance(sim, pieces)
    assert np.sqrt(np.mean(d ** 2)) < 0.25


def test_splats_torn_apart_inside_one_piece_part_the_mesh():
    """Half the splats moved 0.5 away while every cluster still holds them (the
    simulation's one piece, as a cluster left across a tear keeps it): the mesh
    parts where neighbour splats tore apart, and no triangle spans the gap."""
    sim = _built([_ball()], gravity=(0, 0, 0), ground=False).sim
    sk = Skinning(sim)
    x = sim.model.host_rest_position.copy()
    centre = x.mean(axis=0)
    x[x[:, 0] > centre[0], 0] += 0.5
    sim.state.position.from_numpy(x.astype(np.float32))
    pieces = sk.pieces()
    assert sim.n_pieces == 1 and len(pieces) >= 2
    big = sorted(pieces, key=lambda p: -len(p.faces))[:2]
    assert sum(len(p.faces) for p in big) > 0.95 * len(sim.model.bodies[0].mesh.faces)
    edges = sim.model.bodies[0].mesh.edges_unique_length.max()
    spacing = sim.model.bodies[0].splats.spacing
    for p in pieces:
        tri = p.vertices[p.faces]
        longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max()
        print(f"piece of {len(p.faces)} faces: longest edge {longest:.4f} (mesh {edges:.4f}, spacing {spacing:.4f})")
        assert longest < 1.2 * edges  # the gap is 0.5, 20 of the longest edge
