"""Reliability: fuzzed bad input, the health guard, a soak run, interrupted renders, determinism."""
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from taichi_splat import geometry, scene
from taichi_splat.contact import Environment, Grabber
from taichi_splat.errors import InputError
from taichi_splat.health import HealthGuard, SimulationDiverged
from taichi_splat.model import Body, Material
from taichi_splat.solver import Simulation

from conftest import CLI_WITH_CTRL_C, ROOT, run_cli, tiny_scene


# ------------------------------------------------------------------ fuzzed scene files
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(st.text(max_size=6), inner, max_size=3)),
                      max_leaves=8)


def _keys(schema):
    return st.sampled_from(sorted(schema) + ["bogus", ""])


@st.composite
def fuzzed_scene(draw):
    """Mostly well-formed scenes with some keys mutated to wrong types, ranges or names."""
    obj = {"shape": "sphere", "count": 200, "clusters": 4}
    for _ in range(draw(st.integers(0, 3))):
        obj[draw(_keys(scene.OBJECT))] = draw(values)
    mat = {draw(_keys(scene.MATERIAL)): draw(values) for _ in range(draw(st.integers(0, 2)))}
    if mat:
        obj["material"] = mat
    data = {"objects": [obj] if draw(st.booleans()) else draw(st.one_of(st.just([]), values))}
    for section in ("scene", "render", "camera", "environment", "tools"):
        if draw(st.integers(0, 4)) == 0:
            sub = scene.SCHEMA[section].schema
            data[section] = {draw(_keys(sub)): draw(values) for _ in range(draw(st.integers(1, 2)))}
    return data


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True)
@given(fuzzed_scene())
def test_fuzzed_scenes_are_valid_or_refused_clearly(data):
    try:
        cfg = scene.parse_scene(data, "fuzz.toml")
    except InputError as exc:
        assert str(exc).startswith("fuzz.toml: ")
        return
    # Accepted: every value is within its declared type and range.
    for obj in cfg["objects"]:
        assert isinstance(obj["count"], int) and 8 <= obj["count"] <= 4_000_000
        for key in ("alpha", "beta", "damping"):
            assert math.isfinite(obj["material"][key])


def test_huge_requests_refused_before_allocating():
    big = {"objects": [{"shape": "sphere", "count": 3_000_000, "repeat": 5}]}
    with pytest.raises(InputError, match="above the limit"):
        scene.parse_scene(big, "big.toml")
    mesh, _ = geometry.load_mesh("sphere")
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="limit"):
        geometry.sample_splats(mesh, spacing=1e-5)
    assert time.perf_counter() - t0 < 2.0  # refused up front, not after sampling


# ------------------------------------------------------------------ fuzzed meshes
@pytest.mark.filterwarnings("ignore")  # open soups warn "not watertight"; that is expected here
@settings(max_examples=15, deadline=None, derandomize=True)
@given(st.integers(0, 30), st.integers(0, 20), st.booleans(), st.integers(0, 2**16))
def test_fuzzed_meshes_sample_or_refuse(n_vertices, n_faces, with_nan, seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n_vertices, 3))
    if with_nan and n_vertices:
        v[rng.integers(n_vertices)] = np.nan
    f = rng.integers(0, max(n_vertices, 1), size=(n_faces, 3)) if n_vertices else np.zeros((0, 3), int)
    mesh = trimesh.Trimesh(v, f, process=False)
    try:
        geometry.validate_mesh(mesh, "soup.obj")
        splats = geometry.sample_splats(mesh, count=64, label="soup.obj")
    except InputError as exc:
        assert "soup.obj" in str(exc)
        return
    assert np.isfinite(splats.positions).all() and (splats.radii > 0).all()


