"""Gaussian-splat captures in and out (issue 24): reading 3DGS / 2DGS / SuperSplat
compressed PLY, the import options, the errors, and the write-read round trip."""
import math
from pathlib import Path

import numpy as np
import pytest

from taichi_splat import captures as C
from taichi_splat.errors import InputError

from conftest import run_cli

SHARED = Path("/work/shared/gaussians")
MARKERS, TILE = SHARED / "axis_markers.ply", SHARED / "lod4_tile_0.ply"
needs_shared = pytest.mark.skipif(not TILE.exists(), reason="the shared capture files are not on this machine")


def at_rest(splats, rest):
    """The Gaussians of imported disks that have not moved."""
    r = splats.radii[:, None]
    return C.gaussians_from_frames(splats.positions, splats.tangent_u * r, splats.tangent_v * r, splats.normals,
                                   splats.tangent_u, splats.tangent_v, splats.normals, splats.radii, rest)


def assert_same_gaussians(a: C.Capture, b: C.Capture, tol=1e-5):
    assert len(a) == len(b)
    for name in ("positions", "log_scales", "logit_opacity", "f_dc", "f_rest"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        assert np.abs(x - y).max(initial=0.0) <= tol * max(1.0, np.abs(x).max(initial=0.0)), name
    assert (a.normals is None) == (b.normals is None)
    if a.normals is not None:
        assert np.abs(a.normals - b.normals).max() <= tol
    dots = np.abs(np.einsum("ni,ni->n", a.quaternions, b.quaternions))  # up to sign
    assert np.all(dots >= 1 - tol)


def random_capture(n=200, degree=3, two_d=False, normals=True, seed=0) -> C.Capture:
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2
    q = rng.normal(size=(n, 4))
    return C.Capture(positions=rng.normal(size=(n, 3)), log_scales=rng.uniform(-5, -2, (n, 2 if two_d else 3)),
                     quaternions=q / np.linalg.norm(q, axis=1, keepdims=True), logit_opacity=rng.uniform(-3, 5, n),
                     f_dc=rng.normal(size=(n, 3)), f_rest=rng.normal(size=(n, 3 * (k - 1))) * 0.2,
                     normals=np.zeros((n, 3)) if normals else None, layout="2dgs" if two_d else "3dgs")


def roundtrip(cap: C.Capture, tmp_path, name="in.ply") -> C.Capture:
    src = tmp_path / name
    C.write_capture(src, cap)
    read = C.read_capture(src)
    splats, rest, _ = C.capture_splats(read)
    C.write_capture(tmp_path / "out.ply", at_rest(splats, rest))
    return read, C.read_capture(tmp_path / "out.ply")


@needs_shared
@pytest.mark.parametrize("path", [MARKERS, TILE], ids=["markers", "tile"])
def test_shared_files_round_trip(path, tmp_path):
    cap = C.read_capture(path)
    splats, rest, report = C.capture_splats(cap)
    assert report.kept == len(cap) and report.sh_degree == 3
    C.write_capture(tmp_path / "out.ply", at_rest(splats, rest))
    assert_same_gaussians(cap, C.read_capture(tmp_path / "out.ply"))


@needs_shared
def test_markers_positions_colours_and_tile_quaternions():
    cap = C.read_capture(MARKERS)
    col = cap.colors
    for axis, channel in ((0, 0), (1, 1), (2, 2)):  # red along +x, green +y, blue +z
        on_axis = (cap.positions[:, axis] > 0.1) & (np.abs(np.delete(cap.positions, axis, 1)).max(1) < 1e-6)
        assert on_axis.sum() >= 3
        assert np.all(col[on_axis, channel] > 0.9) and np.all(np.delete(col[on_axis], channel, 1) < 0.1)
    tile = C.read_capture(TILE)
    assert np.allclose(np.linalg.norm(tile.quaternions, axis=1), 1.0)  # stored norms 0.76-1.65


@pytest.mark.parametrize("degree,two_d,normals", [(0, False, True), (3, False, False), (0, True, True), (3, True, False)])
def test_project_files_round_trip(degree, two_d, normals, tmp_path):
    read, back = roundtrip(random_capture(degree=degree, two_d=two_d, normals=normals), tmp_path)
    assert read.sh_degree == degree and read.two_d == two_d
    assert_same_gaussians(read, back)


def test_mesh_writes_gaussians_that_read_back_as_its_disks(tmp_path):
    from taichi_splat import geometry
    mesh, label = geometry.load_mesh("sphere", size=0.5)
    splats = geometry.sample_splats(mesh, count=300, seed=0, label=label)
    for two_d in (False, True):
        path = tmp_path / f"m{int(two_d)}.ply"
        C.write_capture(path, C.mesh_gaussians(splats, sh_degree=3, two_d=two_d))
        disks, rest, report = C.load_capture_splats(path)
        assert report.layout == ("2dgs" if two_d else "3dgs") and report.sh_degree == 3
        assert np.allclose(disks.positions, splats.positions, atol=1e-6)
        assert np.allclose(disks.radii, splats.radii, rtol=1e-5)
        assert np.all(np.abs(np.einsum("ni,ni->n", disks.normals, splats.normals)) > 1 - 1e-5)
        # the colour comes back (degree 0 term) and the higher degrees are zero
        assert np.allclose(C.Capture.colors.fget(C.read_capture(path)), np.clip(splats.colors if splats.colors
                                                                               is not None else 0.8, 0, 1), atol=1e-5)


def pack_supersplat(cap: C.Capture, path, with_sh=True):
    """A SuperSplat compressed PLY of `cap`, packed as splat-transform's compressed-chunk.ts does."""
    n = len(cap)
    chunks = (n + 255) // 256
    ci = np.arange(n) // 256

    def norm(v):
        lo = np.array([v[ci == c].min(0) for c in range(chunks)])
        hi = np.array([v[ci == c].max(0) for c in range(chunks)])
        span = np.where(hi - lo < 1e-5, 1.0, hi - lo)
        return np.clip(np.where((hi - lo < 1e-5)[ci], 0.0, (v - lo[ci]) / span[ci]), 0, 1), lo, hi

    def unorm(t, bits):
        return np.clip(np.floor(t * ((1 << bits) - 1) + 0.5), 0, (1 << bits) - 1).astype(np.uint32)

    def p111011(t):
        return unorm(t[:, 0], 11) << 21 | unorm(t[:, 1], 10) << 11 | unorm(t[:, 2], 11)

    pt, plo, phi = norm(cap.positions)
    st, slo, shi = norm(cap.log_scales)
    ct, clo, chi = norm(0.5 + C.C0 * cap.f_dc)
    q = cap.quaternions.copy()
    largest = np.argmax(np.abs(q), axis=1)
    q *= np.where(q[np.arange(n), largest] < 0, -1.0, 1.0)[:, None]
    rot = largest.astype(np.uint32)
    for i in range(4):
        packed = unorm(q[:, i] * math.sqrt(2) * 0.5 + 0.5, 10)
        rot = np.where(largest == i, rot, (rot << 10) | packed)
    color = unorm(ct[:, 0], 8) << 24 | unorm(ct[:, 1], 8) << 16 | unorm(ct[:, 2], 8) << 8 | unorm(cap.opacity, 8)
    chunk_cols = [f"min_{a}" for a in "xyz"] + [f"max_{a}" for a in "xyz"] + [f"min_scale_{a}" for a in "xyz"] + \
        [f"max_scale_{a}" for a in "xyz"] + [f"min_{a}" for a in "rgb"] + [f"max_{a}" for a in "rgb"]
    chunk = np.zeros(chunks, [(c, "<f4") for c in chunk_cols])
    for block, names in ((plo, chunk_cols[0:3]), (phi, chunk_cols[3:6]), (slo, chunk_cols[6:9]), (shi, chunk_cols[9:12]),
                         (clo, chunk_cols[12:15]), (chi, chunk_cols[15:18])):
        for j, c in enumerate(names):
            chunk[c] = block[:, j]
    vert = np.zeros(n, [(c, "<u4") for c in ("packed_position", "packed_rotation", "packed_scale", "packed_color")])
    vert["packed_position"], vert["packed_rotation"] = p111011(pt), rot
    vert["packed_scale"], vert["packed_color"] = p111011(st), color
    k = cap.f_rest.shape[1]
    header = ["ply", "format binary_little_endian 1.0", f"element chunk {chunks}"] + \
        [f"property float {c}" for c in chunk_cols] + [f"element vertex {n}"] + \
        [f"property uint {c}" for c in vert.dtype.names]
    blobs = [chunk.tobytes(), vert.tobytes()]
    if with_sh and k:
        sh = np.zeros(n, [(f"f_rest_{i}", "u1") for i in range(k)])
        for i in range(k):
            sh[f"f_rest_{i}"] = np.clip(np.floor((cap.f_rest[:, i] / 8 + 0.5) * 256), 0, 255)
        header += [f"element sh {n}"] + [f"property uchar f_rest_{i}" for i in range(k)]
        blobs.append(sh.tobytes())
    Path(path).write_bytes(("\n".join(header + ["end_header"]) + "\n").encode() + b"".join(blobs))


def test_supersplat_compressed_reads_within_its_quantisation(tmp_path):
    cap = random_capture(n=600, degree=1, normals=False, seed=3)  # 3 chunks, the last one partial
    pack_supersplat(cap, tmp_path / "c.ply")
    back = C.read_capture(tmp_path / "c.ply")
    assert back.layout == "supersplat" and len(back) == 600 and back.sh_degree == 1
    span = np.ptp(cap.positions, axis=0)
    assert np.all(np.abs(back.positions - cap.positions) <= span / 1023 + 1e-6)
    assert np.all(np.abs(back.log_scales - cap.log_scales) <= np.ptp(cap.log_scales, axis=0) / 1023 + 1e-6)
    assert np.all(np.abs(np.einsum("ni,ni->n", back.quaternions, cap.quaternions)) > 1 - 1e-4)
    assert np.abs(back.colors - np.clip(cap.colors, 0, None)).max() < 0.03
    assert np.abs(back.opacity - cap.opacity).max() < 0.005
    assert np.abs(back.f_rest - cap.f_rest).max() < 8 / 256 + 1e-6
    splats, rest, report = C.capture_splats(back)
    assert report.layout == "supersplat" and len(splats) == 600


def write_vertex(path, names, n=4, fmt="binary_little_endian", values=None):
    header = ["ply", f"format {fmt} 1.0", f"element vertex {n}"] + [f"property float {c}" for c in names] + ["end_header"]
    data = np.zeros((n, len(names)), "<f4") if values is None else values.astype("<f4")
    Path(path).write_bytes(("\n".join(header) + "\n").encode() + data.tobytes())


GS = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
      "rot_0", "rot_1", "rot_2", "rot_3"]


