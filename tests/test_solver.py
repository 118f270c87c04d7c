"""Solver tests: NumPy reference match, conservation, elasticity, plasticity,
fracture, cuts, stability, determinism, splat frames, tools and obstacles.

Every Simulation compiles its kernels (~4 s), so each scene below is built once
(module fixtures) and holds several objects, one per property checked.
"""
import numpy as np
import pytest
import taichi as ti

import numpy_reference as ref
from taichi_splat import geometry, runtime
from taichi_splat.contact import Box, Environment, Grabber, Plane, Probe, Sphere
from taichi_splat.errors import InputError
from taichi_splat.model import Body, Material
from taichi_splat.solver import ROTATION_ITERATIONS, Simulation, extract_rotation, quat_to_matrix

EPS32 = float(np.finfo(np.float32).eps)


# ---------------------------------------------------------------------- helpers
def rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def matrix_quat(m):
    """Unit quaternion (w, x, y, z) of a rotation matrix away from 180 degrees."""
    w = np.sqrt(max(1e-12, 1 + np.trace(m))) / 2
    return np.array([w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w)])


def translate(d):
    m = np.eye(4)
    m[:3, 3] = d
    return m


_SPHERES = {}


def sphere_splats(count=1000, radius=0.5, at=(0.0, 0.0, 0.0)):
    if (count, radius) not in _SPHERES:
        mesh, _ = geometry.load_mesh("sphere", size=radius)
        _SPHERES[count, radius] = (geometry.sample_splats(mesh, count=count), mesh.area)
    splats, area = _SPHERES[count, radius]
    return splats.transformed(translate(at)), area


def sphere_body(at, material, count=1000, clusters=25, radius=0.5, **kw):
    splats, area = sphere_splats(count, radius, at)
    return Body.from_splats(splats, clusters, area=area, material=material, **kw)


def procrustes_residual(x, rest):
    """RMS distance of x to rest after the best rigid motion, over the rest size."""
    a, b = x - x.mean(0), rest - rest.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    r = u @ np.diag([1, 1, d]) @ vt  # maps b onto a
    return float(np.sqrt(((a - b @ r.T) ** 2).sum(1).mean()) / np.ptp(rest, axis=0).max())


def body_slice(sim, o):
    s = sim.model.splat_start
    return slice(int(s[o]), int(s[o + 1]))


