"""Skinned meshes out: a USD stage (usd-core) and a folder of OBJ files."""
import sys

import numpy as np
import pytest
import trimesh

from conftest import run_cli, tiny_scene
from taichi_splat import scene
from taichi_splat.errors import InputError
from taichi_splat.mesh_export import require_usd
from taichi_splat.pipeline import simulate_export

# A 300-splat sphere at 10 fps, cut in two at 0.25 s and its halves drawn apart by gravity on the ground.
CUT = """
[[tools.cuts]]
time = 0.25
point = [0.0, 0.5, 0.0]
normal = [1.0, 0.0, 0.0]
"""


def _scene_file(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(tiny_scene(extra=CUT))
    return path


def _obj_pieces(path):
    """{object name: vertices} of one OBJ of the sequence."""
    loaded = trimesh.load(path, split_objects=True, group_material=False, process=False, force="scene")
    return {name: np.asarray(g.vertices) for name, g in loaded.geometry.items()}


def test_obj_folder_and_usd_stage_hold_the_same_moving_meshes(tmp_path):
    pxr = pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom
    path = _scene_file(tmp_path)
    objs = tmp_path / "objs"
    r = simulate_export(scene.build(scene.load_scene_dict(path)), 6, None, every=2, quiet=True, mesh_out=str(objs))
    assert r["pieces"] == 2
    names = sorted(p.name for p in objs.iterdir())
    assert names == [f"step_{s:06d}.obj" for s in (0, 2, 4, 6)]  # every 2nd step, no partial files left
    frames = {s: _obj_pieces(objs / f"step_{s:06d}.obj") for s in (0, 2, 4, 6)}
    assert len(frames[0]) == 1 and len(frames[6]) == 2  # one mesh, then two pieces after the cut
    usd = tmp_path / "out" / "liver.usda"  # the same run again (deterministic), into one USD stage
    r = simulate_export(scene.build(scene.load_scene_dict(path)), 6, None, every=2, quiet=True, mesh_out=str(usd))
    assert r["mesh_files"] == [str(usd)]
    assert sorted(p.name for p in usd.parent.iterdir()) == ["liver.usda"]  # renamed when complete
    stage = Usd.Stage.Open(str(usd))
    assert stage.GetTimeCodesPerSecond() == 10 and stage.GetFramesPerSecond() == 10
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 6)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    meshes = [UsdGeom.Mesh(p) for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert len(meshes) == 3  # split_0/piece_0, then split_1/piece_0 and piece_1
    for step, pieces in frames.items():
        shown = [m for m in meshes if m.ComputeVisibility(step) != UsdGeom.Tokens.invisible]
        assert len(shown) == len(pieces)
        for m in shown:
            assert step in m.GetPointsAttr().GetTimeSamples()  # a sample at every exported step it is shown
            points = np.asarray(m.GetPointsAttr().Get(step), np.float64)
            obj = pieces[f"object_{m.GetPrim().GetName()}"]
            assert points.shape == obj.shape  # topology once: the face indices are not time-sampled
            assert not m.GetFaceVertexIndicesAttr().GetTimeSamples()
            assert np.abs(points - obj).max() < 1e-6
            extent = np.asarray(m.GetExtentAttr().Get(step))
            assert np.allclose(extent, [points.min(0), points.max(0)])
    samples = sorted({t for m in meshes for t in m.GetPointsAttr().GetTimeSamples()})
    assert samples == [0, 2, 4, 6]
    first = meshes[0].GetPointsAttr()
    assert np.abs(np.asarray(first.Get(2)) - np.asarray(first.Get(0))).max() > 0.01  # it moves


def test_usd_without_usd_core_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pxr", None)
    with pytest.raises(InputError, match=r'pip install "taichi-splat\[usd\]"'):
        require_usd("--export-mesh")


def test_a_mesh_file_name_that_is_not_usd_is_refused(tmp_path):
    res = run_cli("simulate", str(_scene_file(tmp_path)), "--steps", "1", "--export-mesh", str(tmp_path / "a.obj"))
    assert res.returncode == 2 and "a.obj" in res.stderr and "folder" in res.stderr


def test_cli_without_usd_core_exits_2_before_any_work(tmp_path):
    import subprocess
    code = ("import sys; sys.modules['pxr'] = None; from taichi_splat.cli import main; "
            f"sys.exit(main(['simulate', {str(_scene_file(tmp_path))!r}, '--steps', '1', "
            f"'--export-mesh', {str(tmp_path / 'out.usd')!r}]))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and 'pip install "taichi-splat[usd]"' in res.stderr
    assert not (tmp_path / "out.usd").exists()
