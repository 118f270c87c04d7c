"""Scene files and the command line: every shipped scene loads and steps; render,
simulate and splat produce readable output; bad input exits 2 with its message."""
import json

import imageio.v3 as iio
import numpy as np
import pytest

from taichi_splat import cli, scene
from taichi_splat.errors import InputError

from conftest import run_cli, tiny_scene

TINY = tiny_scene(extra="""[[tools.cuts]]
time = 0.2
point = [0.0, 0.5, 0.0]
normal = [1.0, 0.0, 0.0]
""")


def test_shipped_scenes_cover_the_required_kinds():
    names = {p.stem for p in scene.shipped_scenes()}
    assert {"elastic_drop", "plastic_press", "quadratic_wobble", "stretch_tear", "surgery", "pile",
            "points_vs_splats"} <= names


@pytest.mark.parametrize("path", scene.shipped_scenes(), ids=lambda p: p.stem)
def test_every_shipped_scene_validates(path):
    cfg = scene.load_scene_dict(path)
    assert cfg["objects"] and cfg["scene"]["description"]


def test_scenes_build_and_step_finite():
    """All shipped scenes in one process, small versions: each builds and takes three finite steps."""
    for path in scene.shipped_scenes():
        cfg = scene.load_scene_dict(path)
        for obj in cfg["objects"]:  # small versions: this is a smoke test of the set-up
            obj["count"] = min(obj["count"], 600)
            obj["clusters"] = min(obj["clusters"] or 8, 8)
        built = scene.build(cfg)
        built.sim.step(3)
        x = built.sim.positions()
        assert np.isfinite(x).all(), path.stem


def test_render_tiny_scene_makes_playable_mp4_and_pngs(tmp_path):
    scene_file = tmp_path / "tiny.toml"
    scene_file.write_text(TINY)
    out = tmp_path / "out.mp4"
    res = run_cli("render", str(scene_file), "-o", str(out), "--frames-dir", str(tmp_path / "frames"), "--quiet")
    assert res.returncode == 0, res.stderr
    frames = list(iio.imiter(out))
    assert len(frames) == 5 and frames[0].shape == (48, 64, 3)
    pngs = sorted((tmp_path / "frames").glob("*.png"))
    assert len(pngs) == 5
    img = iio.imread(pngs[0])
    assert img.shape == (48, 64, 3) and img.std() > 5  # not a blank frame
    assert not list(tmp_path.glob(".*partial*"))
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["pieces"] == 2  # the cut at t = 0.2 split the sphere


def test_simulate_export_writes_plys(tmp_path):
    scene_file = tmp_path / "tiny.toml"
    scene_file.write_text(TINY)
    res = run_cli("simulate", str(scene_file), "--steps", "4", "--export", str(tmp_path / "ply"), "--every", "2",
                  "--quiet")
    assert res.returncode == 0, res.stderr
    files = sorted((tmp_path / "ply").glob("step_*.ply"))
    assert [f.name for f in files] == ["step_000000.ply", "step_000002.ply", "step_000004.ply"]
    from taichi_splat.geometry import read_splats_ply
    splats, extra = read_splats_ply(files[-1])
    assert len(splats) > 200 and np.isfinite(splats.positions).all()
    assert set(extra) >= {"object", "piece"} and (splats.cluster_ids >= 0).all()


def test_splat_command(tmp_path):
    out = tmp_path / "s.ply"
    res = run_cli("splat", "torus", "--count", "2000", "-o", str(out))
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout.strip().splitlines()[-1])
    assert info["coverage"] >= 0.999 and abs(info["splats"] - 2000) < 200 and info["memory_bytes"] > 0
    assert out.exists()


def test_scenes_command_lists_each_scene():
    res = run_cli("scenes")
    assert res.returncode == 0
    lines = [ln for ln in res.stdout.splitlines() if ln.strip() and not ln.startswith("[Taichi]")]
    assert len(lines) == len(scene.shipped_scenes())
    assert all(ln.split()[0] in {p.stem for p in scene.shipped_scenes()} for ln in lines)


@pytest.mark.parametrize("args", [["--help"], ["render", "--help"], ["view", "--help"], ["simulate", "--help"],
                                  ["splat", "--help"], ["bench", "--help"], ["scenes", "--help"]])
