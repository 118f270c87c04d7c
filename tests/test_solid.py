"""Solid objects with default settings (the solid-objects issue): shape error at
rest and after a drop on procedural shapes and the shared real meshes, at two
resolutions, substep counts and frame rates; rigid mode; spin; units; placement."""
import functools
from pathlib import Path

import numpy as np
import pytest

from taichi_splat import runtime, scene
from taichi_splat.bench.solid import DROP, build_object, run
from taichi_splat.metrics import angular_momentum

MESHES = Path(__file__).resolve().parent.parent.parent / "shared" / "meshes"
needs_meshes = pytest.mark.skipif(not (MESHES / "sofa_liver2.obj").exists(), reason="../shared/meshes not present")
ALL = ["sphere", "capsule", "blob", "torus",
       pytest.param("liver", marks=needs_meshes), pytest.param("bunny", marks=needs_meshes)]


@functools.lru_cache(maxsize=None)
def sim_of(name, count, preset=None):
    fresh_taichi()  # the rigid preset and the default on the same shape and count: same kernels, loaded the second time
    return build_object(name, count, {"preset": preset} if preset else None)


runtime.on_restart(sim_of.cache_clear)   # a simulation of before a restart is unusable: built again


def fresh_taichi():
    """Taichi started afresh before a build that no other test shares. Its offline
    cache keys a kernel by its fields' ids, which count every field made before in
    the process; started afresh, the same scene (here: at another scale, mode or
    primitive) gets the same ids and loads its kernels instead of compiling them
    (a 2000-splat capsule: 14.6 s -> 6.5 s of CPU time)."""
    if runtime.current_arch() is None:
        runtime.ensure_init()
    else:
        runtime.restart()


@functools.lru_cache(maxsize=None)
def errors(name, count, preset=None, substeps=4, fps=30.0):
    sim = sim_of(name, count, preset)
    return {case: run(sim, drop, substeps, fps) for case, drop in (("rest", 0.0), ("drop", DROP))}


@pytest.mark.parametrize("name", ALL)
def test_default_material_holds_its_shape(name):
    """Default material, default clusters: rms <= 1 %, max <= 5 % of the size, resting and 3 s after a drop."""
    for case, e in errors(name, 4000).items():
        assert e["rms"] <= 0.01 and e["max"] <= 0.05, (name, case, e)


def wobble_period(sags, fps: float, window: float = 0.8) -> float:
    """Period of the settling wobble in a sag trace (one value a frame from the start):
    a damped cosine c + exp(-z t) (a cos wt + b sin wt) fitted by least squares to the
    first `window` s, from the best of a grid of periods and decay rates (linear in c, a
    and b), so that 24 frames/s, 3.4 samples a period of the sphere's 0.14 s, gives it."""
    from scipy.optimize import least_squares

    t = np.arange(1, len(sags) + 1) / fps
    keep = t <= window + 1e-9
    t, s = t[keep], np.asarray(sags, np.float64)[keep]
    w, z = (a.ravel()[:, None] for a in np.meshgrid(2.0 * np.pi / np.geomspace(2.2 / fps, window, 100),
                                                     np.linspace(0.0, 40.0, 21)))
    e = np.exp(-z * t)  # (grid, samples)
    basis = np.stack([np.ones_like(e), e * np.cos(w * t), e * np.sin(w * t)], -1)
    bt = basis.transpose(0, 2, 1)
    coef = np.linalg.solve(bt @ basis, (bt @ s)[..., None])  # (grid, 3, 1)
    k = int(np.argmin((((basis @ coef)[..., 0] - s) ** 2).sum(1)))
    model = lambda p: p[0] + np.exp(-p[3] * t) * (p[1] * np.cos(p[4] * t) + p[2] * np.sin(p[4] * t))  # noqa: E731
    fit = least_squares(lambda p: model(p) - s, [*coef[k, :, 0], z[k, 0], w[k, 0]])
    return float(2.0 * np.pi / abs(fit.x[4]))