def test_bad_files_name_the_file_and_property(tmp_path):
    p = tmp_path / "a.ply"
    write_vertex(p, [c for c in GS if c != "rot_2"])
    with pytest.raises(InputError, match=r"a\.ply.*rot_2"):
        C.read_capture(p)
    write_vertex(p, GS, fmt="ascii")
    with pytest.raises(InputError, match=r"a\.ply.*ascii.*binary_little_endian"):
        C.read_capture(p)
    write_vertex(p, GS + [f"f_rest_{i}" for i in range(7)])
    with pytest.raises(InputError, match=r"a\.ply: 7 f_rest"):
        C.read_capture(p)
    write_vertex(p, GS)  # all zero: a zero quaternion
    with pytest.raises(InputError, match=r"a\.ply: rot_0\.\.rot_3 is a zero quaternion at vertex 0"):
        C.read_capture(p)
    p.write_bytes(p.read_bytes()[:-20])
    with pytest.raises(InputError, match=r"a\.ply: truncated"):
        C.read_capture(p)
    write_vertex(p, ["x", "y", "z", "nx", "ny", "nz", "radius"])
    with pytest.raises(InputError, match=r"a\.ply: not a Gaussian-splat PLY"):
        C.read_capture(p)


def test_gaussian_file_as_mesh_points_to_splats(tmp_path):
    C.write_capture(tmp_path / "cap.ply", random_capture(n=20, degree=0))
    (tmp_path / "s.toml").write_text('[[objects]]\nmesh = "cap.ply"\n')
    r = run_cli("simulate", str(tmp_path / "s.toml"), "--steps", "0")
    assert r.returncode == 2
    assert "cap.ply" in r.stderr and "is a Gaussian-splat capture, not a mesh" in r.stderr and "splats =" in r.stderr
    (tmp_path / "s.toml").write_text('[[objects]]\nsplats = "gone.ply"\n')
    r = run_cli("simulate", str(tmp_path / "s.toml"), "--steps", "0")
    assert r.returncode == 2 and "s.toml: objects[0]:" in r.stderr and "gone.ply: no such Gaussian-splat file" in r.stderr


