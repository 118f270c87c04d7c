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
    assert "[Taichi]" not in res.stderr  # Taichi's start-up lines: only with --debug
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
    debug = run_cli("--debug", "scenes")
    assert debug.stdout == res.stdout and "[Taichi] version" in debug.stderr


UNWRITABLE = [
    (["render", "{scene}", "-o", "/proc/x.mp4"], "-o /proc/x.mp4"),
    (["render", "{scene}", "--frames-dir", "/proc/d"], "--frames-dir /proc/d"),
    (["render", "{scene}", "-o", "{tmp}/file.txt/x.mp4"], "file.txt is not a directory"),
    (["simulate", "{scene}", "--steps", "3", "--export", "/proc/e"], "--export /proc/e"),
    (["splat", "sphere", "-o", "/proc/x.ply"], "-o /proc/x.ply"),
]


@pytest.mark.parametrize("args,named", UNWRITABLE, ids=[n for _, n in UNWRITABLE])
def test_unwritable_output_exits_2_at_once_with_one_line(tmp_path, args, named):
    import time
    scene_file = tmp_path / "tiny.toml"
    scene_file.write_text(tiny_scene())
    (tmp_path / "file.txt").write_text("a file, not a folder")
    args = [a.format(scene=scene_file, tmp=tmp_path) for a in args]
    t0 = time.perf_counter()
    res = run_cli(*args)
    seconds = time.perf_counter() - t0
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and named in lines[0], res.stderr
    assert "Error" not in lines[0] and "Errno" not in lines[0]  # no exception class names
    assert res.stdout == ""
    assert seconds < 15  # no sampling, compiling or simulating first (about 1 s here; slack for a busy machine)


def test_scene_output_is_checked_too(tmp_path):
    scene_file = tmp_path / "tiny.toml"
    scene_file.write_text(tiny_scene().replace("[render]", '[render]\noutput = "/proc/tiny.mp4"'))
    res = run_cli("render", str(scene_file))
    assert res.returncode == 2
    assert res.stderr.strip() == (f"error: {scene_file}: render.output /proc/tiny.mp4: cannot write in /proc: "
                                  "its file system does not allow new files")


def _interrupt_render(tmp_path, trigger, delay):
    """Start a render in its own process group, wait for a stderr line starting with
    `trigger`, sleep `delay` s, then send SIGINT to the whole group (as Ctrl-C does)."""
    import os
    import signal
    import subprocess
    import time

    from conftest import CLI_WITH_CTRL_C, ROOT
    scene_file = tmp_path / "long.toml"
    scene_file.write_text(tiny_scene(fps=30, duration=30.0))
    out_dir = tmp_path / "out"
    proc = subprocess.Popen([*CLI_WITH_CTRL_C, "render", str(scene_file), "-o",
                             str(out_dir / "long.mp4")], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        seen = []
        for line in proc.stderr:
            seen.append(line)
            if line.startswith(trigger):
                break
        time.sleep(delay)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    time.sleep(0.5)  # anything that would still write after the exit has had time to
    return proc.returncode, "".join(seen) + err, out_dir


@pytest.mark.parametrize("trigger,delay", [("scene ", 0.0), ("scene ", 0.15), ("frames ", 0.0), ("frames ", 0.3)])
def test_interrupted_render_leaves_no_file(tmp_path, trigger, delay):
    rc, err, out_dir = _interrupt_render(tmp_path, trigger, delay)
    assert rc == 130, err
    assert "interrupted" in err and "Traceback" not in err
    assert list(out_dir.iterdir()) == [], err


def triangle_soup(path, n=100, seed=1):
    """`n` disconnected random triangles in a 2 x 2 x 2 box, as a binary STL."""
    import trimesh
    rng = np.random.default_rng(seed)
    v = (rng.uniform(-1, 1, (n, 1, 3)) + rng.normal(0, 0.08, (n, 3, 3))).reshape(-1, 3)
    trimesh.Trimesh(v, np.arange(3 * n).reshape(n, 3), process=False).export(path)
    return path


def test_splat_prints_the_file_size_and_the_memory_apart(tmp_path):
    out = tmp_path / "t.ply"
    res = run_cli("splat", "torus", "--count", "500", "-o", str(out))
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    size = out.stat().st_size
    assert info["file_bytes"] == size and info["memory_bytes"] > 0 and info["memory_bytes"] != size
    assert f"-> {out} ({size} bytes; {info['memory_bytes']} bytes of splat arrays in memory)" in res.stderr


def test_splat_warns_when_the_coverage_target_is_missed(tmp_path, monkeypatch, capfd):
    # The sampler inserts splats until the target is met, so no ordinary mesh
    # misses it any more: make its coverage loop come up short.
    from taichi_splat import cli
    from taichi_splat.geometry import coverage
    real = coverage._cover
    monkeypatch.setattr(coverage, "_cover", lambda *a, **kw: min(real(*a, **kw), 0.98))
    assert cli.main(["splat", "torus", "--count", "300", "-o", str(tmp_path / "s.ply")]) == 0
    out, err = capfd.readouterr()
    info = json.loads(out)
    assert info["coverage"] < 0.999
    line = [ln for ln in err.splitlines() if "below the target" in ln]
    assert len(line) == 1 and line[0].startswith("warning: ")
    assert f"cover {info['coverage']:.2%} of the surface, below the target 99.90%" in line[0]
    ok = run_cli("splat", "torus", "--count", "500", "-o", str(tmp_path / "t.ply"))
    assert "below the target" not in ok.stderr


@pytest.mark.parametrize("content", [b"hello, this is text\nnot a mesh\n", b"solid x\nfacet normal 0 0 1\n",
                                     bytes(range(256)) * 2], ids=["text", "cut-short-ascii", "random-bytes"])
def test_a_file_that_is_not_stl_says_so(tmp_path, content):
    path = tmp_path / "fake.stl"
    path.write_bytes(content)
    res = run_cli("splat", str(path), "-o", str(tmp_path / "f.ply"))
    assert res.returncode == 2
    assert res.stderr.startswith(f"error: {path}: not a readable STL file: ") and "empty" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
