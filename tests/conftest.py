"""Shared test helpers."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Taichi's offline cache (~/.cache/taichi/ticache, shared by the workers and every
# subprocess) keeps at most 100 MB by default and drops a quarter of it, least
# recently used first, whenever a process ends above that: the suite's kernels
# fill it, so kernels compiled early were compiled again later. The suite's
# processes keep up to 1 GiB (a setting of Taichi's; the package is unchanged).
os.environ.setdefault("TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES", str(1 << 30))

# The two workers (`-n 2 --dist loadfile`) take whole files from one queue. xdist
# orders it by the number of tests per file, which put the longest files (few,
# slow tests) last, with one worker busy long after the other had finished. These
# files go first, longest first, measured on 2 cores (2026-12-18); the rest follow
# in their usual order.
LONGEST_FIRST = ["test_vulkan.py", "test_sweep.py", "test_scenes_cli.py", "test_solid.py", "test_reliability.py",
                 "test_solver.py", "test_bench.py", "test_elastic.py", "test_runtime.py", "test_moments.py"]


def pytest_configure(config):
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False   # keep the order below


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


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
    """After a test module that made fields, start Taichi afresh. The suite builds
    hundreds of simulations in one process, and the backend holds at most
    runtime.SNODE_TREE_LIMIT field trees (one module makes up to ~210). And Taichi's
    offline cache keys a kernel by its fields' ids, which count the fields made
    before in the process: each module starting from none, its kernels get the same
    keys whichever modules its worker ran before, and load from the cache on the
    next run instead of being compiled again."""
    yield
    from taichi_splat import runtime
    if runtime.snode_trees() > 0:
        runtime.restart()
