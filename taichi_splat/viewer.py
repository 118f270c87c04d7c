"""Interactive GGUI (``ti.ui``) viewer over the splat rasteriser.

The window shows ``SplatRenderer.image`` through ``canvas.set_image``, so the
viewer and the headless renderer draw the same pixels. Controls:

=====================  ==================================================
right drag, alt+left   orbit the camera about its target
left drag              grab the splat under the cursor, drag it in the
                       plane facing the camera through the grabbed point
= / + / w, - / s       zoom in / out (GGUI 1.7 reports no mouse wheel)
arrow keys             orbit in 5 degree steps
space                  pause / resume
n or .                 single step (when paused)
r                      reset the simulation
f                      toggle fracture
t                      show / hide the tools and obstacles (probes, grab
                       handle, blades, boxes, spheres, planes)
c                      cut with the plane through the camera target whose
                       normal is the camera's right vector
escape                 close
=====================  ==================================================

On a machine without a GPU, GGUI runs on Mesa's software Vulkan (lavapipe,
package ``mesa-vulkan-drivers``); offscreen (``show_window=False``) it renders
into an image that ``snapshot()`` reads back. Offscreen windows have no cursor
or events (and ``Window.show()`` crashes there), so tests drive the
``pointer_*`` / ``handle_*`` methods directly.
"""
import functools
import os
import subprocess
import sys
import tempfile
import time
from typing import Protocol, runtime_checkable

import numpy as np

from . import runtime
from .render import Camera, SplatRenderer
from .render.overlays import simulation_tools

__all__ = ["SimLike", "Viewer", "ViewerUnavailable", "vulkan_available", "require_vulkan"]


@runtime_checkable
class SimLike(Protocol):
    """What the viewer needs from a simulation (duck-typed).

    - ``num_splats``: current number of splats (int attribute or property).
    - ``step()``: advance one frame.
    - ``reset()``: back to the initial state.
    - ``render_fields()`` -> ``(centers, axes_u, axes_v, normals, colors,
      interior_colors, n)``: ``ti.Vector.field(3, ti.f32, shape=(capacity,))``
      fields (numpy arrays also work, slower) of which the first n are drawn;
      axes are the splat's tangent semi-axes already scaled by its radius
      (zero axes = dropped splat, not drawn); normals point outward.
    - ``shading_fields()`` -> keyword inputs of ``SplatRenderer.render``
      (``normal_gradients``, ``open_splats``): smooth shading, and where back
      faces show the interior colour (an empty dict: constant normals, back faces culled).
    - ``grab_begin(splat_id: int, world_point: np.ndarray)``: start dragging the
      splat (and whatever the simulation attaches to it) toward world_point.
    - ``grab_move(world_point: np.ndarray)``: new target of the drag.
    - ``grab_end()``: release.
    - ``set_fracture(enabled: bool)``.
    - ``cut_plane(point: np.ndarray, normal: np.ndarray)``: cut along the plane.

    Optional: ``env`` (a contact.Environment) and ``time`` (seconds): then its
    tools and obstacles are drawn too (``render.overlays.simulation_tools``).
    """

    num_splats: int

    def step(self) -> None: ...

    def reset(self) -> None: ...

    def render_fields(self) -> tuple: ...

    def shading_fields(self) -> dict: ...

    def grab_begin(self, splat_id: int, world_point: np.ndarray) -> None: ...

    def grab_move(self, world_point: np.ndarray) -> None: ...

    def grab_end(self) -> None: ...

    def set_fracture(self, enabled: bool) -> None: ...

    def cut_plane(self, point: np.ndarray, normal: np.ndarray) -> None: ...


class ViewerUnavailable(RuntimeError):
    pass


_UNAVAILABLE_HINT = (
    "the interactive viewer needs GGUI (Vulkan), which could not start here{why}. "
    "Install a Vulkan driver (without a GPU: Mesa's software Vulkan, `apt-get install mesa-vulkan-drivers`), "
    "or render headless to PNG/MP4 with `taichi-splat render`."
)

_PROBE = r"""
import sys
import numpy as np
import taichi as ti
arch = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan, "gpu": ti.gpu}[sys.argv[1]]
ti.init(arch=arch, log_level=ti.ERROR, offline_cache=False)
w = ti.ui.Window("probe", (16, 16), show_window=False)
img = ti.Vector.field(3, ti.f32, shape=(16, 16))
img.fill(0.5)
w.get_canvas().set_image(img)
a = w.get_image_buffer_as_numpy()
assert a.shape[:2] == (16, 16) and abs(float(a[..., :3].mean()) - 0.5) < 0.05, a.mean()
print("GGUI-OK")
"""


