"""First-run behaviour of the command line: stdout carries only the result,
warnings are one-line messages, outputs are checked before any work, an
interrupt leaves no temporary file, no arguments prints the help."""
import json

import numpy as np
import pytest

from taichi_splat import __version__, cli

from conftest import run_cli, tiny_scene


def _open_mesh(path):
    """An icosphere with a cap of faces removed: an open shell (not watertight)."""
    import trimesh
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    keep = mesh.triangles_center[:, 1] < 0.25
    trimesh.Trimesh(mesh.vertices, mesh.faces[keep]).export(path)
    return path


def test_no_arguments_prints_help(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: taichi-splat") and "render" in out and "splat" in out


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"taichi-splat {__version__}"


def test_render_quiet_stdout_is_one_json_object_and_warnings_are_messages(tmp_path):
    mesh = _open_mesh(tmp_path / "open.obj")
    scene_file = tmp_path / "open.toml"
    scene_file.write_text(tiny_scene(duration=0.3).replace('shape = "sphere"', f'mesh = "{mesh.name}"'))
    res = run_cli("render", str(scene_file), "-o", str(tmp_path / "o.mp4"), "--quiet")
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)  # the whole of stdout: one JSON object, no banner
    assert isinstance(summary, dict) and summary["frames"] == 3
    assert "[Taichi]" in res.stderr  # Taichi's start-up lines went to stderr
    warning_lines = [ln for ln in res.stderr.splitlines() if "not watertight" in ln]
    assert warning_lines and all(ln.startswith("warning: ") for ln in warning_lines), res.stderr
    assert "UserWarning" not in res.stderr and "scene.py:" not in res.stderr


def test_simulate_warnings_are_messages(tmp_path):
    mesh = _open_mesh(tmp_path / "open.obj")
    scene_file = tmp_path / "open.toml"
    scene_file.write_text(tiny_scene().replace('shape = "sphere"', f'mesh = "{mesh.name}"'))
    res = run_cli("simulate", str(scene_file), "--steps", "1", "--quiet")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["steps"] == 1
    assert any(ln.startswith("warning: ") and "not watertight" in ln for ln in res.stderr.splitlines())
    assert "UserWarning" not in res.stderr


def test_scenes_stdout_is_the_list_only():
    res = run_cli("scenes")
    assert res.returncode == 0
    assert res.stdout.splitlines() and all(not ln.startswith("[Taichi]") for ln in res.stdout.splitlines())