@pytest.mark.parametrize("name", ["sphere", pytest.param("liver", marks=needs_meshes)])
def test_same_material_at_any_resolution_and_step(name):
    """4000 and 16000 splats, 4 and 16 substeps, 24 and 60 frames/s: each within the
    bounds above and the same material as the default variant (4000, 4, 30): shape error
    (rms) within 20 % of its, sag within 12 %, resting and after the drop, and the
    sphere's wobble (settling on the ground) of the same period to 5 %.
    Measured (2026-12-18): rms 0.0758-0.0835 % (sphere) and 0.122-0.129 % (liver),
    within 9.2 % of the default's; sag 1.19-1.27 % and 1.98-2.11 %, within 6.2 %; the
    sphere's period 0.1375-0.1400 s, within 1.3 %. The bounds are about twice what is
    measured, the period's four times (it is fitted to 3.4-8.6 samples a period). A
    variant 1.5x softer (alpha 0.34), which the former 0.5 % bound on the rms passed,
    is off by 52 % in rms, 34 % in sag and 17 % in period. The bounce is not compared
    (it depends on the substep: docs/limits.md), nor the liver's wobble: it rolls onto
    another face in its first second, a slow swing of its sag that no damped cosine fits."""
    base = errors(name, 4000)
    # The 4000-splat variants first: they share the 4000-splat simulation (a restart before the
    # 16000-splat build would free it).
    others = [errors(name, 4000, substeps=16), errors(name, 4000, fps=24.0), errors(name, 4000, fps=60.0),
              errors(name, 16000)]
    fps = [30.0, 24.0, 60.0, 30.0]
    for other in others:
        for case in ("rest", "drop"):
            o, b = other[case], base[case]
            assert o["rms"] <= 0.01 and o["max"] <= 0.05, (name, case, o["rms"], o["max"])
            assert abs(o["rms"] - b["rms"]) <= 0.20 * b["rms"], (name, case, o["rms"], b["rms"])
            assert abs(o["sag"] - b["sag"]) <= 0.12 * b["sag"], (name, case, o["sag"], b["sag"])
    if name == "sphere":
        period = wobble_period(base["rest"]["sags"], 30.0)
        for other, f in zip(others, fps):
            p = wobble_period(other["rest"]["sags"], f)
            assert abs(p - period) <= 0.05 * period, (f, p, period)


@pytest.mark.parametrize("name", ALL)
def test_rigid_mode_is_rigid(name):
    # Measured (2026-12-18): rigid 0.010-0.018 % rms on these shapes at rest and after
    # the drop, the default elastic material 0.053-0.14 %: a rigid mode that deformed
    # like the default would fail this bound.
    for case, e in errors(name, 4000, "rigid").items():
        assert e["rms"] <= 0.0003, (name, case, e)


@pytest.mark.parametrize("mode", ["rigid", "linear", "quadratic"])
@pytest.mark.parametrize("primitive", ["splats", "points"])
def test_free_spin_keeps_angular_momentum(mode, primitive):
    """A free sphere spun at 5 rad/s (no gravity, no ground, default damping) keeps
    >= 99 % of its angular momentum over 1 s."""
    fresh_taichi()
    config = scene.parse_scene({"scene": {"gravity": [0, 0, 0]}, "environment": {"ground_enabled": False},
                                "objects": [{"shape": "sphere", "size": 0.3, "count": 2000, "primitive": primitive,
                                             "material": {"mode": mode}}]})
    sim = scene.build(config).sim
    x = sim.model.host_rest_position
    v = np.cross([0.0, 5.0, 0.0], x - x.mean(0))
    sim.state.velocity.from_numpy(v.astype(np.float32))
    mass = sim.model.host_mass
    before = angular_momentum(x, v, mass)
    sim.step(30)
    after = angular_momentum(sim.positions(), sim.state.velocities(), mass)
    assert after @ before / (before @ before) >= 0.99


