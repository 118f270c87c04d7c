"""Runtime settings: the CPU backend's worker threads."""
import os
import subprocess
import sys

import pytest

from conftest import ROOT
from taichi_splat import runtime
from taichi_splat.errors import InputError

# A fracturing, plastic drop with cuts' worth of topology changes left out: every
# parallel loop of a substep runs, and its positions are hashed bit for bit.
RUN = """
import hashlib, numpy as np, taichi as ti
from taichi_splat import geometry, runtime
runtime.init("cpu")
from taichi_splat.contact import Environment
from taichi_splat.model import Body, Material
from taichi_splat.solver import Simulation
mesh, _ = geometry.load_mesh("sphere", size=0.5)
splats = geometry.sample_splats(mesh, count=3000)
body = Body.from_splats(splats, 60, area=mesh.area, material=Material(mode="quadratic", plastic=True, fracture=1.0),
                        velocity=(0.0, -6.0, 0.0))
sim = Simulation([body], Environment(ground=-0.45), dt=1 / 60, substeps=4)
sim.step(30)
sim.frames()
print(ti.lang.impl.current_cfg().cpu_max_num_threads, hashlib.sha1(sim.positions().tobytes()).hexdigest())
"""


def test_cpu_threads_default_and_setting(monkeypatch):
    monkeypatch.delenv("TAICHI_SPLAT_CPU_THREADS", raising=False)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert runtime.cpu_threads() == runtime.CPU_THREADS_PER_CORE * cores
    monkeypatch.setenv("TAICHI_SPLAT_CPU_THREADS", "3")
    assert runtime.cpu_threads() == 3
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv("TAICHI_SPLAT_CPU_THREADS", bad)
        with pytest.raises(InputError, match=f"TAICHI_SPLAT_CPU_THREADS.*{bad!r}"):
            runtime.cpu_threads()


def test_results_do_not_depend_on_the_number_of_threads():
    """One worker thread and five give bit-identical positions: no parallel loop
    sums floats in an order that depends on how its iterations are shared out."""
    out = {}
    for threads in (1, 5):
        env = {**os.environ, "TAICHI_SPLAT_CPU_THREADS": str(threads), "TAICHI_SPLAT_ARCH": "cpu"}
        res = subprocess.run([sys.executable, "-c", RUN], capture_output=True, text=True, cwd=ROOT, env=env,
                             timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        used, digest = res.stdout.split()[-2:]
        assert int(used) == threads
        out[threads] = digest
    assert out[1] == out[5]


def test_remembered_source_excerpts_are_taichi_own(monkeypatch):
    """runtime keeps Taichi's per-node source excerpts (a compile-time saving): each
    one it hands out, new or remembered, is the text Taichi itself makes."""
    import taichi as ti
    from taichi.lang.ast.ast_transformer_utils import ASTTransformerContext
    runtime.ensure_init()
    remembered = ASTTransformerContext.get_pos_info
    assert remembered._taichi_splat_memo
    compared = []

    def checked(self, node):
        text = remembered(self, node)
        assert text == remembered.__wrapped__(self, node)
        compared.append(text)
        return text

    monkeypatch.setattr(ASTTransformerContext, "get_pos_info", checked)

    @ti.func
    def twice(v):
        return (v
                + v)

    @ti.kernel
    def fill(f: ti.template()):
        for i in f:
            if i % 2 == 0:
                f[i] = twice(float(i))
            else:
                f[i] = -1.0

    for _ in range(2):  # a second field: the kernel is made again, its excerpts remembered
        f = ti.field(ti.f32, 8)
        fill(f)
        assert f.to_numpy().tolist() == [0.0, -1.0, 4.0, -1.0, 8.0, -1.0, 12.0, -1.0]
    assert len(compared) > 20 and len(set(compared)) < len(compared)
    # ...and the sources it keeps are those inspect reads
    from taichi.lang import kernel_impl
    for _ in range(2):
        assert kernel_impl.getsourcelines(test_cpu_threads_default_and_setting) == \
            kernel_impl.getsourcelines.__wrapped__(test_cpu_threads_default_and_setting)
        assert kernel_impl.getsourcefile(checked) == kernel_impl.getsourcefile.__wrapped__(checked)