def test_help_everywhere(args, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(args)
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


BAD_SCENES = [
    ("[[objects]]\nshape = 'sphere'\ncolour = [1, 0, 0]\n", "unknown key 'objects[0].colour'"),
    ("[[objects]]\nshape = 'cube'\n", "objects[0].shape = 'cube' is invalid"),
    ("[[objects]]\nshape = 'sphere'\nsize = -1.0\n", "objects[0].size = -1.0 is invalid"),
    ("[[objects]]\nshape = 'sphere'\ncount = 'many'\n", "objects[0].count = 'many' is invalid; allowed: an integer"),
    ("[[objects]]\nshape = 'sphere'\n[objects.material]\nalpha = nan\n", "objects[0].material.alpha = nan"),
    ("[[objects]]\nshape = 'sphere'\ncount = 900000000\n", "objects[0].count"),
    ("[[objects]]\nshape = 'sphere'\nmesh = 'a.obj'\n", "exactly one of 'shape', 'mesh' and 'splats'"),
    ("[[objects]]\nmesh = 'missing.obj'\n", "missing.obj: no such mesh file"),
    ("[scene]\nname = 'x'\n", "missing required key 'objects'"),
    ("[render]\nresolution = [10, 10]\n[[objects]]\nshape = 'sphere'\n", "render.resolution"),
    ("[render]\ndraw_tools = 'yes'\n[[objects]]\nshape = 'sphere'\n",
     "render.draw_tools = 'yes' is invalid; allowed: true or false"),
    ("this is not toml", "not valid TOML"),
    ("[[objects]]\nshape = 'sphere'\n[[tools.probes]]\nradius = 0.1\nkeyframes = [[1.0, 0, 0, 0], [0.0, 0, 0, 0]]\n",
     "sorted by time"),
    ("[[objects]]\nshape = 'sphere'\n[[tools.cuts]]\npoint = [0, 0, 0]\n",
     "tools.cuts[0]: needs either 'normal' (a plane cut) or both 'blade_end' and 'sweep'"),
    ("[[objects]]\nshape = 'sphere'\n[[tools.cuts]]\npoint = [0, 0, 0]\nnormal = [1, 0, 0]\nsweep = [0, 1, 0]\n",
     "tools.cuts[0]: needs either 'normal'"),
    ("[[objects]]\nshape = 'sphere'\n[[tools.cuts]]\npoint = [0, 0, 0]\nblade_end = [0, 0, 1]\nsweep = [0, 0, 2]\n",
     "tools.cuts[0]: blade_end - point = (0.0, 0.0, 1.0) and sweep = (0.0, 0.0, 2.0) must be non-zero and not"),
    ("[[objects]]\nshape = 'sphere'\n[[tools.cuts]]\npoint = [0, 0, 0]\nnormal = [1, 0, 0]\nduration = 1.0\n",
     "tools.cuts[0]: 'duration' = 1.0 applies to blade cuts only"),
    ("[[objects]]\nshape = 'sphere'\n[[tools.cuts]]\npoint = [0, 0, 0]\nnormal = [0, 0, 0]\n",
     "tools.cuts[0]: normal = (0.0, 0.0, 0.0) must be non-zero"),
]


@pytest.mark.parametrize("text,message", BAD_SCENES, ids=[m for _, m in BAD_SCENES])
def test_bad_scene_exits_2_with_message(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=None) as exc:
        cfg = scene.load_scene_dict(path)
        scene.build_bodies(cfg)
    assert message in str(exc.value) and str(path) in str(exc.value)


def test_bad_input_exit_codes(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(BAD_SCENES[0][0])
    res = run_cli("render", str(path))
    assert res.returncode == 2 and "unknown key 'objects[0].colour'" in res.stderr
    assert "Traceback" not in res.stderr
    assert run_cli("render", "no_such_scene").returncode == 2
    assert run_cli("render", "elastic_drop", "--resolution", "big").returncode == 2
    assert run_cli("splat", "no_such_shape.obj").returncode == 2
    assert run_cli("simulate", str(path), "--steps", "1").returncode == 2


def test_view_without_display_suggests_render():
    import os
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    res = run_cli("view", "elastic_drop", env=env, timeout=120)
    assert res.returncode == 1 and "taichi-splat render" in res.stderr and "Traceback" not in res.stderr


def test_point_primitives_stay_points_while_simulated():
    """The point objects of points_vs_splats keep zero splat axes (the point
    renderer draws them) however the drawn frames are formed."""
    from taichi_splat import pipeline, scene

    built = scene.build(scene.load_scene_dict(scene.find_scene("points_vs_splats")), resolution=(64, 48), frames=3)
    renderer = pipeline.SceneRenderer(built, resolution=(64, 48))
    ids = renderer.point_ids
    assert len(ids) > 0
    built.sim.step(3)
    renderer.render()
    axes = built.sim.state.axis_u.to_numpy()[ids]
    assert np.abs(axes).max() == 0.0
    # ...and the splat rasteriser draws none of them
    drawn = renderer.splats.ids_numpy()
    assert not np.isin(drawn[drawn >= 0], ids).any()


@pytest.mark.parametrize("policy", ["stop", "reset"])
def test_divergence_guard_end_to_end(tmp_path, policy):
    """A scene whose speed limit every motion exceeds: `stop` exits 1 with one line
    naming the step and the object; `reset` finishes, its summary listing the resets."""
    text = tiny_scene(duration=0.3).replace('name = "tiny"', f'name = "tiny"\nmax_speed = 1e-6\non_divergence = "{policy}"')
    path = tmp_path / "fast.toml"
    path.write_text(text)
    res = run_cli("render", str(path), "--no-mp4", "--frames-dir", str(tmp_path / "f"), "--quiet")
    if policy == "stop":
        assert res.returncode == 1, res.stderr
        lines = [line for line in res.stderr.splitlines() if line.startswith("error:")]
        assert len(lines) == 1 and "diverged at step 1: object 0 (object)" in lines[0], res.stderr
        assert "Traceback" not in res.stderr
        assert (tmp_path / "f" / "frame_00000.png").exists()  # the frames before stay readable
    else:
        assert res.returncode == 0, res.stderr
        summary = json.loads(res.stdout)
        assert summary["resets"] and summary["resets"][0] == [1, 0], summary