@functools.lru_cache(maxsize=None)
def _scaled_run(s, mode, pinned):
    obj = {"shape": "capsule", "size": 0.3 * s, "count": 2000, "material": {"mode": mode}}
    if pinned:  # a cantilever: held at one end, bending under gravity
        obj.update(position=[0.0, 1.0 * s, 0.0], pin={"box_min": [-1e6] * 3, "box_max": [-0.2 * s, 1e6, 1e6]})
    else:       # dropped onto the ground
        obj.update(above_ground=0.1 * s)
    config = scene.parse_scene({"scene": {"gravity": [0.0, -9.81 * s, 0.0]}, "objects": [obj]})
    fresh_taichi()
    sim = scene.build(config).sim
    sim.step(30)
    return sim.positions() / s


@pytest.mark.parametrize("mode,pinned", [("quadratic", True), ("linear", False), ("rigid", False)])
def test_results_do_not_depend_on_the_unit_of_length(mode, pinned):
    """The same scene at scale 0.05, 1 and 20 (gravity scaled) moves the same to 1e-3 of its size."""
    runtime.ensure_init()
    unit = _scaled_run(1.0, mode, pinned)
    for s in (0.05, 20.0):
        assert np.abs(_scaled_run(s, mode, pinned) - unit).max() <= 1e-3 * 0.6, (mode, s)


@needs_meshes
def test_mesh_placement_size_recentre_and_rest_on_ground():
    runtime.ensure_init()
    config = scene.parse_scene({"objects": [{"mesh": str(MESHES / "sofa_liver2.obj"), "size": 0.3, "count": 1500,
                                             "position": [1.0, 0.0, -2.0], "above_ground": 0.0}]})
    x = scene.build(config).sim.model.host_rest_position
    extent = x.max(0) - x.min(0)
    assert abs(extent.max() - 0.6) < 0.02          # largest extent = 2 * size
    centre = 0.5 * (x.max(0) + x.min(0))
    assert np.allclose(centre[[0, 2]], [1.0, -2.0], atol=0.02)   # recentred, then placed (the file is at z ~ 15)
    assert abs(x[:, 1].min()) < 1e-9                # resting on the ground


def test_presets_resolve_and_keys_override():
    config = scene.parse_scene({"objects": [{"shape": "sphere", "material": {"preset": "clay", "alpha": 0.4}},
                                            {"shape": "sphere", "material": {"preset": "rigid"}},
                                            {"shape": "sphere"}]})
    clay, rigid, default = (o["material"] for o in config["objects"])
    assert clay["plastic"] and clay["alpha"] == 0.4
    assert rigid["mode"] == "rigid"
    assert default["mode"] == "linear" and not default["plastic"]


def _wobble_period(substeps: int) -> float:
    """Period of a free sphere's squash mode (no gravity, no ground), sampled at 1/120 s."""
    config = scene.parse_scene({"scene": {"gravity": [0, 0, 0], "substeps": substeps},
                                "environment": {"ground_enabled": False},
                                "render": {"fps": 120.0},
                                "objects": [{"shape": "sphere", "size": 0.3, "count": 1500,
                                             "material": {"damping": 2.0}}]})
    sim = scene.build(config).sim
    rest = sim.model.host_rest_position
    c = rest.mean(0)
    sim.state.position.from_numpy((c + (rest - c) * [1.1, 0.8, 1.1]).astype(np.float32))
    sim.converge_rotations()
    heights = []
    for _ in range(120):
        sim.step(1)
        heights.append(np.ptp(sim.positions()[:, 1]) / np.ptp(rest[:, 1]) - 1.0)
    signs = np.sign(heights)
    crossings = np.flatnonzero(signs[1:] != signs[:-1])
    assert len(crossings) >= 4
    return 2.0 * np.mean(np.diff(crossings)) / 120.0


def test_wobble_period_does_not_depend_on_the_substep():
    """The same material wobbles with the same period at 1 and 4 substeps per 1/120 s
    (the compliant pull k h^2 / (1 + k h^2) differed by ~30 %)."""
    runtime.ensure_init()
    coarse, fine = _wobble_period(1), _wobble_period(4)
    assert abs(coarse - fine) <= 0.05 * fine, (coarse, fine)