@functools.lru_cache(maxsize=None)
def _probe(arch: str, timeout: float) -> tuple[bool, str]:
    try:
        with tempfile.TemporaryDirectory() as tmp:  # imgui writes ./imgui.ini
            p = subprocess.run(
                [sys.executable, "-c", _PROBE, arch],
                capture_output=True,
                text=True,
                timeout=timeout,
                cwd=tmp,
                env={**os.environ, "TI_LOG_LEVEL": "error"},
            )
    except subprocess.TimeoutExpired:
        return False, f"probe timed out after {timeout:.0f}s"
    except OSError as e:
        return False, str(e)
    if p.returncode == 0 and "GGUI-OK" in p.stdout:
        return True, ""
    tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or [f"exit status {p.returncode}"]
    return False, tail[0][:300]


def vulkan_available(arch: str | None = None, timeout: float = 90.0) -> bool:
    """Whether an offscreen ti.ui window can be created and read back, tested
    in a subprocess (a driver crash cannot kill the caller). Cached."""
    arch = arch or runtime.current_arch() or runtime.default_arch()
    return _probe(arch, timeout)[0]


def unavailable_reason(arch: str | None = None) -> str:
    arch = arch or runtime.current_arch() or runtime.default_arch()
    ok, why = _probe(arch, 90.0)
    return "" if ok else why


def require_vulkan(arch: str | None = None) -> None:
    """Raise ViewerUnavailable with an actionable message when GGUI cannot run."""
    if not vulkan_available(arch):
        why = unavailable_reason(arch)
        raise ViewerUnavailable(_UNAVAILABLE_HINT.format(why=f" ({why})" if why else ""))


