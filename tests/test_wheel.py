"""A regular (non-editable) install ships the scenes: build the wheel, install it
into a fresh virtual environment and render the default scene from an empty folder."""
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from conftest import ROOT


@pytest.mark.slow
def test_wheel_install_renders_the_default_scene_from_an_empty_folder(tmp_path):
    src = tmp_path / "src"  # build from a copy, so the checkout gets no build/ or egg-info
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "taichi_splat", src / "taichi_splat", ignore=shutil.ignore_patterns("__pycache__"))
    dist = tmp_path / "dist"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                    "-q", "-w", str(dist), str(src)], check=True, timeout=300)
    wheel = next(dist.glob("taichi_splat-*.whl"))

    # A fresh venv that borrows this environment's dependencies (a .pth to our
    # site-packages, whose own .pth files, including the editable install's, are
    # not processed), with the wheel installed into it.
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    (site / "borrowed_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index", "-q",
                    str(wheel)], check=True, timeout=300)

    empty = tmp_path / "empty"
    empty.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH",)}
    exe = str(venv / "bin" / "taichi-splat")
    where = subprocess.run([str(py), "-c", "import taichi_splat; print(taichi_splat.__file__)"], cwd=empty,
                           capture_output=True, text=True, env=env, check=True).stdout.strip()
    assert where.startswith(str(site)), where  # the installed copy, not the checkout
    listed = subprocess.run([exe, "scenes"], cwd=empty, capture_output=True, text=True, env=env, timeout=120)
    assert listed.returncode == 0 and "elastic_drop" in listed.stdout, listed.stderr
    res = subprocess.run([exe, "render", "--frames", "2", "--resolution", "64x48", "--quiet"], cwd=empty,
                         capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    assert summary["frames"] == 2 and summary["mp4"] == "renders/elastic_drop.mp4"
    assert (empty / "renders" / "elastic_drop.mp4").stat().st_size > 0
