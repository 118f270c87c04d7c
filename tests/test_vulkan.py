"""The GPU code path (SPIR-V) on Taichi's Vulkan backend: solver tests and rendered
frames on arch vulkan match arch cpu. Here Vulkan is Mesa's software lavapipe
(.ci/run installs it), so this runs on any machine; skipped where Vulkan is absent.
Each arch needs its own process (Taichi is initialised once per process)."""
import functools
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, run_cli


@functools.lru_cache(maxsize=None)
def arch_available(arch: str) -> bool:
    """Whether Taichi initialises on `arch` here (asked in a fresh process)."""
    probe = (f"import taichi as ti; ti.init(arch=ti.{arch}); "
             f"print(ti.lang.impl.current_cfg().arch == ti.{arch})")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=300)
    return res.returncode == 0 and res.stdout.strip().endswith("True")


def vulkan_available() -> bool:
    return arch_available("vulkan")


def cuda_available() -> bool:
    return arch_available("cuda")


needs_vulkan = pytest.mark.skipif("not vulkan_available()", reason="no Vulkan device (install mesa-vulkan-drivers)")


@needs_vulkan
def test_solver_tests_pass_on_vulkan():
    """The NumPy comparison of one substep in every mode, momentum over 240 substeps
    (test_solver's FREE_STEPS on vulkan; 960 on the CPU), fracture and a plane cut, run
    on arch vulkan. Lavapipe took 0.35 s per step (4 substeps) of the 5000-splat free
    flight alone on the 2-core VM, 2.4 s beside the rest of the suite: the elastic press
    (300 steps of 6000 splats) is left to the CPU run; probe, ground contact and elastic return run on Vulkan in the surgery and
    elastic_drop frames below, compared with the CPU's frame by frame."""
    env = {**os.environ, "TAICHI_SPLAT_ARCH": "vulkan"}
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "tests/test_solver.py",
                          "-k", "numpy_reference or momentum_conserved or fracture_splits or cut_plane"],
                         capture_output=True, text=True, cwd=ROOT, env=env, timeout=1200)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-2000:]
    assert re.search(r"\b4 passed", res.stdout), res.stdout[-1000:]


@needs_vulkan
@pytest.mark.parametrize("scene_name,frames", [("elastic_drop", 12), ("surgery", 8)])
def test_frames_match_between_cpu_and_vulkan(tmp_path, scene_name, frames):
    """The same scene rendered on both backends: mean absolute difference <= 0.05 of 255 in
    every frame. Measured 0.0001-0.0013 (elastic_drop) and 0.0008-0.0142 (surgery): float32
    rounding on two backends; consecutive frames differ by 0.15-2.5, so a run one frame
    behind, or frozen, fails."""
    import imageio.v3 as iio
    images = {}
    for arch in ("cpu", "vulkan"):
        out = tmp_path / arch
        res = run_cli("render", scene_name, "--arch", arch, "--no-mp4", "--frames-dir", str(out),
                      "--resolution", "96x72", "--frames", str(frames), "--quiet")
        assert res.returncode == 0, res.stderr[-2000:]
        assert "not available" not in res.stderr, res.stderr   # it really ran there
        images[arch] = [iio.imread(p).astype(np.float64) for p in sorted(out.glob("*.png"))]
    assert len(images["cpu"]) == len(images["vulkan"]) == frames
    for a, b in zip(images["cpu"], images["vulkan"]):
        assert np.abs(a - b).mean() <= 0.05


def test_missing_gpu_arch_falls_back_with_one_line(tmp_path):
    """--arch cuda where CUDA is absent renders on the CPU and says so in one line
    (Taichi's own fallback warnings are not shown)."""
    if cuda_available():  # asked of the runtime, not read from the output under test
        pytest.skip("CUDA is available here: nothing falls back")
    res = run_cli("render", "elastic_drop", "--arch", "cuda", "--frames", "1", "--resolution", "32x24", "--no-mp4",
                  "--frames-dir", str(tmp_path / "f"), "--quiet")
    assert res.returncode == 0, res.stderr[-2000:]
    lines = [line for line in res.stderr.splitlines() if "cuda" in line.lower()]
    assert lines == ["arch: cuda is not available here; running on cpu"], res.stderr
    assert (tmp_path / "f" / "frame_00000.png").exists()
