"""GGUI viewer, offscreen (Mesa software Vulkan); skipped where GGUI cannot start."""
import os

import numpy as np
import pytest

from taichi_splat import runtime
from taichi_splat.bench.render import sphere_splats
from taichi_splat.render import Camera, SplatRenderer
from taichi_splat.viewer import SimLike, Viewer, ViewerUnavailable, require_vulkan, vulkan_available


class FakeSim:
    """The viewer Protocol over a static sphere of splats; records calls."""

    def __init__(self, n=3000):
        import taichi as ti

        arrays = list(sphere_splats(n))
        arrays.append(np.tile(np.array([0.3, 0.55, 0.85], np.float32), (n, 1)))
        arrays.append(np.tile(np.array([0.85, 0.25, 0.2], np.float32), (n, 1)))
        self.fields = []
        for a in arrays:
            f = ti.Vector.field(3, ti.f32, shape=n)
            f.from_numpy(a)
            self.fields.append(f)
        self.centers = arrays[0]
        self.num_splats = n
        self.calls = []

    def step(self):
        self.calls.append(("step",))

    def reset(self):
        self.calls.append(("reset",))

    def render_fields(self):
        return (*self.fields, self.num_splats)

    def shading_fields(self):
        return {}  # constant normals, back faces culled

    def grab_begin(self, splat_id, world_point):
        self.calls.append(("grab_begin", splat_id, np.array(world_point)))

    def grab_move(self, world_point):
        self.calls.append(("grab_move", np.array(world_point)))

    def grab_end(self):
        self.calls.append(("grab_end",))

    def set_fracture(self, enabled):
        self.calls.append(("set_fracture", enabled))

    def cut_plane(self, point, normal):
        self.calls.append(("cut_plane", np.array(point), np.array(normal)))


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    runtime.ensure_init()
    if not vulkan_available():
        pytest.skip("GGUI/Vulkan unavailable (no offscreen ti.ui window could be created)")
    # imgui saves its window layout to ./imgui.ini: keep it out of the tree
    old = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("ggui"))
    try:
        sim = FakeSim()
        cam = Camera((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), fov_y=45.0)
        v = Viewer(sim, SplatRenderer(200, 150, sim.num_splats), cam, show_window=False)
        yield v
        v.close()
    finally:
        os.chdir(old)


def test_fake_sim_satisfies_protocol():
    runtime.ensure_init()
    assert isinstance(FakeSim(10), SimLike)


def test_unavailable_message_names_headless_path(monkeypatch):
    import taichi_splat.viewer as vw

    monkeypatch.setattr(vw, "vulkan_available", lambda arch=None: False)
    monkeypatch.setattr(vw, "unavailable_reason", lambda arch=None: "no driver")
    with pytest.raises(ViewerUnavailable, match="taichi-splat render"):
        require_vulkan()


def test_frames_and_snapshot(viewer):
    assert viewer.run(max_frames=3) == 3
    assert sum(1 for c in viewer.sim.calls if c[0] == "step") >= 3
    snap = viewer.snapshot()
    assert snap.shape == (150, 200, 3) and snap.dtype == np.uint8
    corner = snap[148, 198].astype(int)  # background (the overlay sits top-left)
    centre = snap[85, 100].astype(int)
    assert np.abs(centre - corner).sum() > 60
    # the window shows the renderer's image below the overlay ...
    img = viewer.renderer.to_numpy().astype(int)
    assert np.abs(snap[75:100, 80:120].astype(int) - img[75:100, 80:120]).max() <= 3
    # ... and the stats overlay on top of it
    assert np.abs(snap[5:60, 5:190].astype(int) - img[5:60, 5:190]).max() > 60


def test_left_drag_grabs_splat_under_cursor(viewer):
    viewer.frame()
    viewer.sim.calls.clear()
    viewer.handle_drag(0.5, 0.5, 0.6, 0.55, button="left", steps=3)
    names = [c[0] for c in viewer.sim.calls]
    assert names == ["grab_begin", "grab_move", "grab_move", "grab_move", "grab_end"]
    _, pid, world = viewer.sim.calls[0]
    assert 0 <= pid < viewer.sim.num_splats
    assert np.linalg.norm(world - np.array([0.0, 0.0, 1.0])) < 0.1
    assert np.linalg.norm(viewer.sim.centers[pid] - world) < 0.1
    last = viewer.sim.calls[-2][1]
    f = viewer.camera.basis()[0]
    # moved right and up, in the plane facing the camera through the grab point
    assert last[0] > world[0] + 0.05 and last[1] > world[1]
    assert abs(np.dot(last - world, f)) < 1e-6


