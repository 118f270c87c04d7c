"""Batch sweeps (taichi-splat sweep): job folders and the manifest, failures
recorded, resuming, Ctrl-C, a bad --set refused before any job, and Ray giving
the pool's results."""
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from taichi_splat import sweep
from taichi_splat.errors import InputError

from conftest import CLI_WITH_CTRL_C, ROOT, run_cli, tiny_scene

pytestmark = pytest.mark.slow

# 2 x 2 jobs (a product, not a zip: 4 rows, not 2); max_speed 1e-6 makes the health
# guard stop the job at its first step. Each job builds and compiles a simulation.
SETS = ["--set", "scene.seed=0:2", "--set", "scene.max_speed=1000,0.000001"]
FRAMES = ["--frames", "3"]


def manifest(out):
    return [json.loads(line) for line in (out / "manifest.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("sweep") / "tiny.toml"
    path.write_text(tiny_scene(duration=0.3))
    return path


@pytest.fixture(scope="module")
def first_sweep(scene_file):
    out = scene_file.parent / "out"
    res = run_cli("sweep", str(scene_file), *SETS, *FRAMES, "--simulate-only", "--out", str(out), "--workers", "2")
    return out, res


def test_a_sweep_writes_a_folder_and_a_row_per_job_and_records_failures(first_sweep):
    out, res = first_sweep
    assert res.returncode == 1, res.stderr  # some jobs failed
    rows = manifest(out)
    assert len(rows) == 4
    assert sorted((r["values"]["scene.seed"], r["values"]["scene.max_speed"]) for r in rows) == \
        sorted((s, v) for s in (0, 1) for v in (1000, 1e-6))
    done = [r for r in rows if r["status"] == "done"]
    failed = [r for r in rows if r["status"] == "failed"]
    assert len(done) == 2 and len(failed) == 2
    assert all(r["values"]["scene.max_speed"] == 1e-6 for r in failed)
    assert all("diverged at step 1" in r["error"] and "above the limit" in r["error"] for r in failed)
    for r in done:
        assert (out / r["job"]).is_dir() and r["outputs"] and r["frames"] == 3 and r["splats"] > 0
        assert r["pieces"] == 1 and 0 < r["max_speed"] < 50 and 0 <= r["shape_error"][0] < 0.05
        assert all((out / p).is_file() for p in r["outputs"])
    assert not [r for r in failed if (out / r["job"]).exists()]
    assert not list(out.glob(".*partial"))
    summary = run_cli("sweep", "--summary", str(out))
    assert summary.returncode == 0 and "2 done, 2 failed" in summary.stdout


def test_a_rerun_runs_only_what_is_missing(first_sweep, scene_file):
    out, _ = first_sweep
    args = ["sweep", str(scene_file), *SETS, *FRAMES, "--simulate-only", "--out", str(out), "--workers", "2"]
    before = {r["job"]: r for r in manifest(out)}
    done = sorted(j for j, r in before.items() if r["status"] == "done")
    removed = done[0]
    import shutil
    shutil.rmtree(out / removed)
    res = run_cli(*args)
    result = json.loads(res.stdout)
    assert result["ran"] == 3 and result["skipped"] == 1  # the deleted job and the two failed ones
    after = {r["job"]: r for r in manifest(out)}
    assert after[removed]["status"] == "done" and (out / removed).is_dir()
    assert all(after[j] == before[j] for j in done[1:])  # untouched


def test_a_bad_set_exits_2_before_any_job(scene_file, tmp_path):
    for bad, message in [("objects.0.material.youngs_modul=1", "unknown key"),
                         ("render.fps=0,30", "fps"), ("objects.3.count=10", "no entry '3'"),
                         ("scene.seed", "expected KEY=VALUES")]:
        res = run_cli("sweep", str(scene_file), "--set", bad, "--out", str(tmp_path / "bad"))
        assert res.returncode == 2 and message in res.stderr, (bad, res.stderr)
    assert not (tmp_path / "bad").exists()


def test_values_and_keys():
    assert sweep.parse_values("0:3", "k") == [0, 1, 2]
    assert sweep.parse_values("0.2:0.8:4", "k") == pytest.approx([0.2, 0.4, 0.6, 0.8])
    assert sweep.parse_values("1e5,true,soft_tissue,[0, 1, 2]", "k") == [1e5, True, "soft_tissue", [0, 1, 2]]
    raw = {"objects": [{"shape": "sphere"}]}
    sweep.apply_value(raw, "objects.0.material.youngs_modulus", 1e6)
    assert raw["objects"][0]["material"] == {"youngs_modulus": 1e6}
    with pytest.raises(InputError, match="a:b"):
        sweep.parse_values("3:1", "k")


def test_ctrl_c_leaves_a_valid_manifest_and_the_next_run_completes_it(scene_file, tmp_path):
    out = tmp_path / "out"
    # Two jobs: the manifest appears when the first is done, the Ctrl-C comes during the
    # second (it takes seconds to build and compile; the poll is every 0.2 s).
    args = ["sweep", str(scene_file), "--set", "scene.seed=0:2", *FRAMES, "--simulate-only", "--out", str(out),
            "--workers", "1"]
    proc = subprocess.Popen(CLI_WITH_CTRL_C + args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not (out / "manifest.jsonl").exists():
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    rows = manifest(out)  # valid JSON lines
    assert {r["status"] for r in rows} <= {"done", "interrupted"} and any(r["status"] == "interrupted" for r in rows)
    assert not list(out.glob(".*partial")) and not list(out.glob(".*"))
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(r["job"] for r in rows
                                                                          if r["status"] == "done")
    res = run_cli(*args)
    assert res.returncode == 0, res.stderr
    assert [r["status"] for r in manifest(out)] == ["done"] * 2


# Ray's part is where the jobs run, not what they compute: two of the pool's jobs (one
# done, one failed) on a one-CPU head, no dashboard, show that Ray gives the pool's rows
# and byte-identical outputs, and records a failure. (The six jobs on two CPUs took
# ~270 s: each Ray worker starts and compiles on its own.)
RAY_SETS = ["--set", "scene.seed=0", "--set", "scene.max_speed=1000,0.000001"]


def test_ray_gives_the_pool_results(first_sweep, scene_file, tmp_path):
    pytest.importorskip("ray")
    out_pool, _ = first_sweep
    port = "6391"
    import secrets  # Ray >= 2.61 authenticates every cluster by a token: the same one for head and client
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_TOKEN": secrets.token_hex(16)}
    ray = [sys.executable, "-m", "ray.scripts.scripts"]
    started = subprocess.run(ray + ["start", "--head", "--num-cpus=1", "--node-ip-address=127.0.0.1",
                                    f"--port={port}", "--include-dashboard=false", "--disable-usage-stats"],
                             capture_output=True, text=True, env=env, timeout=180)
    assert started.returncode == 0, started.stderr
    try:
        out = tmp_path / "ray"
        res = run_cli("sweep", str(scene_file), *RAY_SETS, *FRAMES, "--simulate-only", "--out", str(out),
                      "--ray", f"127.0.0.1:{port}", env=env, timeout=600)
        assert res.returncode == 1, res.stderr  # the failed job
    finally:
        subprocess.run(ray + ["stop", "--force"], capture_output=True, env=env, timeout=120)
    keep = ("job", "values", "status", "error", "frames", "splats", "pieces", "max_speed", "shape_error", "outputs")
    pool_rows = {r["job"]: {k: r.get(k) for k in keep} for r in manifest(out_pool)}
    ray_rows = {r["job"]: {k: r.get(k) for k in keep} for r in manifest(out)}
    assert len(ray_rows) == 2 and sorted(r["status"] for r in ray_rows.values()) == ["done", "failed"]
    assert ray_rows == {job: pool_rows[job] for job in ray_rows}
    for r in ray_rows.values():
        for p in r["outputs"]:
            assert (out / p).read_bytes() == (out_pool / p).read_bytes(), p
