"""Shared test helpers."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def tiny_scene(substeps: int = 2, fps: int = 10, duration: float = 0.5, extra: str = "") -> str:
    """A small, fast scene file: one 300-splat sphere rendered at 64x48."""
    return f"""
[scene]
name = "tiny"
substeps = {substeps}
[render]
resolution = [64, 48]
fps = {fps}
duration = {duration}
[[objects]]
shape = "sphere"
size = 0.3
position = [0.0, 0.5, 0.0]
count = 300
clusters = 4
{extra}"""


# `taichi-splat` as a user at a terminal starts it: with Ctrl-C delivered. A test
# suite started in the background (`cmd &` without job control) hands its children
# SIGINT ignored, and Python keeps an ignored SIGINT, so the interrupt tests restore it.
CLI_WITH_CTRL_C = [sys.executable, "-c",
                   "import runpy, signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
                   "runpy.run_module('taichi_splat.cli', run_name='__main__', alter_sys=True)"]


def run_cli(*args, cwd=None, timeout=600, **kw):
    """`taichi-splat ARGS` in a subprocess, from the repository root."""
    return subprocess.run([sys.executable, "-m", "taichi_splat.cli", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=timeout, **kw)


@pytest.fixture(autouse=True, scope="module")
def _room_for_fields():
    """After a test module, start Taichi afresh when its field trees near the
    backend's limit (runtime.SNODE_TREE_LIMIT): the suite builds hundreds of
    simulations in one process."""
    yield
    from taichi_splat import runtime
    if runtime.snode_trees() > runtime.SNODE_TREE_LIMIT // 3:  # one module makes up to ~210
        runtime.restart()