def test_drag_on_background_grabs_nothing(viewer):
    viewer.sim.calls.clear()
    viewer.handle_drag(0.02, 0.02, 0.3, 0.3)
    assert viewer.sim.calls == []


def test_right_drag_orbits_and_keys(viewer):
    d0 = viewer.camera.distance
    p0 = viewer.camera.position.copy()
    viewer.handle_drag(0.5, 0.5, 0.7, 0.5, button="right")
    assert np.linalg.norm(viewer.camera.position - p0) > 0.1
    assert abs(viewer.camera.distance - d0) < 1e-9
    viewer.handle_key("=")
    assert viewer.camera.distance < d0
    viewer.sim.calls.clear()
    viewer.handle_key(" ")
    assert viewer.paused
    viewer.frame()
    assert not any(c[0] == "step" for c in viewer.sim.calls)
    viewer.handle_key("n")
    viewer.frame()
    assert sum(c[0] == "step" for c in viewer.sim.calls) == 1
    viewer.handle_key(" ")
    viewer.handle_key("r")
    viewer.handle_key("f")
    viewer.handle_key("c")
    names = [c[0] for c in viewer.sim.calls]
    assert "reset" in names and ("set_fracture", False) in viewer.sim.calls
    cut = [c for c in viewer.sim.calls if c[0] == "cut_plane"][0]
    assert np.allclose(cut[1], viewer.camera.target)
    assert np.allclose(cut[2], viewer.camera.basis()[1])


def test_tools_drawn_and_key_t_toggles(viewer):
    """A simulation with an environment gets its tools drawn (the viewer shows the
    renderer's image); `t` hides them; picking ids are the objects' either way."""
    import types

    from taichi_splat.contact import Sphere
    _, right, _ = viewer.camera.basis()
    centre = viewer.camera.target + 1.45 * right  # beside the unit sphere, seen from the current camera
    sim = viewer.sim
    sim.env = types.SimpleNamespace(spheres=[Sphere(tuple(centre), 0.3)], boxes=[], planes=[], ground=None,
                                    probes=[], cuts=[])
    sim.time = 0.0
    viewer.paused = True
    try:
        assert viewer.draw_tools
        viewer.frame()
        shown, ids = viewer.renderer.to_numpy().astype(int), viewer.renderer.ids_numpy()
        snap = viewer.snapshot().astype(int)
        viewer.handle_key("t")
        assert not viewer.draw_tools
        viewer.frame()
        hidden = viewer.renderer.to_numpy().astype(int)
        changed = np.abs(shown - hidden).sum(-1) > 0
        assert changed.sum() > 300  # the obstacle sphere
        assert np.array_equal(ids, viewer.renderer.ids_numpy())
        rows, cols = np.nonzero(changed)
        below = rows > 70  # below the stats overlay
        assert below.sum() > 50
        assert np.abs(snap[rows[below], cols[below]] - shown[rows[below], cols[below]]).max() <= 3
        viewer.handle_key("t")
        assert viewer.draw_tools
    finally:
        del sim.env, sim.time
        viewer.paused = False


class _FakeEvent:
    def __init__(self, key):
        self.key = key


class _ScriptedWindow:
    """Stands in for a shown ti.ui.Window: scripted cursor, buttons, key presses."""

    running = True

    def __init__(self, script):
        self.script = list(script)
        self.now = {"pos": (0.5, 0.5), "held": set(), "keys": []}

    def advance(self):
        if self.script:
            self.now = self.script.pop(0)

    def get_cursor_pos(self):
        return self.now["pos"]

    def is_pressed(self, *keys):
        return any(k in self.now["held"] for k in keys)

    def get_events(self, tag=None):
        return [_FakeEvent(k) for k in self.now["keys"]]

    def show(self):
        pass


def test_window_input_translation(viewer):
    import taichi as ti

    viewer.frame()  # fresh ids for picking
    script = [
        {"pos": (0.5, 0.5), "held": {ti.ui.LMB}, "keys": [ti.ui.LMB]},
        {"pos": (0.55, 0.5), "held": {ti.ui.LMB}, "keys": []},
        {"pos": (0.6, 0.5), "held": {ti.ui.LMB}, "keys": []},
        {"pos": (0.6, 0.5), "held": set(), "keys": ["f"]},
    ]
    real = viewer.window
    fake = _ScriptedWindow(script)
    viewer.sim.calls.clear()
    viewer.window, viewer.show_window = fake, True
    try:
        viewer.fracture = True
        for _ in range(4):
            fake.advance()
            viewer._poll_window()
    finally:
        viewer.window, viewer.show_window = real, False
    names = [c[0] for c in viewer.sim.calls]
    assert names == ["grab_begin", "grab_move", "grab_move", "set_fracture", "grab_end"]
