"""Simulated captures written back as Gaussians (issue 24): a rigid motion turns
the Gaussians and keeps their scales, an elastic press changes the covariances as
the disks' frames say, SH turn with the body, the files read back and render as
the capture seen by the counter-moved camera."""
import math

import numpy as np
from taichi_splat import captures as C

from conftest import run_cli
from gaussian_reference import render_reference


def anisotropic_capture(n=400, degree=3, seed=0):
    """Gaussians on a sphere's surface, flat along its normal, each with its own shape and SH."""
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    # frame: normal along the file's z axis of each Gaussian, turned randomly about it
    t = np.cross(p, rng.normal(size=(n, 3)))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    rot = np.stack([t, np.cross(p, t), p], axis=2)
    sizes = np.stack([rng.uniform(0.12, 0.2, n), rng.uniform(0.06, 0.1, n), np.full(n, 0.01)], 1)
    k = (degree + 1) ** 2
    return C.Capture(positions=p * 0.5, log_scales=np.log(sizes), quaternions=C.matrix_quaternions(rot),
                     logit_opacity=np.full(n, 3.0), f_dc=rng.normal(size=(n, 3)) * 0.5,
                     f_rest=rng.normal(size=(n, 3 * (k - 1))) * 0.2, normals=np.zeros((n, 3)))


def kabsch(a, b):
    """Rotation and shift with b ~ R a + t."""
    ca, cb = a.mean(0), b.mean(0)
    u, _, vt = np.linalg.svd((b - cb).T @ (a - ca))
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1, 1, d]) @ vt
    return rot, cb - rot @ ca


def covariances(cap):
    rot = C.quaternion_matrices(cap.quaternions)
    s = cap.scales
    return rot @ (s[:, :, None] ** 2 * np.eye(3)) @ rot.transpose(0, 2, 1)


def test_rigid_drop_turns_the_gaussians_and_keeps_their_scales(tmp_path):
    cap = anisotropic_capture()
    C.write_capture(tmp_path / "cap.ply", cap)
    (tmp_path / "s.toml").write_text("""
[scene]
substeps = 2
[render]
fps = 20
[[objects]]
splats = "cap.ply"
rotation = [25.0, 40.0, 10.0]
position = [0.0, 0.9, 0.0]
velocity = [1.5, 0.0, 0.0]
clusters = 6
[objects.material]
mode = "rigid"
friction = 0.8
""")
    r = run_cli("simulate", str(tmp_path / "s.toml"), "--steps", "14", "--every", "14", "--export",
                str(tmp_path / "out"), "--format", "3dgs")
    assert r.returncode == 0, r.stderr
    for step in (0, 14):
        out = C.read_capture(tmp_path / "out" / f"step_{step:06d}.ply")
        assert out.layout == "3dgs" and len(out) == len(cap) and out.sh_degree == 3
        rot, shift = kabsch(cap.positions, out.positions)
        # a rigid motion (but where the ground holds a splat this substep: contact projects it onto the ground)
        free = out.positions[:, 1] > 0.02
        assert free.mean() > 0.9
        assert np.abs(cap.positions @ rot.T + shift - out.positions)[free].max() < 2e-3
        assert np.abs(out.log_scales - cap.log_scales).max() < 1e-4                  # scales unchanged
        expect = C.quaternion_matrices(cap.quaternions)
        got = C.quaternion_matrices(out.quaternions)
        # every rotation turned by one R, the body's (its positions' rotation, but for contact's nudges)
        body = got[0] @ expect[0].T
        assert np.abs(body @ expect - got).max() < 1e-4
        assert np.abs(body - rot).max() < 0.02
        turned = C.rotate_sh(cap.sh(), body)                                         # SH turned by R
        assert np.abs(out.sh() - turned).max() < 1e-4
        assert np.abs(out.logit_opacity - cap.logit_opacity).max() < 1e-5
        if step == 14:
            rot = body
            angle = math.degrees(math.acos(np.clip((np.trace(rot) - 1) / 2, -1, 1)))
            assert angle > 10.0  # it fell and rolled: a real turn, not the identity
            # rendered: the exported capture seen by a camera = the input seen by the counter-moved camera
            from taichi_splat.render import Camera
            cam = Camera(out.positions.mean(0) + [0.3, 0.6, 2.5], out.positions.mean(0), [0, 1, 0], 40.0)
            back = Camera(rot.T @ (cam.position - shift), rot.T @ (cam.target - shift), rot.T @ cam.up, 40.0)
            a, b = render_reference(out, cam, 96, 72), render_reference(cap, back, 96, 72)
            assert np.abs(a - b).mean() * 255 < 0.5
            assert np.abs(a - 1).mean() * 255 > 5  # something is in view