def test_options_opacity_crop_component_and_up():
    cap = random_capture(n=400, degree=0, seed=5)
    rng = np.random.default_rng(1)
    cap.positions[:300] = rng.normal(size=(300, 3)) * 0.1           # one body
    cap.positions[300:] = rng.normal(size=(100, 3)) * 0.1 + [3, 0, 0]  # a stand beside it
    cap.log_scales[:] = math.log(0.05)
    cap.logit_opacity[:] = 3.0
    cap.logit_opacity[:10] = -8.0                                   # faint floaters
    splats, rest, rep = C.capture_splats(cap, C.ImportOptions(min_opacity=0.01))
    assert rep.dropped_opacity == 10 and len(splats) == 390 and len(rest) == 390
    _, _, rep = C.capture_splats(cap, C.ImportOptions(largest_component=True))
    assert rep.dropped_components == 100 and rep.kept == 290
    _, _, rep = C.capture_splats(cap, C.ImportOptions(crop_min=(-1, -1, -1), crop_max=(1, 1, 1)))
    assert rep.dropped_crop == 100
    down, _, _ = C.capture_splats(cap, C.ImportOptions(up="-y", min_opacity=0.0))
    assert np.allclose(down.positions, cap.positions * [1, -1, -1], atol=1e-6)
    zup, _, _ = C.capture_splats(cap, C.ImportOptions(up="+z", min_opacity=0.0))
    assert np.allclose(zup.positions[:, 1], cap.positions[:, 2], atol=1e-6)
    with pytest.raises(InputError, match="no Gaussian is left"):
        C.capture_splats(cap, C.ImportOptions(min_opacity=1.0))


