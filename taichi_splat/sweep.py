"""Batch runs: a scene swept over a product of parameter values, each job rendered
(or simulated and exported) into its own folder, recorded in a manifest.

    taichi-splat sweep SCENE --set objects.0.material.youngs_modulus=1e5,1e6 --set scene.seed=0:3 --out DIR
    taichi-splat sweep --summary DIR

Jobs run in a pool of worker processes (each starts Taichi once and runs several
jobs) or, with `--ray`, as Ray tasks. DIR/manifest.jsonl holds one JSON row per
job (rewritten atomically whenever a job ends); a job's outputs appear under
DIR/<job id>/ only when it has finished (they are written to DIR/.<job id>.partial/
and renamed), so a failed or interrupted job leaves nothing half-written. Running
the same sweep again skips the jobs that are done and whose folder is still there.
"""
from __future__ import annotations

import concurrent.futures as futures
import dataclasses
import hashlib
import itertools
import json
import multiprocessing
import os
import shutil
import signal
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

from .errors import InputError

MANIFEST = "manifest.jsonl"
SETTINGS = "sweep.json"


# --------------------------------------------------------------------------- parameters
def parse_values(text: str, key: str) -> list:
    """VALUES of one --set: `a:b` (integers a..b-1), `a:b:n` (n values from a to b,
    both included) or a comma list of TOML values (numbers, true/false, strings,
    [x, y, z]; bare words are strings)."""
    parts = text.split(":")
    if len(parts) in (2, 3) and not text.startswith(("[", '"', "'")):
        try:
            numbers = [float(p) for p in parts]
        except ValueError:
            numbers = None
        if numbers is not None:
            if len(parts) == 2:
                a, b = numbers
                if a != int(a) or b != int(b) or b <= a:
                    raise InputError(f"--set {key}={text}: a range a:b needs integers a < b (a:b:n for n values)")
                return list(range(int(a), int(b)))
            a, b, n = numbers
            if n != int(n) or n < 1:
                raise InputError(f"--set {key}={text}: the count n of a:b:n must be a whole number >= 1")
            return [float(v) for v in np.linspace(a, b, int(n))]
    values, depth, start = [], 0, 0
    for i, ch in enumerate(text + ","):
        if ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            item = text[start:i].strip()
            start = i + 1
            if not item:
                raise InputError(f"--set {key}={text}: an empty value in the list")
            try:
                values.append(tomllib.loads(f"v = {item}")["v"])
            except tomllib.TOMLDecodeError:
                values.append(item)
    return values


def parse_set(text: str) -> tuple[str, list]:
    if "=" not in text:
        raise InputError(f"--set {text}: expected KEY=VALUES, e.g. objects.0.material.youngs_modulus=1e5,1e6")
    key, values = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise InputError(f"--set {text}: the key {key!r} is not a dotted path like scene.seed")
    return key, parse_values(values.strip(), key)


def apply_value(raw: dict, key: str, value) -> None:
    """Set `key` (dotted; a number indexes an array of tables) in a raw scene dict."""
    node = raw
    parts = key.split(".")
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                where = ".".join(parts[:depth])
                raise InputError(f"--set {key}: {where} has {len(node)} entries, no entry {part!r}")
            if last:
                raise InputError(f"--set {key}: cannot replace a whole table")
            node = node[int(part)]
            continue
        if not isinstance(node, dict):
            raise InputError(f"--set {key}: {'.'.join(parts[:depth])} is a value, not a table")
        if last:
            node[part] = value
        else:
            node = node.setdefault(part, {})


@dataclasses.dataclass
class Job:
    id: str
    values: dict
    config: dict    # the validated scene with the job's values


def job_id(values: dict) -> str:
    return hashlib.sha1(json.dumps(values, sort_keys=True).encode()).hexdigest()[:10]


def plan(scene_path: Path, sets: list[tuple[str, list]]) -> list[Job]:
    """Every job of the product of the --set values, each validated as a scene
    (an unknown key or a value the scene refuses is an InputError naming it)."""
    from . import scene
    text = scene_path.read_text(encoding="utf-8")
    keys = [k for k, _ in sets]
    if len(set(keys)) != len(keys):
        raise InputError(f"--set: a key is given twice ({', '.join(k for k in keys if keys.count(k) > 1)})")
    jobs = []
    for combo in itertools.product(*[v for _, v in sets]):
        values = dict(zip(keys, combo))
        raw = tomllib.loads(text)
        for key, value in values.items():
            apply_value(raw, key, value)
        where = f"{scene_path} with " + ", ".join(f"{k}={v!r}" for k, v in values.items())
        try:
            config = scene.parse_scene(raw, str(scene_path), base_dir=scene_path.parent)
        except InputError as exc:
            raise InputError(f"--set: {exc}".replace(f"{scene_path}:", f"{where}:", 1)) from None
        jobs.append(Job(job_id(values), values, config))
    return jobs