def test_elastic_press_changes_covariances_as_the_frames_say(tmp_path):
    """(And in the same simulation, to compile it once: a sampled sphere exported as 2DGS, and a
    physical capture cut in two.)"""
    from taichi_splat import scene
    from taichi_splat.pipeline import simulate_export, state_gaussians
    cap = anisotropic_capture(n=500, degree=1, seed=2)
    C.write_capture(tmp_path / "cap.ply", cap)
    from taichi_splat import geometry
    mesh, label = geometry.load_mesh("sphere", size=0.3)
    ball = geometry.sample_splats(mesh, count=300, seed=0, label=label)
    C.write_capture(tmp_path / "ball.ply", C.mesh_gaussians(ball, sh_degree=1))
    (tmp_path / "s.toml").write_text("""
[scene]
substeps = 4
[render]
fps = 30
[[objects]]
splats = "cap.ply"
above_ground = 0.0
clusters = 12
[[objects]]
shape = "sphere"
size = 0.2
count = 300
clusters = 4
position = [1.5, 0.3, 0.0]
color = [0.2, 0.6, 0.9]
[[objects]]
name = "cut rubber"
splats = "ball.ply"
position = [-1.5, 0.6, 0.0]
clusters = 8
[objects.material]
preset = "silicone"
[[tools.cuts]]
time = 0.05
point = [-1.5, 0.6, 0.0]
normal = [1.0, 0.0, 0.0]
radius = 0.5
[[tools.probes]]
radius = 0.3
keyframes = [[0.0, 0.0, 1.3, 0.0], [0.4, 0.0, 0.75, 0.0]]
""")
    built = scene.build(scene.load_scene_dict(tmp_path / "s.toml"))
    sim = built.sim
    pieces0 = sim.n_pieces
    res = simulate_export(built, 12, str(tmp_path / "out"), every=12, quiet=True, fmt="2dgs")
    n = len(cap)
    # the third object, a capture of a physical material (a shell), was cut in two by the disk cut
    # along its plane, and fell onto the ground, not through it
    assert sim.model.bodies[2].material.physical() and sim.n_pieces >= pieces0 + 1
    lo = int(sim.model.splat_start[2])
    x = sim.positions()[lo:]
    piece = np.asarray(sim.state.splat_pieces())[lo:]
    side = sim.model.host_rest_position[lo:, 0] < -1.5  # the side of the plane each splat started on
    assert not set(piece[side]) & set(piece[~side])
    assert -0.02 < x[:, 1].min() < 0.6 - 0.3 - 0.05
    # the 2DGS export holds both objects: the sphere's disks as flat Gaussians of its colour,
    # which read back as its disks (at rest, step 0)
    flat = C.read_capture(res["files"][-1])
    assert flat.layout == "2dgs" and len(flat) == sim.num_splats
    sphere = slice(n, lo)
    assert np.allclose(flat.colors[sphere], [0.2, 0.6, 0.9], atol=1e-5)
    disks, _, _ = C.load_capture_splats(res["files"][0])
    assert np.allclose(disks.radii[sphere], sim.model.host_radius[sphere], rtol=1e-4)
    out = state_gaussians(sim)
    C.write_capture(tmp_path / "pressed.ply", out)
    out = C.read_capture(tmp_path / "pressed.ply").subset(slice(0, n))
    sig = covariances(out)
    # the frames: A = [axis_u s_u / r, axis_v s_v / r, n s_n], Sigma = A A^T
    frames = {k: v[:n] for k, v in sim.frames().items()}
    g = sim.model.bodies[0].gaussians
    a = np.stack([frames["axis_u"] * g.rel_scales[:, :1], frames["axis_v"] * g.rel_scales[:, 1:2],
                  frames["normal"] / np.linalg.norm(frames["normal"], axis=1, keepdims=True)
                  * (g.rel_scales[:, 2:] * sim.model.host_radius[:n, None])], axis=2)
    expect = a @ a.transpose(0, 2, 1)
    scale = np.abs(expect).max(axis=(1, 2))
    assert np.all(np.abs(sig - expect).max(axis=(1, 2)) <= 1e-4 * scale + 1e-9)
    # and the press changed them: at rest the same formula gives the input's covariances
    rest = covariances(C.read_capture(tmp_path / "cap.ply"))
    rot, _ = kabsch(cap.positions, out.positions)
    change = np.abs(sig - rot @ rest @ rot.T).max(axis=(1, 2)) / np.abs(rest).max(axis=(1, 2))
    assert np.quantile(change, 0.95) > 0.05      # pressed: some changed by more than 5 %
    top = out.positions[:, 1] > np.quantile(out.positions[:, 1], 0.9)
    assert change[top].mean() > change[~top].mean()  # most where the probe pressed


def test_low_poly_mesh_splats_export_as_gaussians_flat_in_their_disks_planes():
    """On an 80-face icosphere the disks lie in their faces' planes while the shading
    normals lean off them (up to ~20 degrees): the exported Gaussians keep each disk's
    own frame, flat across its plane, with its radius in the plane. With the shading
    normal taken as the third axis (as before the fix) the flat axis tilted up to 23
    degrees off the disk's plane normal."""
    import trimesh
    from taichi_splat import captures, geometry
    from taichi_splat.capture_math import quaternion_matrices
    splats = geometry.sample_splats(trimesh.creation.icosphere(subdivisions=1, radius=0.5), count=2000, seed=0)
    lean = np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", splats.plane_normals, splats.normals), -1, 1)))
    assert lean.max() > 8.0
    cap = captures.mesh_gaussians(splats)
    rot = quaternion_matrices(cap.quaternions)
    scales = cap.scales
    flat = np.argmin(scales, axis=1)
    flat_axis = rot[np.arange(len(cap)), :, flat]
    tilt = np.degrees(np.arccos(np.clip(np.abs(np.einsum("nd,nd->n", flat_axis, splats.plane_normals)), -1, 1)))
    assert tilt.max() < 0.5, tilt.max()
    in_plane = np.sort(scales, axis=1)[:, 1:] / splats.radii[:, None]
    assert np.abs(in_plane / in_plane.mean() - 1).max() < 0.02 and np.ptp(in_plane) < 0.02 * in_plane.mean()