@pytest.mark.filterwarnings("ignore")
def test_one_triangle_and_self_intersecting_soup():
    tri = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], process=False)
    splats = geometry.sample_splats(tri, count=50, label="tri.obj")
    assert len(splats) >= 20 and geometry.coverage_fraction(splats, tri) >= 0.99
    a = trimesh.creation.box(extents=(1, 1, 1))
    b = trimesh.creation.box(extents=(1, 1, 1))
    b.apply_translation((0.4, 0.3, 0.2))
    soup = trimesh.util.concatenate([a, b])  # two interpenetrating boxes, not a manifold
    splats = geometry.sample_splats(soup, count=2000, label="soup.obj")
    assert splats.coverage >= 0.999


# ------------------------------------------------------------------ health guard and soak
def _ball(n=400, k=6, mode="linear", **mat):
    mesh, _ = geometry.load_mesh("sphere", size=0.3)
    sp = geometry.sample_splats(mesh, count=n).transformed(np.array(
        [[1, 0, 0, 0], [0, 1, 0, 0.6], [0, 0, 1, 0], [0, 0, 0, 1.0]]))
    return Body.from_splats(sp, k, area=mesh.area, material=Material(mode=mode, **mat))


def test_health_guard_names_object_and_step_or_resets():
    a, b = _ball(), _ball()
    b.name = "victim"
    sim = Simulation([a, b], Environment(ground=0.0))
    sim.step(2)
    guard = HealthGuard(sim, max_speed=50.0, policy="stop")
    assert guard.check(2) == []
    v = sim.state.velocity.to_numpy()
    v[sim.model.splat_start[1] + 3] = np.nan
    sim.state.velocity.from_numpy(v)
    with pytest.raises(SimulationDiverged, match=r"step 7: object 1 \(victim\)"):
        guard.check(7)
    v[sim.model.splat_start[1] + 3] = (0.0, 500.0, 0.0)  # finite but exploding
    sim.state.velocity.from_numpy(v)
    reset = HealthGuard(sim, max_speed=50.0, policy="reset")
    assert reset.check(8) == [1]
    x = sim.positions()
    lo, hi = sim.model.splat_start[1], sim.model.splat_start[2]
    np.testing.assert_allclose(x[lo:hi], sim.model.host_rest_position[lo:hi], atol=1e-6)
    sim.step(5)
    assert reset.check(13) == [] and np.isfinite(sim.positions()).all()


def test_soak_hard_scene_20k_steps_stays_finite_and_bounded():
    """Impacts, fracture, grabbing and a large time step, for 20k substeps."""
    body = _ball(300, 6, "quadratic", fracture=0.4, alpha=0.6, beta=0.6, plastic=True, yield_=0.05)
    body.velocity = (2.0, -15.0, 0.0)  # a hard impact on the ground
    grab = Grabber(point=(0.0, 0.9, 0.0), radius=0.15, start=0.5, end=4.0,
                   keyframes=[(0.5, (0.0, 0.9, 0.0)), (2.0, (1.5, 2.0, 0.0)), (4.0, (-1.0, 0.5, 0.5))])
    env = Environment(ground=0.0, grabbers=[grab], planes=[])
    sim = Simulation([body], env, dt=1 / 30, substeps=1)
    guard = HealthGuard(sim, max_speed=200.0, policy="stop")
    for chunk in range(40):
        sim.step(500)
        guard.check(sim.steps)
    x = sim.positions()
    assert sim.steps == 20_000 and np.isfinite(x).all()
    assert x[:, 1].min() >= -1e-4 and np.abs(x).max() < 50.0  # above the ground, inside the scene


# ------------------------------------------------------------------ interrupted work
TINY = tiny_scene(substeps=1, fps=30, duration=100.0)