def test_object_placed_under_the_ground_rests_on_it():
    """A recentred shape at the default position would start half under the floor: it is lifted onto it."""
    runtime.ensure_init()
    config = scene.parse_scene({"objects": [{"shape": "sphere", "count": 800}]})
    built = scene.build(config)
    x = built.sim.model.host_rest_position
    assert abs(x[:, 1].min()) < 1e-9
    built.sim.step(15)
    assert np.abs(built.sim.positions()[:, 1].min()) < 0.01   # still resting, not flung up


def test_default_camera_frames_the_fall():
    """An object dropped from high up is framed where it starts and where it lands."""
    runtime.ensure_init()
    config = scene.parse_scene({"objects": [{"shape": "sphere", "size": 0.3, "count": 800,
                                             "position": [0.0, 3.0, 0.0]}]})
    built = scene.build(config)
    lo, hi = scene.motion_bounds(config, built.sim.model)
    assert lo[1] <= 1e-9 and hi[1] >= 3.29
    w, h = built.resolution
    u, v, depth = built.camera.project(np.array([[0.0, 0.0, 0.0], [0.0, 3.3, 0.0]]), w, h)
    assert np.all(depth > 0) and np.all((u >= 0) & (u < w) & (v >= 0) & (v < h)), (u, v)  # both ends in view


def test_a_lifting_probe_does_not_carry_the_object():
    """A ball pressed by a probe stays on the ground when the probe lifts (a probe
    pushes; it does not anchor the ball as the ground or a pin does)."""
    runtime.ensure_init()
    probe = {"radius": 0.2, "keyframes": [[0.0, 0.0, 1.1, 0.0], [1.0, 0.0, 0.6, 0.0], [1.4, 0.0, 0.6, 0.0],
                                          [2.0, 0.0, 1.6, 0.0]]}
    config = scene.parse_scene({"objects": [{"shape": "sphere", "size": 0.4, "count": 1500,
                                             "material": {"preset": "clay"}}],
                                "tools": {"probes": [probe]}})
    sim = scene.build(config).sim
    rest_cm = sim.model.host_rest_position[:, 1].mean()
    sim.step(75)
    x = sim.positions()
    assert x[:, 1].min() < 0.01 and x[:, 1].mean() < rest_cm + 0.02, (x[:, 1].min(), x[:, 1].mean(), rest_cm)


def test_default_camera_frames_an_initial_velocity_and_a_grabbers_path():
    """One ball slides off with its initial velocity (2 m/s for 2 s: to x ~ 4), another
    is dragged by a grabber to x = -3, y = 1.5: the default camera keeps where each
    starts and where each ends in view. Nothing is stepped: the framing is set up front."""
    runtime.ensure_init()
    config = scene.parse_scene({"render": {"duration": 2.0},
                                "objects": [{"shape": "sphere", "size": 0.2, "count": 300, "velocity": [2.0, 0.0, 0.0]},
                                            {"shape": "sphere", "size": 0.2, "count": 300, "position": [0.0, 0.0, 1.0]}],
                                "tools": {"grabbers": [{"point": [0.0, 0.2, 1.0], "radius": 0.1,
                                                        "keyframes": [[0.0, 0.0, 0.2, 1.0], [2.0, -3.0, 1.5, 1.0]]}]}})
    built = scene.build(config)
    w, h = built.resolution
    ends = np.array([[0.0, 0.2, 0.0], [4.0, 0.2, 0.0], [4.2, 0.0, 0.0],      # the slide
                     [0.0, 0.2, 1.0], [-3.0, 1.5, 1.0], [-3.2, 1.7, 1.0]])   # the drag
    u, v, depth = built.camera.project(ends, w, h)
    assert np.all(depth > 0) and np.all((u >= 0) & (u < w) & (v >= 0) & (v < h)), (u, v)
