"""Solid objects with default settings (the solid-objects issue): shape error at
rest and after a drop on procedural shapes and the shared real meshes, at two
resolutions, substep counts and frame rates; rigid mode; spin; units; placement."""
import functools
from pathlib import Path

import numpy as np
import pytest

from taichi_splat import runtime, scene
from taichi_splat.bench.solid import DROP, OBJECTS, build_object, run
from taichi_splat.metrics import angular_momentum, shape_error

MESHES = Path(__file__).resolve().parent.parent.parent / "shared" / "meshes"
needs_meshes = pytest.mark.skipif(not (MESHES / "sofa_liver2.obj").exists(), reason="../shared/meshes not present")
ALL = ["sphere", "capsule", "blob", "torus",
       pytest.param("liver", marks=needs_meshes), pytest.param("bunny", marks=needs_meshes)]


@functools.lru_cache(maxsize=None)
def sim_of(name, count, preset=None):
    runtime.ensure_init()
    return build_object(name, count, {"preset": preset} if preset else None)


@functools.lru_cache(maxsize=None)
def errors(name, count, preset=None, substeps=4, fps=30.0):
    sim = sim_of(name, count, preset)
    return {case: run(sim, drop, substeps, fps) for case, drop in (("rest", 0.0), ("drop", DROP))}


@pytest.mark.parametrize("name", ALL)
def test_default_material_holds_its_shape(name):
    """Default material, default clusters: rms <= 1 %, max <= 5 % of the size, resting and 3 s after a drop."""
    for case, e in errors(name, 4000).items():
        assert e["rms"] <= 0.01 and e["max"] <= 0.05, (name, case, e)


@pytest.mark.parametrize("name", ["sphere", pytest.param("liver", marks=needs_meshes)])
def test_same_material_at_any_resolution_and_step(name):
    """rms within 0.5 % of the size between 4000 and 16000 splats, 4 and 16
    substeps, 24 and 60 frames/s; each within the bounds above."""
    base = errors(name, 4000)
    others = [errors(name, 16000), errors(name, 4000, substeps=16), errors(name, 4000, fps=24.0),
              errors(name, 4000, fps=60.0)]
    for other in others:
        for case in ("rest", "drop"):
            assert other[case]["rms"] <= 0.01 and other[case]["max"] <= 0.05, (name, case, other[case])
            assert abs(other[case]["rms"] - base[case]["rms"]) <= 0.005, (name, case, other[case], base[case])


@pytest.mark.parametrize("name", ALL)
def test_rigid_mode_is_rigid(name):
    for case, e in errors(name, 4000, "rigid").items():
        assert e["rms"] <= 0.005, (name, case, e)


@pytest.mark.parametrize("mode", ["rigid", "linear", "quadratic"])
@pytest.mark.parametrize("primitive", ["splats", "points"])
def test_free_spin_keeps_angular_momentum(mode, primitive):
    """A free sphere spun at 5 rad/s (no gravity, no ground, default damping) keeps
    >= 99 % of its angular momentum over 1 s."""
    runtime.ensure_init()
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


def _scaled_run(s, mode, pinned):
    obj = {"shape": "capsule", "size": 0.3 * s, "count": 2000, "material": {"mode": mode}}
    if pinned:  # a cantilever: held at one end, bending under gravity
        obj.update(position=[0.0, 1.0 * s, 0.0], pin={"box_min": [-1e6] * 3, "box_max": [-0.2 * s, 1e6, 1e6]})
    else:       # dropped onto the ground
        obj.update(above_ground=0.1 * s)
    config = scene.parse_scene({"scene": {"gravity": [0.0, -9.81 * s, 0.0]}, "objects": [obj]})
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
