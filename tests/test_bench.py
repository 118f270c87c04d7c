"""The splats-vs-points comparison benchmark (quick mode) writes its report,
and splats reach hole-free rendering with fewer primitives than points."""
import json

import numpy as np

from taichi_splat.bench import compare as bench


def test_raster_silhouette_matches_ray_cast():
    from taichi_splat import geometry, render
    mesh, _ = geometry.load_mesh("torus", size=0.5)
    W, H = 40, 30
    cam = render.Camera.framing(mesh.bounds[0], mesh.bounds[1], aspect=W / H)
    fast = bench.raster_silhouette(mesh.vertices, mesh.faces, cam, W, H)
    ref = render.mesh_silhouette(mesh.vertices, mesh.faces, cam, W, H)
    assert fast.sum() > 50
    assert (fast != ref).sum() <= 2


def test_compare_quick(tmp_path):
    rc = bench.main(["--out", str(tmp_path), "--what", "compare", "--quick"])
    assert rc == 0
    for name in ("compare.md", "compare.json", "compare.png", "equal_quality.png", "same_count.png",
                 "README_table.md"):
        assert (tmp_path / name).is_file() and (tmp_path / name).stat().st_size > 0, name
    res = json.loads((tmp_path / "compare.json").read_text())
    assert res["quick"] and res["image"] == [320, 240]
    d = res["models"]["sphere"]
    r = d["ratios"]
    for key in ("primitives", "bytes", "render_ms", "ms_per_step", "fps"):
        assert key in r
    assert set(r["ms_per_step"]) == set(res["modes"])
    assert all(np.isfinite(v) and v > 0 for v in r["ms_per_step"].values())
    # equal visual quality: both hole-free, splats with fewer primitives
    assert d["splats"]["hole_free"] and d["points"]["hole_free"]
    assert d["splats"]["holes"] < bench.HOLE_LIMIT and d["points"]["holes"] < bench.HOLE_LIMIT
    assert d["splats"]["count"] < d["points"]["count"]
    assert r["primitives"] > 1.0
    # points at the splat count show holes
    assert d["points_at_splat_count"]["holes"] > d["splats"]["holes"]
    assert d["points_at_splat_count"]["holes"] > bench.HOLE_LIMIT
    for prim in ("splats", "points"):
        for m in res["modes"]:
            s = d["sim"][prim][m]
            assert s["finite"] and s["bytes"] > 0 and s["ms_per_step"] > 0
    assert "field_bytes" in d["sim"]["splats"][res["modes"][0]]
    md = (tmp_path / "compare.md").read_text()
    assert "points/splats" in md and "Machine:" in md


def test_solver_benchmark_rows():
    """The solver benchmark times the splat step, the same clusters as points (the
    NumPy reference's own computation) and the NumPy step, for every case."""
    from taichi_splat.bench import solver as bench_solver
    rows = bench_solver.bench_size(1500, repeats=1, steps=3, numpy_repeats=1)
    assert [r["mode"] for r in rows] == ["rigid", "quadratic", "quadratic+plastic"]
    for r in rows:
        assert r["n"] > 1000 and r["k"] == r["n"] // 50 and r["memberships"] > r["n"]
        for key in ("steps_per_s", "drawn_steps_per_s", "points_steps_per_s", "numpy_steps_per_s", "frames_per_s",
                    "speedup", "speedup_same_step", "us_per_membership"):
            assert np.isfinite(r[key]) and r[key] > 0, key
        assert np.isclose(r["speedup"], r["steps_per_s"] / r["numpy_steps_per_s"])
        assert np.isclose(r["speedup_same_step"], r["points_steps_per_s"] / r["numpy_steps_per_s"])


def test_interactive_fps_rows():
    from taichi_splat.bench import solver as bench_solver
    rows = bench_solver.interactive_fps(1500, substeps=(1, 2), frames=2, repeats=1, width=64, height=48)
    assert [(r["mode"], r["substeps"]) for r in rows] == [(m, s) for m in ("rigid", "linear", "quadratic+plastic")
                                                         for s in (1, 2)]
    assert all(r["n"] > 1000 and np.isfinite(r["fps"]) and r["fps"] > 0 and
               np.isclose(r["fps"] * r["ms_per_frame"], 1e3) for r in rows)


def test_quick_solver_json_holds_its_rows(tmp_path):
    assert bench.main(["--out", str(tmp_path), "--what", "solver", "--quick"]) == 0
    data = json.loads((tmp_path / "solver.json").read_text())
    rows = data["rows"]
    assert [r["mode"] for r in rows] == ["rigid", "quadratic", "quadratic+plastic"]
    for r in rows:
        assert r["n"] > 2000 and r["steps_per_s"] > 0 and r["numpy_steps_per_s"] > 0
        assert r["points_steps_per_s"] is None  # --quick leaves out the point-primitive run
    assert "steps/s" in (tmp_path / "solver.txt").read_text()


def test_a_benchmark_without_rows_writes_no_json(tmp_path):
    import pytest
    with pytest.raises(RuntimeError, match="the nothing benchmark returned no rows"):
        bench._run_captured(tmp_path, "nothing", lambda: None)
    assert not (tmp_path / "nothing.json").exists()