# --------------------------------------------------------------------------- one job
def run_job(config: dict, values: dict, out_dir: str, job: str, options: dict) -> dict:
    """Run one job into out_dir/.<job>.partial, renamed to out_dir/<job> when done.
    Returns its manifest row (status done or failed; never raises for the job's own errors)."""
    from . import scene
    from .metrics import shape_error
    from .pipeline import health_guard, export_state_ply, SceneRenderer
    from .sink import Mp4Sink, MultiSink, PngSequenceSink
    root = Path(out_dir)
    partial, final = root / f".{job}.partial", root / job
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    started = time.perf_counter()
    row = {"job": job, "values": values, "status": "failed", "outputs": [], "seconds": None, "error": None}
    try:
        built = scene.build(config, resolution=options.get("resolution"), frames=options.get("frames"))
        sim = built.sim
        guard = health_guard(built)
        frames = built.frames
        simulate_only = options.get("simulate_only", False)
        sinks = None
        if not simulate_only:
            renderer = SceneRenderer(built)
            sinks = MultiSink(*([Mp4Sink(str(partial / "video.mp4"), fps=built.fps)]
                                + ([PngSequenceSink(str(partial / "frames"))] if options.get("png") else [])))
            sinks.__enter__()
        try:
            for frame in range(frames):
                if frame > 0:
                    sim.step(1)
                    guard.check(frame)
                if simulate_only:
                    every = options.get("every", 1)
                    if frame % every == 0 or frame == frames - 1:
                        export_state_ply(sim, partial / f"step_{frame:06d}.ply")
                else:
                    sinks.write(renderer.render())
        finally:
            if sinks is not None:
                sinks.__exit__(*sys.exc_info())
        x = sim.positions()
        rest, ids = sim.model.host_rest_position, sim.model.host_object
        row.update(status="done", frames=frames, splats=int(sim.num_splats), pieces=int(sim.n_pieces),
                   substeps=int(sim.substeps), max_speed=round(guard.top_speed, 6),
                   shape_error=[round(shape_error(rest[ids == o], x[ids == o])["rms"], 6)
                                for o in range(sim.model.n_objects)],
                   resets=[list(r) for r in guard.resets])
    except Exception as exc:  # noqa: BLE001 - recorded as the job's one-line error
        text = str(exc).strip()
        row["error"] = f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}".rstrip(": ")
    row["seconds"] = round(time.perf_counter() - started, 3)
    if row["status"] == "done":
        shutil.rmtree(final, ignore_errors=True)
        os.replace(partial, final)
        row["outputs"] = sorted(str(p.relative_to(root)) for p in final.rglob("*") if p.is_file())
    else:
        shutil.rmtree(partial, ignore_errors=True)
    return row


def _worker_init(threads: int | None):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent ends the sweep cleanly
    if threads:
        os.environ["TAICHI_SPLAT_CPU_THREADS"] = str(threads)
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")


# --------------------------------------------------------------------------- the manifest
def read_manifest(out_dir: Path) -> dict[str, dict]:
    path = out_dir / MANIFEST
    rows = {}
    if path.exists():
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if line.strip():
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    raise InputError(f"{path}: line {n} is not JSON") from None
                rows[row["job"]] = row
    return rows


def write_manifest(out_dir: Path, rows: dict[str, dict], order: list[str]) -> None:
    """All rows, in job order, to a temporary name, then renamed: always a valid file."""
    path = out_dir / MANIFEST
    tmp = out_dir / f".{MANIFEST}.partial"
    ids = [j for j in order if j in rows] + [j for j in rows if j not in order]
    tmp.write_text("".join(json.dumps(rows[j], sort_keys=True) + "\n" for j in ids), encoding="utf-8")
    os.replace(tmp, path)


def summary(out_dir: Path) -> str:
    rows = read_manifest(out_dir)
    if not rows:
        raise InputError(f"{out_dir / MANIFEST}: no manifest (run a sweep into {out_dir} first)")
    keys = sorted({k for r in rows.values() for k in r["values"]})
    head = ["job", *keys, "status", "frames", "pieces", "max_speed", "shape_error", "seconds"]
    table = []
    for r in rows.values():
        err = r.get("shape_error")
        table.append([r["job"], *[json.dumps(r["values"].get(k)) for k in keys], r["status"],
                      str(r.get("frames", "")), str(r.get("pieces", "")),
                      f"{r['max_speed']:.3g}" if r.get("max_speed") is not None else "",
                      ",".join(f"{e:.2%}" for e in err) if err else "",
                      f"{r['seconds']:.1f}" if r.get("seconds") is not None else ""])
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(head)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(head, widths))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(t, widths)) for t in table]
    for r in rows.values():
        if r.get("error"):
            lines.append(f"{r['job']}: {r['error']}")
    counts = {s: sum(r["status"] == s for r in rows.values()) for s in ("done", "failed", "interrupted")}
    lines.append(", ".join(f"{n} {s}" for s, n in counts.items()))
    return "\n".join(lines)