def point_set(seed=0, n=64, k=4, per=28):
    """A non-degenerate 3D point cloud with k overlapping clusters (CSR)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.5, 0.5, (n, 3)) * [1.0, 0.8, 0.6]
    centres = x[rng.choice(n, k, replace=False)]
    d = np.linalg.norm(x[:, None] - centres[None], axis=2)
    members = [set(np.argsort(d[:, c])[:per].tolist()) for c in range(k)]
    for i in range(n):
        members[int(np.argmin(d[i]))].add(i)
    offsets = np.concatenate([[0], np.cumsum([len(m) for m in members])])
    return x, offsets, np.concatenate([sorted(m) for m in members])


# ---------------------------------------------------------------------- 1. NumPy reference
REF_CASES = [  # (mode, plastic, centred, volume)
    ("rigid", False, True, True), ("linear", False, True, True), ("linear", False, True, False),
    ("quadratic", False, True, True), ("quadratic", False, False, True),
    ("linear", True, True, True), ("quadratic", True, True, True)]
REF_PARAMS = dict(alpha=0.7, beta=0.6)
REF_DRAG = 0.5  # 1/s
PLASTIC = (0.01, 20.0, 0.6)


def test_one_step_matches_numpy_reference():
    """One substep of every mode (points, no moments) against the float64 reference,
    from a deformed state (non-uniform stretch, bend, noise, rotation, velocities,
    non-identity plastic state), to 1e-5 relative. Objects overlap in space with
    piece collisions off, so that float32 positions all have the same resolution."""
    x0, off, mem = point_set()
    n, k = len(x0), len(off) - 1
    bodies = [Body.from_arrays(x0, offsets=off, members=mem, primitive="points",
                               material=Material(mode=mode, plastic=pl, centred_quadratic=c, volume_preserve=vol,
                                                 yield_=PLASTIC[0], creep=PLASTIC[1], max_plastic=PLASTIC[2],
                                                 moments=False, solid=0.0, damping=0.0, drag=REF_DRAG,
                                                 **REF_PARAMS))
              for mode, pl, c, vol in REF_CASES]
    h = 1 / 60
    sim = Simulation(bodies, Environment(ground=None, piece_collisions=False), dt=h, substeps=1, gravity=(0, -9.81, 0))
    rng = np.random.default_rng(1)
    f = rotation([1, 2, 3], 0.9) @ np.diag([1.25, 0.85, 1.05])
    xs = [(x0 + 0.3 * x0 ** 2 * [1, -1, 0.5]) @ f.T + rng.normal(0, 0.03, (n, 3)) + [0.0, 0.2, -0.1]
          for _ in REF_CASES]
    x = np.concatenate(xs).astype(np.float32)
    v = rng.normal(0, 0.2, x.shape).astype(np.float32)
    sps = []
    for _, pl, _, _ in REF_CASES:
        s = np.eye(3) + rng.normal(0, 0.08, (k, 3, 3))
        sps.append((s / np.cbrt(np.linalg.det(s))[:, None, None]) if pl else np.tile(np.eye(3), (k, 1, 1)))
    sp = np.concatenate(sps).astype(np.float32)
    sim.state.position.from_numpy(x)
    sim.state.velocity.from_numpy(v)
    sim.state.plastic.from_numpy(sp)
    sim.converge_rotations()
    sim.step(1)
    xt, vt = sim.positions().astype(np.float64), sim.state.velocities().astype(np.float64)
    spt = sim.state.plastic.to_numpy().astype(np.float64)
    m = ref.Memberships(x0, np.ones(n), mem, np.repeat(np.arange(k), np.diff(off)), k)
    results = []
    for o, (mode, pl, c, vol) in enumerate(REF_CASES):
        sl, sk = body_slice(sim, o), slice(o * k, (o + 1) * k)
        pull, drag = closed_form_pull(REF_PARAMS["alpha"], h), -np.expm1(-REF_DRAG * h)  # not the code's
        xr, vr, spr, _ = ref.step(x[sl], v[sl], m, mode=mode, h=h, gravity=(0, -9.81, 0), alpha=pull, beta=REF_PARAMS["beta"],
                                  drag=drag, plastic=PLASTIC if pl else None, sp=sp[sk], centred=c, volume=vol)
        ex = np.abs(xt[sl] - xr).max() / np.abs(xr).max()
        ev = np.abs(vt[sl] - vr).max() / np.abs(vr).max()
        es = np.abs(spt[sk] - spr).max()
        assert ex < 1e-5 and ev < 1e-5 and es < 1e-5, (mode, pl, c, vol, ex, ev, es)
        if pl:
            assert np.abs(spr - sp[sk]).max() > 1e-3  # the plastic flow acted
        results.append(vr)
    # Every variant differs from the others: each term matters at this state.
    for a in range(len(results)):
        for b in range(a + 1, len(results)):
            assert np.abs(results[a] - results[b]).max() > 1e-3 * np.abs(results[a]).max(), (REF_CASES[a], REF_CASES[b])


def closed_form_pull(alpha, h, h0=1.0 / 120.0):
    """alpha is the pull at the reference substep h0 = 1/120 s of a mode of angular
    frequency w, w h0 = 2 asin(sqrt(alpha) / 2) (symplectic Euler with v += pull (g - x) / h
    oscillates at w when pull = 4 sin^2(w h / 2)); capped at a full projection."""
    w = 2.0 * np.arcsin(np.sqrt(alpha) / 2.0) / h0
    return min(1.0, 4.0 * np.sin(0.5 * w * h) ** 2)


@pytest.mark.parametrize("alpha", [0.05, 0.3, 0.9])
def test_pull_is_the_closed_form_of_alpha(alpha):
    for h in (1 / 480, 1 / 120, 1 / 60, 1 / 24):
        pull, damp, drag = Material(alpha=alpha, damping=2.0, drag=0.5).step_factors(h)
        assert pull == pytest.approx(closed_form_pull(alpha, h), rel=1e-9), (alpha, h)
        assert damp == pytest.approx(1 - np.exp(-2.0 * h)) and drag == pytest.approx(1 - np.exp(-0.5 * h))
    assert Material(alpha=alpha).step_factors(1 / 120)[0] == pytest.approx(alpha, rel=1e-12)


# ---------------------------------------------------------------------- 2. free flight
FREE_MATERIALS = [
    ("rigid", Material(mode="rigid", damping=0.0, alpha=0.8)),
    ("linear", Material(mode="linear", damping=0.0, alpha=0.5, beta=0.5)),
    ("quadratic", Material(mode="quadratic", damping=0.0, alpha=0.5, beta=0.5)),
    ("quadratic_plastic", Material(mode="quadratic", damping=0.0, plastic=True, yield_=0.02, creep=5.0)),
    ("linear_points", Material(mode="linear", damping=0.0, moments=False)),
]
# 960 substeps; a quarter on arch vulkan, where test_vulkan runs the momentum test on Mesa's
# software lavapipe (~0.35 s a step here: 89 of the Vulkan run's 148 s at 240 steps). The
# momentum bound scales with the substeps taken.
FREE_STEPS = 60 if runtime.default_arch() == "vulkan" else 240


@pytest.fixture(scope="module")
def free_flight():
    return make_free_flight()


def make_free_flight():
    """No gravity, no damping, no ground: objects with different materials in one
    simulation, each spinning, translating and deformed (stretched) at the start."""
    bodies = []
    for o, (name, mat) in enumerate(FREE_MATERIALS):
        bodies.append(sphere_body((3.0 * o, 0, 0), mat, primitive="points" if name.endswith("points") else "splats"))
    sim = Simulation(bodies, Environment(ground=None, piece_collisions=False), dt=1 / 60, substeps=4, gravity=(0, 0, 0))
    rng = np.random.default_rng(3)
    rest = sim.model.host_rest_position
    x, v = rest.copy(), np.zeros_like(rest)
    for o in range(len(bodies)):
        sl = body_slice(sim, o)
        c = rest[sl].mean(0)
        omega, vel = rng.normal(0, 1.0, 3), rng.normal(0, 1.0, 3)
        v[sl] = vel + np.cross(omega, rest[sl] - c)
        if FREE_MATERIALS[o][0] != "rigid":  # stretched along x, squashed along y
            x[sl] = c + (rest[sl] - c) * [1.25, 0.85, 1.0]
            v[sl] += rng.normal(0, 0.1, v[sl].shape)
    sim.state.position.from_numpy(x.astype(np.float32))
    sim.state.velocity.from_numpy(v.astype(np.float32))
    sim.converge_rotations()
    p0 = [sim.model.host_mass[body_slice(sim, o), None] * sim.state.velocities()[body_slice(sim, o)]
          for o in range(len(bodies))]
    history = {"p0": [p.sum(0) for p in p0], "abs0": [np.abs(p).sum() for p in p0], "frames": None}
    sim.step(1)
    history["frames"] = {k: a.copy() for k, a in sim.frames().items()}
    history["x1"] = sim.positions().copy()
    history["x_rigid0"] = x[body_slice(sim, 0)].copy()
    sim.step(FREE_STEPS - 1)
    return sim, history


def test_momentum_conserved_without_external_force(free_flight):
    """Centred goals conserve linear momentum exactly in every mode; in float32 each
    substep's rounding of m v is ~eps32 * sum|m v|, accumulating like a random walk
    over the substeps: allow 20 eps32 sqrt(substeps) sum|m v| (measured drift is far below)."""
    sim, hist = free_flight
    v = sim.state.velocities().astype(np.float64)
    substeps = FREE_STEPS * sim.substeps
    for o, (name, _) in enumerate(FREE_MATERIALS):
        sl = body_slice(sim, o)
        p = (sim.model.host_mass[sl, None] * v[sl]).sum(0)
        scale = max(hist["abs0"][o], np.abs(sim.model.host_mass[sl, None] * v[sl]).sum())
        tol = 20 * EPS32 * np.sqrt(substeps) * scale
        if name == "rigid":
            # A rigid body's velocities are set to its rigid motion every substep,
            # formed from float32 sums over all its splats: measured drift 1e-3 of
            # sum|m v| over these 960 substeps (see the closing note of the solid-objects issue).
            tol = 2e-3 * scale
        assert np.abs(p - hist["p0"][o]).max() < tol, (name, p, hist["p0"][o], tol)


def test_rigid_mode_preserves_distances(free_flight):
    sim, hist = free_flight
    sl = body_slice(sim, 0)
    rest = sim.model.host_rest_position[sl]
    x = sim.positions()[sl].astype(np.float64)
    idx = np.random.default_rng(0).choice(len(rest), 300, replace=False)
    d_rest = np.linalg.norm(rest[idx, None] - rest[None, idx], axis=2)
    d_now = np.linalg.norm(x[idx, None] - x[None, idx], axis=2)
    assert np.abs(d_now - d_rest).max() < 0.01 * np.ptp(rest, axis=0).max()
    # It did move: translated and turned.
    assert np.linalg.norm(x.mean(0) - rest.mean(0)) > 0.5
    assert procrustes_residual(x, rest) < 0.003


def test_several_materials_in_one_simulation(free_flight):
    """Each object follows its own material: the rigid one stays rigid while the
    deformable ones (started stretched, undamped) still deform; all stay bounded."""
    sim, _ = free_flight
    x, v = sim.positions().astype(np.float64), sim.state.velocities()
    assert np.isfinite(x).all() and np.isfinite(v).all()
    res = [procrustes_residual(x[body_slice(sim, o)], sim.model.host_rest_position[body_slice(sim, o)])
           for o in range(len(FREE_MATERIALS))]
    print("free-flight shape residuals", dict(zip([m[0] for m in FREE_MATERIALS], np.round(res, 4))))
    assert res[0] < 0.003 and min(res[1:]) > 2 * res[0]
    assert max(res) < 0.5 and np.abs(v).max() < 100


def test_stretched_splats_become_ellipses_with_unit_normals(free_flight):
    sim, hist = free_flight
    fr = hist["frames"]
    o = 1  # linear splats, stretched 1.3 along x at the start
    sl = body_slice(sim, o)
    r = sim.model.host_radius[sl]
    lu = np.linalg.norm(fr["axis_u"][sl], axis=1) / r
    lv = np.linalg.norm(fr["axis_v"][sl], axis=1) / r
    facing_z = np.abs(fr["normal"][sl][:, 2]) > 0.9  # tangent plane ~ xy: stretched in x, squashed in y
    aspect = np.maximum(lu, lv) / np.minimum(lu, lv)
    assert facing_z.sum() > 20 and np.median(aspect[facing_z]) > 1.07
    assert np.median(aspect[np.abs(fr["normal"][sl][:, 0]) > 0.9]) < np.median(aspect[facing_z])
    for o in range(len(FREE_MATERIALS) - 1):
        n = np.linalg.norm(fr["normal"][body_slice(sim, o)], axis=1)
        assert np.abs(n - 1).max() < 1e-5
    n_end = np.linalg.norm(sim.frames()["normal"][: body_slice(sim, 3).stop], axis=1)
    assert np.abs(n_end - 1).max() < 1e-5
    # Normals still point outwards after the spin (frames follow the rotation).
    x = sim.positions()
    for o in range(len(FREE_MATERIALS) - 1):
        sl = body_slice(sim, o)
        out = x[sl] - x[sl].mean(0)
        assert (np.einsum("ij,ij->i", out, sim.frames()["normal"][sl]) > 0).mean() > 0.98


# ---------------------------------------------------------------------- 3. press: elastic vs plastic
PRESS_MATERIALS = [  # (name, material); each object gets its own probe
    ("elastic", Material(mode="linear", alpha=0.3, beta=0.5, damping=2.0)),
    ("plastic_mild", Material(mode="linear", alpha=0.3, beta=0.5, damping=2.0, plastic=True, yield_=0.08, creep=2.0)),
    ("plastic_strong", Material(mode="linear", alpha=0.3, beta=0.5, damping=2.0, plastic=True, yield_=0.02, creep=8.0)),
    ("plastic_high_yield", Material(mode="linear", alpha=0.3, beta=0.5, damping=2.0, plastic=True, yield_=5.0, creep=8.0)),
    ("quadratic_plastic", Material(mode="quadratic", alpha=0.3, beta=0.5, damping=2.0, plastic=True, yield_=0.02, creep=8.0)),
]


@pytest.fixture(scope="module")
def press():
    return make_press()


def make_press():
    """Objects resting on the ground (no gravity), each pressed by a probe from above
    (to 60% of its height, held, lifted), plus one released from a squashed state."""
    bodies, probes = [], []
    for o, (_, mat) in enumerate(PRESS_MATERIALS):
        bodies.append(sphere_body((2.0 * o, 0.5, 0), mat))
        probes.append(Probe(0.3, [(0.0, (2.0 * o, 1.35, 0)), (0.4, (2.0 * o, 0.9, 0)), (0.8, (2.0 * o, 0.9, 0)),
                                  (1.2, (2.0 * o, 2.0, 0))]))
    squashed = sphere_body((-2.0, 0.5, 0), Material(mode="quadratic", alpha=0.3, beta=0.5, damping=2.0))
    bodies.append(squashed)
    sim = Simulation(bodies, Environment(ground=0.0, probes=probes), dt=1 / 60, substeps=4, gravity=(0, 0, 0))
    x = sim.model.host_rest_position.copy()
    sl = body_slice(sim, len(bodies) - 1)
    c = x[sl].mean(0)
    x[sl] = c + (x[sl] - c) * [1.25, 0.6, 1.25]
    sim.state.position.from_numpy(x.astype(np.float32))
    sim.converge_rotations()
    sim.step(48)  # pressed
    pressed = sim.positions().copy()
    sim.step(252)  # released and settled
    return sim, pressed


def test_elastic_returns_to_rest_shape(press):
    sim, pressed = press
    x = sim.positions().astype(np.float64)
    for o in (0, len(PRESS_MATERIALS)):
        sl = body_slice(sim, o)
        rest = sim.model.host_rest_position[sl]
        if o == 0:
            assert procrustes_residual(pressed[sl].astype(np.float64), rest) > 0.03  # it was pressed
        assert procrustes_residual(x[sl], rest) < 0.01


def test_plastic_press_leaves_dent_growing_with_plasticity(press):
    sim, _ = press
    x = sim.positions().astype(np.float64)
    res = {name: procrustes_residual(x[body_slice(sim, o)], sim.model.host_rest_position[body_slice(sim, o)])
           for o, (name, _) in enumerate(PRESS_MATERIALS)}
    print("press residuals", {k: round(v, 4) for k, v in res.items()})
    assert res["plastic_strong"] > 0.03 and res["quadratic_plastic"] > 0.03
    assert res["plastic_strong"] > res["plastic_mild"] > res["elastic"]
    assert res["plastic_high_yield"] < 0.01  # below the yield: no lasting dent
    # The dent is at the top, where the probe pressed.
    sl = body_slice(sim, 2)
    assert np.ptp(x[sl, 1]) < np.ptp(sim.model.host_rest_position[sl, 1]) - 0.03


def test_probe_pushes_splats_out(press):
    sim, pressed = press
    for o in range(len(PRESS_MATERIALS)):
        centre = np.array([2.0 * o, 0.9, 0])
        d = np.linalg.norm(pressed[body_slice(sim, o)] - centre, axis=1)
        assert d.min() > 0.3 - 1e-4


# ---------------------------------------------------------------------- 4. fracture and cuts
@pytest.fixture(scope="module")
def fracture():
    return make_fracture()


def make_fracture():
    """Halves of a sphere flying apart (strong / weak), and a body cut by a plane."""
    mat = lambda eps: Material(mode="linear", alpha=0.5, beta=0.3, damping=0.5, fracture=eps)  # noqa: E731
    bodies = [sphere_body((0, 0, 0), mat(0.15)), sphere_body((3, 0, 0), mat(0.15)), sphere_body((6, 0, 0), mat(0.15)),
              sphere_body((9, 0, 0), mat(0.0))]
    sim = Simulation(bodies, Environment(ground=None), dt=1 / 60, substeps=4, gravity=(0, 0, 0))
    rest = sim.model.host_rest_position
    v = np.zeros_like(rest)
    for o, speed in ((0, 8.0), (1, 0.5), (3, 8.0)):
        sl = body_slice(sim, o)
        v[sl, 0] = np.where(rest[sl, 0] > rest[sl, 0].mean(), speed, -speed)
    sim.state.velocity.from_numpy(v.astype(np.float32))
    sim.step(40)
    pieces_before_cut = sim.body_pieces()
    removed = sim.cut_plane((6.0, 0, 0), (1, 0, 0))
    cut_pieces = sim.body_pieces()
    sl = body_slice(sim, 2)
    v = sim.state.velocities()
    v[sl, 0] += np.where(rest[sl, 0] > 6.0, 0.5, -0.5)
    sim.state.velocity.from_numpy(v)
    sim.step(40)
    return sim, pieces_before_cut, removed, cut_pieces


def test_fracture_splits_above_threshold_only(fracture):
    sim, before, _, _ = fracture
    assert before[0] >= 2, before       # pulled apart fast: torn
    assert before[1] == 1, before       # slow: stays whole
    assert before[3] == 1, before       # fracture off: stays whole however fast
    assert sim.n_pieces == sum(sim.body_pieces())


def test_cut_plane_splits_body_in_two(fracture):
    sim, before, removed, after = fracture
    assert before[2] == 1 and removed > 0
    assert after[2] == 2
    # Each piece lies on one side of the plane and the halves separate.
    sl = body_slice(sim, 2)
    rest = sim.model.host_rest_position[sl]
    x = sim.positions()[sl]
    right = rest[:, 0] > 6.0
    assert x[right, 0].min() > x[~right, 0].max()
    assert np.isfinite(x).all()
    assert procrustes_residual(x[right].astype(np.float64), rest[right]) < 0.05


def test_blade_cut_splits_only_what_it_sweeps():
    """A blade edge swept through a body splits it in two along the swept plane; a
    sweep that stops halfway makes an incision (memberships cut, one piece); a slow
    sweep (duration) cuts progressively and splits the body once it is through."""
    from taichi_splat.contact import Cut
    mat = Material(mode="linear", alpha=0.5, beta=0.3, damping=1.0)
    bodies = [sphere_body((3.0 * o, 0, 0), mat) for o in range(3)]
    edge = lambda x: ((x, 1.0, -1.0), (x, 1.0, 1.0))  # noqa: E731  above the body, along z
    cuts = [Cut(0.1, edge(0.0)[0], blade_end=edge(0.0)[1], sweep=(0, -2.0, 0)),            # through
            Cut(0.1, edge(3.0)[0], blade_end=edge(3.0)[1], sweep=(0, -1.0, 0)),            # to the middle
            Cut(0.1, edge(6.0)[0], blade_end=edge(6.0)[1], sweep=(0, -2.0, 0), duration=0.4)]
    sim = Simulation(bodies, Environment(ground=None, cuts=cuts), dt=1 / 60, substeps=2, gravity=(0, 0, 0))

    def cut_count():
        total = np.bincount(sim.model.host_object[sim.model.host_mem_splat], minlength=3)
        ms, _ = sim.state.active_memberships()
        return total - np.bincount(sim.model.host_object[ms], minlength=3)

    sim.step(3)
    assert sim.body_pieces() == [1, 1, 1] and not cut_count().any()
    sim.step(15)  # t = 0.3: the slow blade is halfway down
    mid = cut_count()
    assert sim.body_pieces() == [2, 1, 1], sim.body_pieces()
    assert mid[1] > 0 and mid[2] > 0
    sim.step(24)  # t = 0.7: the slow blade is through
    end = cut_count()
    assert sim.body_pieces() == [2, 1, 2], sim.body_pieces()
    assert end[2] > mid[2] and end[1] == mid[1] and end[0] == mid[0]
    # The pieces of the cut bodies are the two sides of the swept plane.
    labels = sim.state.splat_pieces()
    for o, x_plane in ((0, 0.0), (2, 6.0)):
        sl = body_slice(sim, o)
        side = sim.model.host_rest_position[sl, 0] > x_plane
        assert len(np.intersect1d(labels[sl][side], labels[sl][~side])) == 0
    # The incision reaches down to the body's middle only: splats well below it keep
    # all their clusters.
    sl = body_slice(sim, 1)
    before = np.bincount(sim.model.host_mem_splat, minlength=sim.model.n)[sl]
    now = np.bincount(sim.state.host_mem_splat, minlength=sim.model.n)[sl]
    low = sim.model.host_rest_position[sl, 1] < -0.35  # memberships reach about a cluster across
    assert (now < before).any() and not (now < before)[low].any()
    assert np.isfinite(sim.positions()).all()


@pytest.mark.parametrize("kw,message", [
    (dict(blade_end=(1, 0, 0)), "a blade cut needs both 'blade_end' and 'sweep'"),
    (dict(sweep=(0, 1, 0)), "a blade cut needs both"),
    (dict(normal=(1, 0, 0), blade_end=(1, 0, 0), sweep=(0, 1, 0)), "needs either 'normal'"),
    (dict(blade_end=(1, 0, 0), sweep=(1, 1e-5, 0)), "not (nearly) parallel"),
    (dict(blade_end=(1, 0, 0), sweep=(0, 1, 0), radius=0.2), "'radius' = 0.2 applies to plane cuts only"),
    (dict(normal=(0, 1, 0), duration=0.5), "'duration' = 0.5 applies to blade cuts only"),
])
def test_bad_cuts_are_refused_when_made(kw, message):
    from taichi_splat.contact import Cut
    from taichi_splat.errors import InputError
    with pytest.raises(InputError, match=None) as exc:
        Cut(0.5, (0, 0, 0), **kw)
    assert message in str(exc.value) and "cut at time 0.5" in str(exc.value)


# ---------------------------------------------------------------------- 5. stability and moments
def test_stability_large_step_impact_inverted():
    """dt = 1/30 with one substep for 2000 steps: a high-speed impact on the ground,
    an inverted (mirrored) start, a plastic quadratic object, and thin-shell
    objects with and without disk moments. No NaN/inf, bounded velocities."""
    mats = [Material(mode="quadratic", alpha=0.5), Material(mode="linear", alpha=0.5),
            Material(mode="quadratic", plastic=True, alpha=0.5), Material(mode="linear", moments=True),
            Material(mode="linear", moments=False)]
    bodies = [sphere_body((2.0 * o, 1.0, 0), m, velocity=(0, -40.0, 0) if o == 0 else (0, 0, 0))
              for o, m in enumerate(mats)]
    sim = Simulation(bodies, Environment(ground=0.0), dt=1 / 30, substeps=1)
    x = sim.model.host_rest_position.copy()
    sl = body_slice(sim, 1)
    c = x[sl].mean(0)
    x[sl, 0] = 2 * c[0] - x[sl, 0]  # mirror: every cluster starts inverted
    sim.state.position.from_numpy(x.astype(np.float32))
    vmax = 0.0
    for _ in range(20):
        sim.step(100)
        v = sim.state.velocities()
        assert np.isfinite(v).all() and np.isfinite(sim.positions()).all()
        vmax = max(vmax, float(np.abs(v).max()))
    assert vmax < 100.0
    x = sim.positions()
    assert x[:, 1].min() >= -1e-4
    for o in range(len(mats)):  # nothing exploded or collapsed to a point
        ext = np.ptp(x[body_slice(sim, o)], axis=0)
        assert ext.max() < 3.0 and ext.max() > 0.3, (o, ext)


def test_disk_moments_condition_thin_clusters():
    """Surface clusters are nearly planar: A_qq is ill-conditioned along the normal
    for points; the disk second moments bound its condition number."""
    splats, area = sphere_splats(2000)
    body = Body.from_splats(splats, 200, area=area)
    from taichi_splat.model import Model
    model = Model([body])
    conds = {}
    for on in (False, True):
        rest = ref_rest = model.rest_data(model.host_mem_splat, model.host_mem_cluster)
        model.cluster_moments_on[:] = on
        rest = model.rest_data(model.host_mem_splat, model.host_mem_cluster)
        conds[on] = np.linalg.cond(np.linalg.pinv(rest["aqq_inv"]))
        del ref_rest
    print(f"A_qq condition numbers, 200 clusters of a 2000-splat sphere: points median "
          f"{np.median(conds[False]):.3g} max {conds[False].max():.3g}; disks median {np.median(conds[True]):.3g} "
          f"max {conds[True].max():.3g}")
    assert np.median(conds[True]) < 0.6 * np.median(conds[False])
    assert conds[True].max() < 0.5 * conds[False].max()


# ---------------------------------------------------------------------- 6. determinism
def test_determinism_bit_identical():
    def run():
        bodies = [sphere_body((0, 0.6, 0), Material(mode="quadratic", plastic=True, fracture=1.0), count=600,
                              clusters=15, velocity=(0, -8.0, 0)),
                  sphere_body((0.3, 2.0, 0), Material(mode="linear"), count=600, clusters=15)]
        sim = Simulation(bodies, Environment(ground=0.0))
        sim.step(60)
        return sim, sim.positions().copy()
    sim, a = run()
    _, b = run()
    assert np.array_equal(a, b)
    sim.reset()
    sim.step(60)
    assert np.array_equal(sim.positions(), a)


# ---------------------------------------------------------------------- 7. tools and obstacles
@pytest.fixture(scope="module")
def tools():
    return make_tools()


def make_tools():
    """Gravity on: objects falling onto a sphere, a box and a tilted plane; a body
    pinned at its top; a body dragged by the grab handle."""
    mat = Material(mode="linear", alpha=0.5, damping=1.0)
    bodies = [sphere_body((0, 2.0, 0), mat), sphere_body((3, 2.0, 0), mat), sphere_body((6, 1.5, 0), mat),
              sphere_body((9, 1.0, 0), mat, pinned=None), sphere_body((12, 0.5, 0), mat)]
    pin = np.zeros(len(bodies[3].splats), bool)
    pin[bodies[3].splats.positions[:, 1] > 1.35] = True
    bodies[3].pinned = pin
    env = Environment(ground=0.0, spheres=[Sphere((0, 0.6, 0), 0.5)], boxes=[Box((3, 0.4, 0), (0.6, 0.4, 0.6))],
                      planes=[Plane((6, 0.6, 0), (0.5, 1.0, 0.0))])
    sim = Simulation(bodies, env)
    out = {"min_sphere": np.inf, "in_box": 0, "below_plane": np.inf}
    sl = [body_slice(sim, o) for o in range(len(bodies))]
    nrm = np.array([0.5, 1.0, 0.0]) / np.linalg.norm([0.5, 1.0, 0.0])
    grabbed = sim.grab_begin(int(np.argmax(sim.positions()[sl[4], 1])) + sl[4].start, radius=0.3)
    start = sim.positions()[sl[4]].mean(0)
    for t in range(90):
        sim.grab_move(np.array([12.0 + 0.02 * t, 1.2 + 0.01 * t, 0]))
        sim.step(1)
        x = sim.positions()
        out["min_sphere"] = min(out["min_sphere"], np.linalg.norm(x[sl[0]] - [0, 0.6, 0], axis=1).min())
        local = np.abs(x[sl[1]] - [3, 0.4, 0])
        out["in_box"] += int((local < [0.6 - 1e-4, 0.4 - 1e-4, 0.6 - 1e-4]).all(1).sum())
        out["below_plane"] = min(out["below_plane"], ((x[sl[2]] - [6, 0.6, 0]) @ nrm).min())
    out["handle_velocity"] = sim.env.handle_vel[None].to_numpy()
    sim.grab_end()
    out["grabbed"], out["grab_start"], out["grab_end"] = grabbed, start, sim.positions()[sl[4]].mean(0)
    return sim, out


def test_obstacles_keep_splats_outside(tools):
    sim, out = tools
    assert out["min_sphere"] > 0.5 - 1e-4
    assert out["in_box"] == 0
    assert out["below_plane"] > -1e-4
    assert sim.positions()[:, 1].min() > -1e-4


def test_pins_hold_pinned_splats(tools):
    sim, _ = tools
    sl = body_slice(sim, 3)
    pinned = sim.model.host_pinned[sl]
    assert pinned.sum() > 10
    x = sim.positions()[sl]
    assert np.abs(x[pinned] - sim.model.host_rest_position[sl][pinned]).max() < 1e-6
    # The rest hangs from the pins as a solid: it sags a little, it does not fold.
    rest = sim.model.host_rest_position[sl]
    assert 1e-4 < procrustes_residual(x, rest) < 0.01


def test_grabber_drags_splats(tools):
    sim, out = tools
    assert out["grabbed"] > 3
    moved = out["grab_end"] - out["grab_start"]
    assert moved[0] > 1.0 and moved[1] > 0.3
    # Handle velocity is the frame's move over the frame time (0.02, 0.01 per 1/60 s).
    assert np.allclose(out["handle_velocity"], [1.2, 0.6, 0], atol=1e-3)


def test_scripted_grabber():
    bodies = [sphere_body((0, 0.5, 0), Material(mode="linear", damping=1.0), count=600, clusters=15)]
    grab = Grabber(point=(0, 1.0, 0), radius=0.2, start=0.0, end=1.0, keyframes=[(0.0, (0, 1.0, 0)), (1.0, (1.0, 2.0, 0))])
    sim = Simulation(bodies, Environment(ground=0.0, grabbers=[grab]))
    sim.step(60)
    assert sim.positions()[:, 0].mean() > 0.7 and sim.positions()[:, 1].max() > 1.9


def _kabsch(rest, now):
    a = (now - now.mean(0)).T @ (rest - rest.mean(0))
    u, _, vt = np.linalg.svd(a)
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def test_pinned_stalk_bends_under_a_grab_and_the_grabbed_cap_turns_with_it():
    """quadratic_wobble as shipped, 0.8 s in (the grab has pulled the top 0.4
    sideways): the stalk bends (its lateral displacement grows faster near the
    top, as a cantilever's) instead of shearing (a constant slope with a kink at
    the pin, what a linear fit of the whole piece gave: slopes 0.043 to 0.037,
    first band 23 % of the top's), and the grabbed cap turns with the stalk's
    top instead of keeping its orientation (which made a lip at its rim)."""
    from taichi_splat import scene

    built = scene.build(scene.load_scene_dict(scene.find_scene("quadratic_wobble")), resolution=(160, 120))
    sim = built.sim
    sim.step(24)
    x, x0 = sim.positions().astype(np.float64), sim.model.host_rest_position
    bands = np.linspace(0.3, 1.0, 8)
    u = np.array([(x[sel, 0] - x0[sel, 0]).mean() for sel in
                  ((x0[:, 1] >= a) & (x0[:, 1] < b) for a, b in zip(bands[:-1], bands[1:]))])
    slopes = np.diff(u)
    assert (slopes > 0).all(), f"lateral displacement by height band: {u.round(3)}"
    assert slopes[-2:].mean() > 1.4 * slopes[:2].mean(), f"slopes {slopes.round(3)}: sheared, not bent"
    assert u[0] < 0.2 * u[-1], f"lowest band moved {u[0]:.3f} of the top's {u[-1]:.3f}: a kink at the pin"
    cap = np.linalg.norm(x0 - np.array([0.0, 1.2, 0.0]), axis=1) <= 0.2
    top = (x0[:, 1] > 0.75) & (x0[:, 1] < 0.95)
    tilt = lambda sel: np.degrees(np.arccos(np.clip((np.trace(_kabsch(x0[sel], x[sel])) - 1) / 2, -1, 1)))  # noqa: E731
    assert cap.sum() > 20
    assert tilt(cap) > 0.6 * tilt(top) > 3.0, f"cap turned {tilt(cap):.1f} deg, the stalk below it {tilt(top):.1f}"


def test_normal_gradients_are_refitted_only_when_the_state_moved_on():
    """A paused viewer redraws without refitting; a step, a reset refit."""
    sim = Simulation([sphere_body((0, 0.6, 0), Material(mode="linear"), count=600, clusters=12)],
                     Environment(ground=0.0))
    sim.step(2)
    du = sim.shading_fields()["normal_gradients"][0]
    fitted = du.to_numpy()
    assert np.abs(fitted).max() > 0
    du.fill(0.0)
    sim.shading_fields()
    assert np.abs(du.to_numpy()).max() == 0  # not refitted: nothing moved
    sim.step(1)
    sim.shading_fields()
    assert np.abs(du.to_numpy()).max() > 0
    du.fill(0.0)
    sim.reset()
    sim.shading_fields()
    assert np.abs(du.to_numpy()).max() > 0


def test_splat_frames_are_formed_only_when_read_and_match_frames_formed_every_step():
    """Stepping forms no splat frames; reading them (frames(), render_fields(),
    shading_fields()) forms them from the last substep's goals. Frames never feed
    back: positions are bit-identical whether they were read every frame or not,
    and frames read once after many frames match frames read every frame."""
    def make():
        body = sphere_body((0, 0.8, 0), Material(mode="quadratic", plastic=True), count=800, clusters=16)
        probe = Probe(radius=0.25, keyframes=[(0.0, (0.0, 1.45, 0.0)), (0.4, (0.0, 1.15, 0.0))])
        sim = Simulation([body], Environment(ground=0.0, probes=[probe]), dt=1 / 60, substeps=4)
        state_axes = sim.state.axis_u.to_numpy().copy()
        return sim, state_axes
    every, _ = make()
    lazy, rest_axes = make()
    for _ in range(30):
        every.step(1)
        every.shading_fields()
    lazy.step(30)
    assert np.array_equal(lazy.state.axis_u.to_numpy(), rest_axes)  # not formed by stepping
    assert np.array_equal(every.positions(), lazy.positions())
    a, b = every.frames(), lazy.frames()
    radius = float(np.median(lazy.model.host_radius))
    moved = np.linalg.norm(b["axis_u"] - rest_axes, axis=1)
    assert np.percentile(moved, 90) > 0.05 * radius  # the frames did change (the body fell and was pressed)
    for key in ("axis_u", "axis_v", "normal"):
        assert np.abs(a[key] - b[key]).max() < 1e-4 * max(1.0, radius), key


# ---------------------------------------------------------------------- 8. rotation extraction
def test_rotation_extraction_degenerate_and_inverted():
    runtime.ensure_init()
    mats = [np.zeros((3, 3)), np.diag([1.0, 1.0, -1.0]), -np.eye(3), np.diag([1.0, 0.0, 0.0]),
            rotation([1, 1, 0], 2.5) @ np.diag([2.0, 0.5, -0.1]), np.ones((3, 3)), rotation([0, 0, 1], 3.1),
            rotation([1, 1, 0], 1.2) @ np.diag([2.0, 0.5, 0.1])]
    a = ti.Matrix.field(3, 3, ti.f32, len(mats))
    out = ti.Matrix.field(3, 3, ti.f32, len(mats))
    a.from_numpy(np.asarray(mats, np.float32))

    @ti.kernel
    def run():
        for i in range(len(mats)):
            out[i] = quat_to_matrix(extract_rotation(a[i], ti.Vector([1.0, 0.0, 0.0, 0.0]), 50, 0.0))
    run()
    r = out.to_numpy().astype(np.float64)
    assert np.isfinite(r).all()
    for m, ri in zip(mats, r):
        assert np.abs(ri @ ri.T - np.eye(3)).max() < 1e-5
        assert abs(np.linalg.det(ri) - 1) < 1e-5
    # Warm-start use (within ~90 deg of the start): the polar rotation is found (SVD with det fix).
    for idx in (6, 7):
        assert np.abs(r[idx] - ref.polar_rotation(mats[idx])).max() < 1e-4


def extraction_errors(mats, starts, iterations):
    """Largest entry error against the SVD polar rotation of each matrix, after
    extract_rotation warm-started from `starts` (rotation matrices)."""
    a = ti.Matrix.field(3, 3, ti.f32, len(mats))
    q0 = ti.Vector.field(4, ti.f32, len(mats))
    out = ti.Matrix.field(3, 3, ti.f32, len(mats))
    a.from_numpy(np.asarray(mats, np.float32))
    q0.from_numpy(np.asarray([matrix_quat(m) for m in starts], np.float32))

    @ti.kernel
    def run(iterations: ti.i32):
        for i in range(len(mats)):
            out[i] = quat_to_matrix(extract_rotation(a[i], q0[i], iterations, 0.0))
    run(iterations)
    return [np.abs(r - ref.polar_rotation(m)).max() for r, m in zip(out.to_numpy().astype(np.float64), mats)]


def test_rotation_extraction_converges_in_few_iterations_on_thin_clusters():
    """Warm-started from last substep's rotation, a thin (flat) cluster's rotation
    is found in 3 iterations (Newton steps): Mueller's step alone converges
    linearly there, halving the error per iteration (about 15 for this start)."""
    runtime.ensure_init()
    rng = np.random.default_rng(7)
    mats, starts = [], []
    for _ in range(64):
        axis = rng.normal(size=3)
        target = rotation(axis, rng.uniform(0, np.pi))
        thin = np.diag([1.0, rng.uniform(0.3, 1.0), rng.uniform(0.0, 0.02)])   # a flat patch's spread
        mats.append(target @ rotation(rng.normal(size=3), 0.02) @ thin)         # slightly deformed
        starts.append(target @ rotation(rng.normal(size=3), 0.01))             # a substep away
    err = extraction_errors(mats, starts, 3)
    assert max(err) < 2e-6, max(err)


def test_rotation_extraction_stops_early_only_when_converged():
    """The extraction stops after a Newton step whose cube, scaled by the Hessian's
    conditioning, is below the tolerance (one evaluation per cluster per substep
    at rest and in slow motion). Warm-started 1e-4 to 3e-2 rad away, round, flat
    and needle-like clusters must still end within float32 reach of the SVD polar
    rotation (the slack would show as errors of 1e-5 to 5e-5 after one step at 3e-2)."""
    runtime.ensure_init()
    rng = np.random.default_rng(11)
    mats, starts = [], []
    for spread in ([1.0, 0.85, 0.85], [1.0, 0.6, 0.01], [1.0, 0.1, 0.01]):   # round, flat, needle
        for dist in (1e-4, 1e-3, 3e-3, 1e-2, 3e-2):
            for _ in range(16):
                m = rotation(rng.normal(size=3), rng.uniform(0, np.pi)) @ rotation(rng.normal(size=3), 0.05) @ np.diag(spread)
                mats.append(m)
                starts.append(ref.polar_rotation(m) @ rotation(rng.normal(size=3), dist))
    err = extraction_errors(mats, starts, ROTATION_ITERATIONS)
    assert max(err) < 1.5e-6, max(err)


def test_disk_cut_cuts_only_inside_its_disk():
    """A plane cut with radius > 0 removes only memberships whose crossing lies
    within the radius of its point: a disk over the top of a sphere makes an
    incision there (one piece), nothing below it is cut; the same plane without a
    radius splits the sphere."""
    mat = Material(mode="linear", alpha=0.5, beta=0.3, damping=1.0)
    sim = Simulation([sphere_body((0.0, 0, 0), mat), sphere_body((3.0, 0, 0), mat)],
                     Environment(ground=None), dt=1 / 60, substeps=2, gravity=(0, 0, 0))
    before = np.bincount(sim.model.host_mem_splat, minlength=sim.model.n)
    disk = sim.cut_plane((0.0, 0.5, 0.0), (1.0, 0.0, 0.0), radius=0.25)
    whole = sim.cut_plane((3.0, 0.0, 0.0), (1.0, 0.0, 0.0))
    sim.step(2)
    assert disk > 0 and whole > disk
    assert sim.body_pieces() == [1, 2]
    now = np.bincount(sim.state.host_mem_splat, minlength=sim.model.n)
    sl = body_slice(sim, 0)
    rest = sim.model.host_rest_position[sl]
    cut = (now < before)[sl]
    # Memberships reach about a cluster across, so splats a little outside the disk
    # lose some; those well away from it (the lower half) keep all theirs.
    assert cut.any() and not cut[rest[:, 1] < 0.0].any()


def test_friction_and_restitution_do_what_they_say():
    """Two boxes sliding at 2 m/s on the ground: friction 0.8 stops one sooner than 0.1
    (1.87 m against 0.22 m here); two spheres dropped from 0.5: restitution 0.8 rebounds
    higher than 0 (6.3 cm against 2.8 cm here)."""
    from taichi_splat import scene
    objs = [{"shape": "box", "size": 0.2, "count": 600, "clusters": 6, "position": [0.0, 0.0, 2.0 * i],
             "above_ground": 0.0, "velocity": [2.0, 0.0, 0.0], "material": {"friction": mu}}
            for i, mu in enumerate((0.1, 0.8))]
    objs += [{"shape": "sphere", "size": 0.2, "count": 600, "clusters": 6, "position": [4.0, 0.0, 2.0 * i],
              "above_ground": 0.5, "material": {"restitution": e}} for i, e in enumerate((0.0, 0.8))]
    sim = scene.build(scene.parse_scene({"render": {"fps": 30}, "objects": objs})).sim
    ids, x0 = sim.model.host_object, sim.positions()
    rebound, landed = [0.0, 0.0], [False, False]
    for _ in range(45):
        sim.step(1)
        x = sim.positions()
        for k, o in enumerate((2, 3)):
            low = float(x[ids == o, 1].min())
            landed[k] = landed[k] or low < 0.01
            if landed[k]:
                rebound[k] = max(rebound[k], low)
    slid = [float(x[ids == o, 0].mean() - x0[ids == o, 0].mean()) for o in (0, 1)]
    assert slid[0] > 3.0 * slid[1] > 0, slid
    assert all(landed) and rebound[1] > 1.5 * rebound[0], rebound


def test_pile_objects_stay_apart_through_their_proxies():
    """The shipped `pile` (six rubber balls, six rigid cubes dropped on each other):
    no object starts inside another, and after 3 s none is inside another deeper than
    20 % of its half size (measured 9 %: the cluster-sphere proxies keep them apart),
    none below the ground. Depth: the other objects' splats mapped into each object's
    rest frame by its best rigid fit (ball: distance from the centre over the radius;
    cube: the largest |coordinate| over the half extent; 1 = on its surface)."""
    from taichi_splat import scene
    from taichi_splat.metrics import best_rigid_fit
    sim = scene.build(scene.load_scene_dict(scene.find_scene("pile"))).sim
    ids, rest = sim.model.host_object, sim.model.host_rest_position

    def shallowest():
        x = sim.positions()
        out = []
        for b in range(sim.model.n_objects):
            r, t = best_rigid_fit(rest[ids == b], x[ids == b])
            c0 = rest[ids == b].mean(0)
            half = np.abs(rest[ids == b] - c0).max(0)
            local = (x[ids != b] - t) @ r - c0
            box = sim.model.bodies[b].name.startswith("cube")
            out.append(float((np.abs(local / half).max(1) if box else np.linalg.norm(local, axis=1) / half.max()).min()))
        return np.array(out)

    assert (shallowest() >= 1.0).all()
    sim.step(90)
    depth = shallowest()
    assert (depth >= 0.8).all(), depth
    assert sim.positions()[:, 1].min() > -0.01


def test_disks_lie_on_a_coarse_mesh_s_faces_and_shade_smoothly_while_it_moves():
    """On an 80-face icosphere (faces about three spacings across at 2000 splats) each
    disk lies in its face's plane (geometry/fit.py disk_normals), where its smooth shading
    normal leans off it by up to half the 23 degrees between faces; spun, the drawn
    normals stay the smooth ones turned with the body, not the faces' (a solver
    that took u x v for the normal, as it once did, shades the sphere faceted)."""
    import trimesh
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    splats = geometry.sample_splats(mesh, count=2000, seed=0)
    _, _, tri = trimesh.proximity.closest_point(mesh, splats.positions.astype(np.float64))
    plane = splats.plane_normals
    on_face = np.einsum("nd,nd->n", plane, mesh.face_normals[tri]) > np.cos(np.radians(0.5))
    assert on_face.mean() > 0.99, on_face.mean()
    lean = np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", plane, splats.normals), -1, 1)))
    assert lean.max() > 8.0 and np.percentile(lean, 50) > 2.0, (lean.max(), np.percentile(lean, 50))

    body = Body.from_splats(splats, 25, material=Material(mode="linear", damping=0.0, alpha=0.5, beta=0.5))
    sim = Simulation([body], Environment(ground=None), dt=1 / 60, substeps=4, gravity=(0, 0, 0))
    # built without quadratic or plastic objects, its kernels hold neither: asking for them is refused
    for mode, plastic in (("quadratic", False), ("linear", True)):
        with pytest.raises(InputError, match="built without"):
            sim.model.switch_mode(0, mode, plastic)
    rest = sim.model.host_rest_position
    c = rest.mean(0)
    sim.state.velocity.from_numpy(np.cross([0.0, 2.0, 1.0], rest - c).astype(np.float32))
    sim.step(30)
    x = sim.positions().astype(np.float64)
    a, b = x - x.mean(0), rest - c
    u, _, vt = np.linalg.svd(a.T @ b)
    turn = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
    assert np.degrees(np.arccos((np.trace(turn) - 1) / 2)) > 20  # it did turn
    frames = sim.frames()
    drawn = frames["normal"].astype(np.float64)
    smooth_turned = sim.model.host_normal @ turn.T
    planes_now = np.cross(frames["axis_u"], frames["axis_v"]).astype(np.float64)
    planes_now /= np.linalg.norm(planes_now, axis=1, keepdims=True)
    err = np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", drawn, smooth_turned), -1, 1)))
    off_plane = np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", drawn, planes_now), -1, 1)))
    # measured: 0.05 / 0.12 degrees (median / 99th percentile) from the turned smooth
    # normals; a median 9.4 degrees off the disks' planes
    assert np.percentile(err, 99) < 0.5, np.percentile(err, [50, 99, 100])       # smooth, turned
    assert np.percentile(off_plane, 50) > 4.0, np.percentile(off_plane, [50, 99])  # not the faces'

    # The disks stop at their faces' edges (geometry/clips.py) and the clips turn with
    # them: the drawn outline is the turned mesh's, with no hole inside it. Measured
    # against the rigidly turned mesh (the body is 0.07 % of its size off it, rms):
    # IoU 0.996 (0.967 with the clips left out; 0.988 with one clip line per disk).
    from scipy.ndimage import binary_erosion

    from taichi_splat.bench import fidelity as F
    from taichi_splat.render import Camera, Shading, SplatRenderer
    moved = mesh.copy()
    moved.apply_transform(np.block([[turn, (x.mean(0) - turn @ c)[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
    cam = Camera.framing(*moved.bounds, aspect=320 / 240)
    ref = F.reference_render(moved, cam, 320, 240).mask
    renderer = SplatRenderer(320, 240, sim.model.n, shading=Shading(ground_y=None))
    shading = sim.shading_fields()
    renderer.render(cam, *sim.render_fields()[:6], n=sim.model.n, **shading)
    iou, holes = F.silhouette_iou(renderer.mask(), ref), int((binary_erosion(ref) & ~renderer.mask()).sum())
    shading["clips"] = None
    renderer.render(cam, *sim.render_fields()[:6], n=sim.model.n, **shading)
    unclipped = F.silhouette_iou(renderer.mask(), ref)
    assert holes == 0 and iou >= 0.99 and unclipped < iou - 0.02, (holes, iou, unclipped)


def test_group_sums_equal_numpy_add_at():
    """model.group_sums (the rest data's per-cluster sums, rebuilt at every tear and
    cut) gives np.add.at's result bit for bit, empty input included."""
    from taichi_splat.model import group_sums
    rng = np.random.default_rng(3)
    group = rng.integers(0, 37, 5000)
    for shape in ((9, 9), (3, 3), ()):
        values = rng.normal(size=(5000, *shape))
        expected = np.zeros((40, *shape))
        np.add.at(expected, group, values)
        assert np.array_equal(group_sums(group, values, 40), expected)
    assert group_sums(group[:0], np.zeros((0, 3, 3)), 4).shape == (4, 3, 3)