class Viewer:
    """GGUI viewer. ``frame()`` runs one iteration (events, step, render,
    draw); ``run(max_frames)`` loops; ``snapshot()`` reads the window image.

    Cursor coordinates are GGUI's: u, v in [0, 1], v = 0 at the bottom.
    """

    ORBIT_DEG_PER_UNIT = 180.0  # degrees of orbit per window width of drag
    ZOOM_STEP = 1.1

    def __init__(
        self,
        sim,
        renderer: SplatRenderer,
        camera: Camera,
        show_window: bool = True,
        *,
        title: str = "taichi-splat",
        fracture: bool = True,
        overlay: bool = True,
        fps_limit: int = 60,
        check: bool = True,
        draw_tools: bool = True,
    ):
        runtime.ensure_init()
        if check:
            require_vulkan()
        import taichi as ti

        self.ti = ti
        self.sim = sim
        self.renderer = renderer
        self.camera = camera
        self.show_window = bool(show_window)
        self.overlay = overlay
        self.paused = False
        self.fracture = bool(fracture)
        self.draw_tools = bool(draw_tools)
        self.frames = 0
        self.fps = 0.0
        self._step_once = False
        self._last_t = None
        self._drag = None  # ('orbit', u, v) | ('grab', depth) while a button is held
        self._last_cursor = None
        self._last_buffer = None
        self._buttons = (False, False)
        self.window = ti.ui.Window(title, (renderer.width, renderer.height), show_window=self.show_window, vsync=False, fps_limit=fps_limit)
        self.canvas = self.window.get_canvas()
        self.gui = self.window.get_gui() if overlay else None

    # -- input handlers (driven by real events, or directly by tests) ------------
    def pointer_down(self, u: float, v: float, button: str = "left", alt: bool = False) -> None:
        if button == "right" or (button == "left" and alt):
            self._drag = ("orbit", u, v)
            return
        if button != "left":
            return
        pid, world = self.renderer.pick(u, v)
        if pid < 0:
            self._drag = None
            return
        f = self.camera.basis()[0]
        depth = float(np.dot(world - self.camera.position, f))
        self._drag = ("grab", depth, pid)
        self.sim.grab_begin(int(pid), np.asarray(world, np.float64))

    def pointer_move(self, u: float, v: float) -> None:
        if self._drag is None:
            return
        if self._drag[0] == "orbit":
            _, u0, v0 = self._drag
            self.camera.orbit(-(u - u0) * self.ORBIT_DEG_PER_UNIT, -(v - v0) * self.ORBIT_DEG_PER_UNIT)
            self._drag = ("orbit", u, v)
        else:
            self.sim.grab_move(self.grab_point(u, v, self._drag[1]))

    def pointer_up(self, button: str = "left") -> None:
        if self._drag is not None and self._drag[0] == "grab":
            self.sim.grab_end()
        self._drag = None

    def grab_point(self, u: float, v: float, depth: float) -> np.ndarray:
        """World point under (u, v) in the plane facing the camera at `depth`."""
        d = self.camera.ray_through(u, v, self.renderer.width / self.renderer.height)
        return self.camera.position + depth * d

    def handle_drag(self, u0: float, v0: float, u1: float, v1: float, button: str = "left", steps: int = 4, alt: bool = False) -> None:
        """A whole drag from (u0, v0) to (u1, v1): press, `steps` moves, release."""
        self.pointer_down(u0, v0, button, alt)
        for k in range(1, steps + 1):
            t = k / steps
            self.pointer_move(u0 + t * (u1 - u0), v0 + t * (v1 - v0))
        self.pointer_up(button)

    def handle_key(self, key: str) -> None:
        """React to one key (names as ti.ui reports them: 'a', ' ', 'Up', ...)."""
        ti = self.ti
        k = key.lower() if len(key) == 1 else key
        if k in (" ", ti.ui.SPACE):
            self.paused = not self.paused
        elif k in ("n", "."):
            self._step_once = True
        elif k == "r":
            self.sim.reset()
        elif k == "f":
            self.fracture = not self.fracture
            self.sim.set_fracture(self.fracture)
        elif k == "t":
            self.draw_tools = not self.draw_tools
        elif k == "c":
            _, right, _ = self.camera.basis()
            self.sim.cut_plane(np.array(self.camera.target, np.float64), right)
        elif k in ("=", "+", "w"):
            self.camera.zoom(self.ZOOM_STEP)
        elif k in ("-", "_", "s"):
            self.camera.zoom(1.0 / self.ZOOM_STEP)
        elif k == ti.ui.LEFT:
            self.camera.orbit(5.0, 0.0)
        elif k == ti.ui.RIGHT:
            self.camera.orbit(-5.0, 0.0)
        elif k == ti.ui.UP:
            self.camera.orbit(0.0, 5.0)
        elif k == ti.ui.DOWN:
            self.camera.orbit(0.0, -5.0)
        elif k == ti.ui.ESCAPE:
            self.window.running = False

    def _poll_window(self) -> None:
        """Translate real window input (only when the window is shown).

        ti.ui's Python events carry a key but not whether it was a press or a
        release, and asking for one kind drops the other, so keys come from the
        press events and mouse buttons from their held state, frame to frame."""
        ti = self.ti
        w = self.window
        u, v = w.get_cursor_pos()
        lmb, rmb = w.is_pressed(ti.ui.LMB), w.is_pressed(ti.ui.RMB)
        for e in w.get_events(ti.ui.PRESS):
            if e.key not in (ti.ui.LMB, ti.ui.RMB, ti.ui.MMB):
                self.handle_key(e.key)
        was_l, was_r = self._buttons
        if lmb and not was_l and self._drag is None:
            self.pointer_down(u, v, "left", alt=w.is_pressed(ti.ui.ALT))
        elif rmb and not was_r and self._drag is None:
            self.pointer_down(u, v, "right")
        elif self._drag is not None and not (lmb or rmb):
            self.pointer_up()
        elif self._drag is not None and (u, v) != self._last_cursor:
            self.pointer_move(u, v)
        self._buttons = (lmb, rmb)
        self._last_cursor = (u, v)

    # -- loop ------------------------------------------------------------------
    def draw(self) -> None:
        """Render the simulation's splats and put the image on the canvas."""
        out = self.sim.render_fields()
        c, u, v, nr, col, icol, n = out
        shading = self.sim.shading_fields()
        self.renderer.set_tools(simulation_tools(self.sim) if self.draw_tools else [])
        self.renderer.render(self.camera, c, u, v, nr, col, icol, n=int(n), **shading)
        self.canvas.set_image(self.renderer.image)
        if self.gui is not None:
            wf = min(1.0, 300.0 / self.renderer.width)  # about 300 x 66 pixels
            hf = min(1.0, 66.0 / self.renderer.height)
            with self.gui.sub_window("stats", 0.0, 0.0, wf, hf) as g:
                g.text(f"{self.fps:5.1f} fps   {int(getattr(self.sim, 'num_splats', n))} splats")
                state = "paused" if self.paused else "running"
                g.text(f"{state}   fracture {'on' if self.fracture else 'off'}   "
                       f"tools {'on' if self.draw_tools else 'off'}")

    def frame(self) -> None:
        """One iteration: input, simulation step (unless paused), draw, show."""
        if self.show_window:
            self._poll_window()
        if not self.paused or self._step_once:
            self.sim.step()
            self._step_once = False
        self.draw()
        now = time.perf_counter()
        if self._last_t is not None:
            dt = max(now - self._last_t, 1e-6)
            self.fps = 1.0 / dt if self.fps == 0.0 else 0.9 * self.fps + 0.1 / dt
        self._last_t = now
        self.frames += 1
        if self.show_window:
            self.window.show()
        else:
            # offscreen there is no show() (it crashes); reading the image back
            # is what renders the frame (and lets imgui lay its windows out)
            self._last_buffer = self.window.get_image_buffer_as_numpy()

    @property
    def running(self) -> bool:
        return bool(self.window.running)

    def run(self, max_frames: int | None = None) -> int:
        """Loop until the window closes (or max_frames). Returns frames run."""
        if max_frames is None and not self.show_window:
            raise ValueError("an offscreen viewer needs max_frames")
        k = 0
        while self.running and (max_frames is None or k < max_frames):
            self.frame()
            k += 1
        return k

    def snapshot(self) -> np.ndarray:
        """The window content as uint8 (H, W, 3), row 0 the top."""
        a = self._last_buffer if self._last_buffer is not None else self.window.get_image_buffer_as_numpy()
        # (W, H, 4) floats, y up
        rgb = np.asarray(a)[:, :, :3].transpose(1, 0, 2)[::-1]
        return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def close(self) -> None:
        try:
            self.window.destroy()
        except Exception:
            pass