# --------------------------------------------------------------------------- the sweep
class _Progress:
    """One line per finished job and a running count with an ETA, on stderr."""

    def __init__(self, total: int, quiet: bool):
        self.total, self.quiet, self.start = total, quiet, time.monotonic()
        self.done = self.failed = 0

    def update(self, row: dict) -> None:
        self.done += row["status"] == "done"
        self.failed += row["status"] == "failed"
        if self.quiet:
            return
        finished = self.done + self.failed
        rate = finished / max(time.monotonic() - self.start, 1e-9)
        eta = (self.total - finished) / rate if rate > 0 else float("inf")
        what = row["status"] + (f" ({row['error']})" if row.get("error") else "")
        print(f"jobs {finished}/{self.total} ({self.done} done, {self.failed} failed, ETA {eta:.0f} s): "
              f"{row['job']} {what} in {row['seconds']:.1f} s", file=sys.stderr, flush=True)


def sweep(scene_path, sets, out_dir, *, workers: int | None = None, simulate_only: bool = False,
          frames: int | None = None, resolution=None, every: int = 1, png: bool = False,
          ray_address: str | None = None, use_ray: bool = False, gpus_per_job: float = 0.0,
          cpus_per_job: float = 1.0, quiet: bool = False) -> dict:
    """Run the sweep; returns {"jobs", "ran", "skipped", "done", "failed"}. KeyboardInterrupt
    ends running jobs, records them as interrupted and re-raises."""
    out_dir = Path(out_dir)
    jobs = plan(Path(scene_path), sets)
    from .sink import check_output_dir
    check_output_dir(str(out_dir), "--out")  # writable, created: before any job
    rows = read_manifest(out_dir)
    order = [j.id for j in jobs]
    todo = [j for j in jobs if not (rows.get(j.id, {}).get("status") == "done" and (out_dir / j.id).is_dir())]
    for stale in out_dir.glob(".*.partial"):  # left by a sweep that was killed outright
        shutil.rmtree(stale, ignore_errors=True) if stale.is_dir() else stale.unlink()
    options = {"simulate_only": simulate_only, "frames": frames, "resolution": resolution, "every": every,
               "png": png}
    progress = _Progress(len(todo), quiet)
    if not quiet:
        print(f"sweep {scene_path}: {len(jobs)} jobs, {len(jobs) - len(todo)} already done, {len(todo)} to run",
              file=sys.stderr, flush=True)

    finished = set()

    def finish(row):
        rows[row["job"]] = row
        finished.add(row["job"])
        write_manifest(out_dir, rows, order)
        progress.update(row)

    runner = _run_ray if use_ray else _run_pool
    try:
        runner(todo, out_dir, options, finish, workers=workers, address=ray_address, gpus=gpus_per_job,
               cpus=cpus_per_job)
    except KeyboardInterrupt:
        for job in todo:  # ended or never started: the next run runs them
            if job.id not in finished:
                rows[job.id] = {"job": job.id, "values": job.values, "status": "interrupted", "outputs": [],
                                "seconds": None, "error": None}
        for stale in out_dir.glob(".*.partial"):
            shutil.rmtree(stale, ignore_errors=True) if stale.is_dir() else stale.unlink()
        write_manifest(out_dir, rows, order)
        raise
    return {"jobs": len(jobs), "ran": len(todo), "skipped": len(jobs) - len(todo),
            "done": sum(rows[j]["status"] == "done" for j in order if j in rows),
            "failed": sum(rows[j]["status"] == "failed" for j in order if j in rows),
            "manifest": str(out_dir / MANIFEST)}


def _run_pool(todo, out_dir, options, finish, *, workers=None, **_):
    if not todo:
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    workers = max(1, min(workers or cores, len(todo)))
    threads = max(1, cores // workers)  # the cores shared out: no oversubscription
    # Read by Taichi when a worker imports it (before its initializer runs): not the
    # offline cache's lock warnings of workers compiling at once.
    os.environ.setdefault("TI_LOG_LEVEL", "error")
    pool = futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                       initializer=_worker_init, initargs=(threads,))
    try:
        pending = {pool.submit(run_job, j.config, j.values, str(out_dir), j.id, options): j for j in todo}
        for done in futures.as_completed(pending):
            finish(done.result())
    except BaseException:
        for process in list(getattr(pool, "_processes", {}).values()):
            process.terminate()  # running jobs end now; their partial folders are removed by the caller
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _run_ray(todo, out_dir, options, finish, *, address=None, gpus=0.0, cpus=1.0, **_):
    try:
        import ray
    except ImportError:
        raise InputError('--ray needs Ray: pip install "taichi-splat[ray]" (or pip install ray)') from None
    if not todo:
        return
    if not ray.is_initialized():
        ray.init(address=address or os.environ.get("RAY_ADDRESS") or None, log_to_driver=False,
                 runtime_env={"env_vars": {"ENABLE_TAICHI_HEADER_PRINT": "0", "TI_LOG_LEVEL": "error",
                                           "TAICHI_SPLAT_CPU_THREADS": str(max(1, int(cpus)))}})
    task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=0)(run_job)
    pending = {task.remote(j.config, j.values, str(out_dir), j.id, options): j for j in todo}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                pending.pop(ref)
                finish(ray.get(ref))
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