def test_disk_in_the_plane_of_the_two_largest_axes_and_the_loss_reported():
    cap = random_capture(n=50, degree=0, seed=2)
    cap.log_scales[:] = np.log([0.01, 0.04, 0.02])     # largest along the file's y axis, smallest along x
    splats, rest, rep = C.capture_splats(cap, C.ImportOptions(min_opacity=0.0))
    rot = C.quaternion_matrices(cap.quaternions)
    assert np.allclose(np.abs(np.einsum("ni,ni->n", splats.normals, rot[:, :, 0])), 1, atol=1e-6)
    assert np.allclose(np.abs(np.einsum("ni,ni->n", splats.tangent_u, rot[:, :, 1])), 1, atol=1e-6)
    assert np.allclose(splats.radii, C.DISK_SIGMAS * math.sqrt(0.04 * 0.02), rtol=1e-5)
    assert rep.thickness_ratio_median == pytest.approx(0.5) and rep.anisotropy_median == pytest.approx(2.0)
    assert "smallest/middle axis: median 0.500" in rep.line()


def test_sh_rotation_turns_the_colour_function():
    rng = np.random.default_rng(0)
    sh = rng.normal(size=(5, 16, 3))
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    a = 1.1
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k
    turned = C.rotate_sh(sh, rot)
    d = rng.normal(size=(5, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.allclose(C.sh_colors(turned, d @ rot.T), C.sh_colors(sh, d), atol=1e-9)


def test_scene_object_and_cli_import(tmp_path):
    C.write_capture(tmp_path / "cap.ply", random_capture(n=120, degree=1, seed=4))
    (tmp_path / "s.toml").write_text('[render]\nresolution = [64, 48]\n[[objects]]\nsplats = "cap.ply"\n'
                                     'size = 0.3\nposition = [0, 0.6, 0]\nclusters = 4\n'
                                     '[objects.capture]\nmin_opacity = 0.5\n')
    r = run_cli("simulate", str(tmp_path / "s.toml"), "--steps", "0")
    assert r.returncode == 0, r.stderr
    assert '"splats": ' in r.stdout and "Gaussians (SH degree 1) as disks" in r.stderr and "below min_opacity" in r.stderr
    r = run_cli("splat", str(tmp_path / "cap.ply"), "-o", str(tmp_path / "disks.ply"))
    assert r.returncode == 0, r.stderr
    from taichi_splat.geometry import read_splats_ply
    disks, _ = read_splats_ply(tmp_path / "disks.ply")
    assert len(disks) == 120 - int((C.read_capture(tmp_path / "cap.ply").opacity < 1 / 255).sum())