@pytest.mark.parametrize("command", ["render", "simulate"])
def test_interrupt_leaves_complete_files_only(tmp_path, command):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    out = tmp_path / "movie.mp4"
    frames = tmp_path / ("frames" if command == "render" else "ply")
    args = (["render", str(path), "-o", str(out), "--frames-dir", str(frames)] if command == "render"
            else ["simulate", str(path), "--steps", "100000", "--export", str(frames)])
    proc = subprocess.Popen([*CLI_WITH_CTRL_C, *args, "--quiet"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pattern = "frame_*.png" if command == "render" else "step_*.ply"  # final names, not temporaries
    deadline = time.time() + 240
    while time.time() < deadline and len(list(frames.glob(pattern))) < 5 and proc.poll() is None:
        time.sleep(0.2)
    assert proc.poll() is None and len(list(frames.glob(pattern))) >= 5, "run ended early or too slow"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert not out.exists(), err  # the MP4 is complete or absent, never truncated
    assert not [p for p in tmp_path.rglob("*") if "partial" in p.name], err
    written = sorted(frames.glob("*"))
    assert len(written) >= 5 and all(p.match(pattern) for p in written)
    if command == "render":
        import imageio.v3 as iio
        for p in written:
            assert iio.imread(p).shape == (48, 64, 3)
    else:
        for p in written:
            splats, _ = geometry.read_splats_ply(p)
            assert len(splats) > 200


HOLD_OFF = """
import os, signal, time
from taichi_splat import runtime
from taichi_splat.sink import no_interrupts
signal.signal(signal.SIGINT, signal.default_int_handler)   # as at a terminal (see conftest.CLI_WITH_CTRL_C)
runtime.init("cpu")
import taichi as ti
f = ti.field(ti.f32, 64)
@ti.kernel
def touch():
    for i in f:
        f[i] += 1.0
touch()   # Taichi's worker threads exist, waiting for the next loop
try:
    with no_interrupts():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.2)      # a sleep checks for signals: the Ctrl-C must not strike here
        print("block done", flush=True)
    print("after the block", flush=True)
except KeyboardInterrupt:
    print("interrupted", flush=True)
"""


def test_ctrl_c_is_held_off_in_the_block_and_raised_at_its_end(tmp_path):
    """A Ctrl-C inside no_interrupts, with Taichi's worker threads running, is raised
    when the block ends: not inside it, and not lost. (Masking SIGINT in the main
    thread handed it to a worker thread: it struck at the sleep, or was lost.)"""
    script = tmp_path / "hold_off.py"   # a file: Taichi reads its kernels' source
    script.write_text(HOLD_OFF)
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    lines = [line for line in res.stdout.splitlines() if not line.startswith("[Taichi]")]
    assert lines == ["block done", "interrupted"], res.stdout + res.stderr[-2000:]


# ------------------------------------------------------------------ determinism
def test_simulate_exports_are_bit_identical(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY.replace("duration = 100.0", "duration = 1.0") + """
[objects.material]
mode = "quadratic"
plastic = true
fracture = 0.5
""")
    outs = []
    for run in range(2):
        d = tmp_path / f"run{run}"
        res = run_cli("simulate", str(path), "--steps", "20", "--export", str(d), "--every", "10", "--quiet",
                      timeout=300)
        assert res.returncode == 0, res.stderr
        outs.append([p.read_bytes() for p in sorted(d.glob("*.ply"))])
    assert len(outs[0]) == 3 and outs[0] == outs[1]


def test_restart_frees_the_field_trees_and_taichi_runs_again():
    """runtime.restart(): a long-lived process that built many simulations gets
    Taichi's field trees back (the CPU backend holds at most 512) and goes on."""
    from taichi_splat import geometry, runtime
    from taichi_splat.model import Body
    from taichi_splat.solver import Simulation

    runtime.ensure_init()
    mesh, _ = geometry.load_mesh("sphere", size=0.3)
    splats = geometry.sample_splats(mesh, count=300)
    Simulation([Body.from_splats(splats, 6, area=mesh.area)]).step(1)  # one is enough to hold trees
    before = runtime.snode_trees()
    arch = runtime.current_arch()
    assert runtime.restart() == arch
    assert runtime.snode_trees() < before
    sim = Simulation([Body.from_splats(splats, 6, area=mesh.area)])
    sim.step(2)
    assert np.isfinite(sim.positions()).all()
