"""The `taichi-splat` command line. Exit codes: 0 success, 2 bad input, 1 other failure.

stdout carries only a command's result (a JSON summary, a list); everything else
(Taichi's start-up lines, progress, warnings as `warning: ...` lines, errors)
goes to stderr.
"""
import argparse
import contextlib
import json
import os
import sys
import time
import warnings
from pathlib import Path

from . import __version__
from .errors import InputError

DEFAULT_SCENE = "elastic_drop"


def _resolution(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution {text!r}: expected WxH, e.g. 640x480") from None
    if not (16 <= w <= 8192 and 16 <= h <= 8192):
        raise argparse.ArgumentTypeError(f"--resolution {text!r}: width and height must be in [16, 8192]")
    return w, h


def _int_at_least(minimum: int):
    """An argparse type: an integer >= minimum, with a one-line error otherwise."""
    def parse(text: str):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{value} must be >= {minimum}")
        return value
    return parse


_positive_int, _nonnegative_int = _int_at_least(1), _int_at_least(0)


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # bad usage is bad input: exit 2 with one line
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="taichi-splat", description="Elastic-plastic simulation and rendering on surface splats.")
    p.add_argument("--debug", action="store_true",
                   help="show tracebacks, where warnings come from, and ffmpeg's own messages")
    p.add_argument("--version", action="version", version=f"taichi-splat {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)

    r = sub.add_parser("render", help="simulate a scene and render it to MP4 / PNG frames, headless")
    r.add_argument("scene", nargs="?", default=None, help=f"scene file or shipped scene name (default: {DEFAULT_SCENE})")
    r.add_argument("-o", "--output", help="MP4 path (default: the scene's render.output)")
    r.add_argument("--frames-dir", help="also write PNG frames into this directory")
    r.add_argument("--no-mp4", action="store_true", help="PNG frames only")
    r.add_argument("--resolution", type=_resolution, help="WxH, e.g. 640x480")
    r.add_argument("--frames", type=_positive_int, help="number of frames (default: duration x fps)")
    r.add_argument("--arch", choices=["cpu", "cuda", "vulkan", "gpu"], help="Taichi arch (default: the scene's)")
    r.add_argument("--draw", choices=["splats", "mesh"], default="splats",
                   help="draw the splats (default) or the skinned source meshes (docs/meshes.md)")
    r.add_argument("--quiet", action="store_true", help="no progress display")

    v = sub.add_parser("view", help="interactive GGUI viewer (needs Vulkan)")
    v.add_argument("scene", nargs="?", default=None, help="scene file or shipped scene name")
    v.add_argument("--resolution", type=_resolution, help="WxH")
    v.add_argument("--arch", choices=["cpu", "cuda", "vulkan", "gpu"])
    v.add_argument("--frames", type=_positive_int, help="stop after N frames")

    s = sub.add_parser("simulate", help="simulate without rendering; export splats as PLY")
    s.add_argument("scene", help="scene file or shipped scene name")
    s.add_argument("--steps", type=_nonnegative_int, required=True, help="frames to simulate")
    s.add_argument("--export", help="directory for step_NNNNNN.ply files")
    s.add_argument("--export-mesh", metavar="OUT",
                   help="the deformed source meshes: OUT.usd/.usda/.usdc, one USD stage (needs usd-core: "
                        "pip install \"taichi-splat[usd]\"), or a folder for step_NNNNNN.obj files")
    s.add_argument("--skinning", choices=["splats", "linear", "rotation"], default="splats",
                   help="how mesh vertices follow (docs/meshes.md; default splats)")
    s.add_argument("--every", type=_positive_int, default=1, help="export every k-th step (default 1)")
    s.add_argument("--format", choices=["splats", "3dgs", "2dgs"], default="splats",
                   help="export layout: the project's splat PLY (default), or standard 3DGS / 2DGS Gaussians "
                        "(deformed covariances, turned SH) that Gaussian-splat viewers open")
    s.add_argument("--arch", choices=["cpu", "cuda", "vulkan", "gpu"])
    s.add_argument("--quiet", action="store_true")

    sp = sub.add_parser("splat", help="sample splats on a mesh or built-in shape, or import a Gaussian-splat "
                        "capture, and write a PLY")
    sp.add_argument("mesh", help="mesh file or shape (sphere, box, torus, capsule, blob), or a Gaussian-splat PLY "
                    "(3DGS, 2DGS, SuperSplat compressed)")
    sp.add_argument("--format", choices=["splats", "3dgs", "2dgs"], default="splats",
                    help="output layout: the project's splat PLY (default), or standard 3DGS / 2DGS Gaussians")
    sp.add_argument("--sh-degree", type=int, choices=[0, 1, 2, 3], default=0,
                    help="SH degree of a mesh's Gaussians (--format 3dgs/2dgs; higher degrees are zero)")
    sp.add_argument("--color", type=float, nargs=3, metavar=("R", "G", "B"),
                    help="a mesh's splat colour (default 0.8 grey)")
    sp.add_argument("--bake-shading", action="store_true",
                    help="--format 3dgs/2dgs of a mesh: paint a fixed light's shading into the colours, as a photo "
                         "capture holds its lighting")
    sp.add_argument("--min-opacity", type=float, default=1.0 / 255.0, help="capture: drop Gaussians below this opacity")
    sp.add_argument("--up", choices=["+y", "-y", "+z", "-z", "+x", "-x"], default="+y",
                    help="capture: the file's up axis (COLMAP-based captures: -y)")
    sp.add_argument("--largest-component", action="store_true", help="capture: keep only the largest connected part")
    g = sp.add_mutually_exclusive_group()
    g.add_argument("--spacing", type=float, help="target spacing d")
    g.add_argument("--count", type=int, help="target splat count (default 5000)")
    sp.add_argument("--coverage", type=float, default=0.999, help="target covered fraction (default 0.999)")
    sp.add_argument("--size", type=float, default=1.0, help="size of a built-in shape")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--clusters", type=int, help="also cluster into K clusters (cluster ids in the PLY)")
    sp.add_argument("-o", "--output", help="output PLY (default: renders/<name>.ply)")

    b = sub.add_parser("bench", help="benchmarks: splats vs points, Taichi vs NumPy")
    b.add_argument("what", nargs="?", default="all",
                   choices=["all", "geometry", "solver", "render", "compare", "scaling"], help="which benchmark")
    b.add_argument("--out", default="renders/bench", help="output folder")
    b.add_argument("--quick", action="store_true",
                   help="a smoke run in under a minute: small sizes, one mode, scaling skipped in 'all'")

    w = sub.add_parser("sweep", help="run a scene over a product of parameter values (a pool of processes, or Ray)")
    w.add_argument("scene", nargs="?", default=None, help="scene file or shipped scene name")
    w.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUES",
                   help="a scene key path and its values: a,b,c or a:b (integers) or a:b:n (n values); repeatable")
    w.add_argument("--out", help="output folder (one folder per job and manifest.jsonl)")
    w.add_argument("--summary", metavar="DIR", help="instead: print the manifest in DIR as a table")
    w.add_argument("--simulate-only", action="store_true", help="no rendering: PLY frames of the splats per job")
    w.add_argument("--every", type=_positive_int, default=1, help="with --simulate-only: every k-th frame")
    w.add_argument("--png", action="store_true", help="also PNG frames beside each job's MP4")
    w.add_argument("--frames", type=_positive_int, help="frames per job (default: the scene's)")
    w.add_argument("--resolution", type=_resolution, help="WxH")
    w.add_argument("--workers", type=_positive_int, help="worker processes (default: one per core)")
    w.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run the jobs as Ray tasks (the cluster at ADDRESS or RAY_ADDRESS, else a local one)")
    w.add_argument("--gpus-per-job", type=float, default=0.0, help="with --ray: GPUs each task asks for")
    w.add_argument("--cpus-per-job", type=float, default=1.0, help="with --ray: CPUs each task asks for")
    w.add_argument("--quiet", action="store_true")

    sc = sub.add_parser("scenes", help="list the shipped scenes")
    sc.add_argument("--reference", action="store_true", help="print the scene file reference (Markdown: docs/scene-format.md)")
    return p


class _ResultStream:
    """While a command runs, stdout (file descriptor 1, which Python's sys.stdout,
    Taichi's C++ logger and child processes write to) points at stderr; `result`
    is the real stdout, where the command writes its result. Where stdout has no
    descriptor (a test's capture), sys.stdout is swapped for sys.stderr instead."""

    def __enter__(self):
        sys.stdout.flush()
        self._saved_stdout = sys.stdout
        self._fd = self._saved_fd = None
        self.result = sys.stdout
        try:
            out_fd, err_fd = sys.stdout.fileno(), sys.stderr.fileno()
        except (AttributeError, OSError, ValueError):  # e.g. replaced by a test's capture
            out_fd = err_fd = None
        if out_fd is not None and out_fd != err_fd:
            self._fd, self._saved_fd = out_fd, os.dup(out_fd)
            os.dup2(err_fd, out_fd)
            self.result = open(self._saved_fd, "w", encoding=getattr(sys.stdout, "encoding", None) or "utf-8",
                               closefd=False)
        else:  # no descriptors to move: move Python's stream only
            sys.stdout = sys.stderr
        return self

    def __exit__(self, *exc):
        sys.stdout.flush()
        sys.stderr.flush()
        self.result.flush()
        sys.stdout = self._saved_stdout
        if self._saved_fd is not None:
            self.result.close()
            os.dup2(self._saved_fd, self._fd)
            os.close(self._saved_fd)
        return False


@contextlib.contextmanager
def _warnings_as_messages(debug: bool):
    """Python warnings (ours and the libraries') as one `warning: ...` line each on
    stderr; with --debug also their category and origin."""
    def show(message, category, filename, lineno, file=None, line=None):
        where = f" [{category.__name__} at {filename}:{lineno}]" if debug else ""
        print(f"warning: {message}{where}", file=sys.stderr, flush=True)

    with warnings.catch_warnings():
        warnings.showwarning = show
        yield


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # `taichi-splat` alone: the help
        parser.print_help()
        return 0
    if not args.debug:  # Taichi's start-up lines (version banner, arch) only with --debug
        os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
    try:
        with _ResultStream() as streams, _warnings_as_messages(args.debug):
            args.result = streams.result
            return int(COMMANDS[args.command](args) or 0)
    except InputError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: frames written so far are kept; no partial MP4 is left", file=sys.stderr)
        return 130
    except OSError as exc:  # a file or device failed: name it and say why, in one line
        if args.debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: {where}{exc.strerror or _first_line(exc)} (run with --debug for a traceback)",
              file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - the user sees one line unless --debug
        if args.debug:
            raise
        print(f"error: {type(exc).__name__}: {_first_line(exc)} (run with --debug for a traceback)", file=sys.stderr)
        return 1


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _load(args, frames=None):
    from . import scene
    return scene.build(_config(args), arch=getattr(args, "arch", None), resolution=getattr(args, "resolution", None),
                       frames=frames)


def _config(args) -> dict:
    """The validated scene (cheap: nothing is sampled or compiled yet)."""
    from . import scene
    return scene.load_scene_dict(scene.find_scene(args.scene or DEFAULT_SCENE))


def cmd_render(args):
    from . import scene
    from .pipeline import render_scene
    from .sink import check_output_dir, check_output_file
    t0 = time.perf_counter()
    if args.no_mp4 and not args.frames_dir:
        raise InputError("--no-mp4 needs --frames-dir")
    config = _config(args)
    output = None
    if not args.no_mp4:  # every output is checked before any work
        output = args.output or scene.output_path(config)
        what = "-o" if args.output else f"{config['source']}: render.output"
        if not output.lower().endswith(".mp4"):
            raise InputError(f"{what} {output}: must be an .mp4 path (use --frames-dir for PNG frames)")
        check_output_file(output, what)
    if args.frames_dir:
        check_output_dir(args.frames_dir, "--frames-dir")
    built = scene.build(config, arch=args.arch, resolution=args.resolution, frames=args.frames)
    print(f"scene {built.config['source']}: {built.sim.num_splats} splats, {built.sim.model.k} clusters, "
          f"{built.frames} frames at {built.resolution[0]}x{built.resolution[1]}", file=sys.stderr)
    result = render_scene(built, output=output, frames_dir=args.frames_dir, quiet=args.quiet,
                          write_mp4=not args.no_mp4, verbose=args.debug, draw=args.draw)
    result["seconds"] = round(time.perf_counter() - t0, 2)
    print(json.dumps(result), file=args.result)


def cmd_view(args):
    import os

    from .pipeline import SceneRenderer
    from .viewer import Viewer, ViewerUnavailable, require_vulkan
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and sys.platform.startswith("linux"):
        print("error: the viewer needs a display (no DISPLAY or WAYLAND_DISPLAY is set); render headless with "
              f"`taichi-splat render {args.scene or DEFAULT_SCENE}` instead", file=sys.stderr)
        return 1
    try:
        require_vulkan(args.arch)
    except ViewerUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    built = _load(args)
    renderer = SceneRenderer(built)
    Viewer(built.sim, renderer.splats, built.camera, show_window=True,
           draw_tools=renderer.draw_tools).run(max_frames=args.frames)


def cmd_simulate(args):
    from . import scene
    from .pipeline import simulate_export
    from .sink import check_output_dir
    from .sink import check_output_file
    config = _config(args)
    if args.export:
        check_output_dir(args.export, "--export")
    if args.export_mesh:
        from .mesh_export import is_usd_path, mesh_writer_problem, require_usd
        if is_usd_path(args.export_mesh):
            require_usd("--export-mesh")
            check_output_file(args.export_mesh, "--export-mesh")
        else:
            problem = mesh_writer_problem(args.export_mesh)
            if problem:
                raise InputError(problem)
            check_output_dir(args.export_mesh, "--export-mesh")
    built = scene.build(config, arch=args.arch)
    result = simulate_export(built, args.steps, args.export, args.every, quiet=args.quiet, fmt=args.format,
                             mesh_out=args.export_mesh, skinning=args.skinning)
    result["mesh_files"] = len(result["mesh_files"])
    print(json.dumps({k: v for k, v in result.items() if k != "files"}), file=args.result)


def cmd_splat(args):
    import numpy as np

    from . import geometry
    from .sink import check_output_file
    from . import captures
    t0 = time.perf_counter()
    out = check_output_file(args.output or f"renders/{Path(args.mesh).stem}.ply", "-o" if args.output else "output")
    if Path(args.mesh).suffix.lower() == ".ply" and captures.is_gaussian_ply(args.mesh):
        return _splat_capture(args, out, t0)
    mesh, label = geometry.load_mesh(args.mesh, size=args.size, seed=args.seed)
    count = args.count if args.count is not None or args.spacing is not None else 5000
    splats = geometry.sample_splats(mesh, spacing=args.spacing, count=count, coverage=args.coverage,
                                    seed=args.seed, label=label)
    info = {"source": label, "splats": len(splats), "coverage": round(splats.coverage, 6),
            "mean_radius": float(np.mean(splats.radii)), "spacing": splats.spacing,
            "memory_bytes": splats.nbytes, **geometry.describe_mesh(mesh)}
    if args.clusters:
        from .clustering import cluster_splats
        cl = cluster_splats(splats.positions, args.clusters, seed=args.seed, components=splats.components)
        splats.cluster_ids = cl.assignment
        info["clusters"] = cl.summary()
    if args.format == "splats":
        geometry.write_splats_ply(out, splats)
    else:
        if args.color:
            splats.colors = np.tile(np.clip(args.color, 0.0, 1.0), (len(splats), 1))
        captures.write_capture(out, captures.mesh_gaussians(splats, args.sh_degree, two_d=args.format == "2dgs",
                                                            bake=args.bake_shading))
    info["format"] = args.format
    info["output"] = str(out)
    info["file_bytes"] = out.stat().st_size
    info["seconds"] = round(time.perf_counter() - t0, 2)
    print(f"{info['splats']} splats, coverage {info['coverage']:.4%} (target {args.coverage:.4%}), "
          f"mean radius {info['mean_radius']:.4g} -> {out} ({info['file_bytes']} bytes; "
          f"{info['memory_bytes']} bytes of splat arrays in memory)", file=sys.stderr)
    print(json.dumps(info), file=args.result)


def _splat_capture(args, out, t0):
    """`taichi-splat splat CAPTURE.ply`: import a capture as disks and write them
    (the project's splat PLY) or its Gaussians (3DGS / 2DGS)."""
    from . import captures, geometry
    splats, rest, report = captures.load_capture_splats(args.mesh, captures.ImportOptions(
        min_opacity=args.min_opacity, up=args.up, largest_component=args.largest_component))
    print(report.line(), file=sys.stderr)
    if args.format == "splats":
        geometry.write_splats_ply(out, splats)
    else:
        if args.format == "2dgs" and not rest.two_d or args.format == "3dgs" and rest.two_d:
            rest = captures.with_layout(rest, two_d=args.format == "2dgs")
        r = splats.radii[:, None]
        gauss = captures.gaussians_from_frames(splats.positions, splats.tangent_u * r, splats.tangent_v * r,
                                               splats.normals, splats.tangent_u, splats.tangent_v, splats.normals,
                                               splats.radii, rest)
        captures.write_capture(out, gauss)
    info = {"source": args.mesh, **report.summary(), "splats": len(splats), "format": args.format,
            "output": str(out), "file_bytes": out.stat().st_size, "seconds": round(time.perf_counter() - t0, 2)}
    print(json.dumps(info), file=args.result)


def cmd_bench(args):
    from .bench import compare as bench
    from .sink import check_output_dir
    check_output_dir(args.out, "--out")
    return bench.main(["--out", args.out, "--what", args.what] + (["--quick"] if args.quick else []))


def cmd_scenes(args):
    from . import scene
    if args.reference:
        from .scene_docs import reference_document
        print(reference_document(), end="", file=args.result)
        return
    for path in scene.shipped_scenes():
        cfg = scene.load_scene_dict(path)
        print(f"{path.stem:22s} {cfg['scene']['description']}", file=args.result)


def cmd_sweep(args):
    from . import scene, sweep
    if args.summary:
        print(sweep.summary(Path(args.summary)), file=args.result)
        return 0
    if not args.scene or not args.out:
        raise InputError("sweep: give a SCENE and --out DIR (or --summary DIR)")
    if not args.sets:
        raise InputError("sweep: give at least one --set KEY=VALUES")
    if args.ray is not None:  # checked before any job: say how to install it
        try:
            import ray  # noqa: F401
        except ImportError:
            raise InputError('--ray needs Ray: pip install "taichi-splat[ray]" (or pip install ray)') from None
    sets = [sweep.parse_set(text) for text in args.sets]
    try:
        result = sweep.sweep(scene.find_scene(args.scene), sets, args.out, workers=args.workers,
                             simulate_only=args.simulate_only, frames=args.frames, resolution=args.resolution,
                             every=args.every, png=args.png, use_ray=args.ray is not None,
                             ray_address=args.ray or None, gpus_per_job=args.gpus_per_job,
                             cpus_per_job=args.cpus_per_job, quiet=args.quiet)
    except KeyboardInterrupt:
        print(f"interrupted: running jobs ended, their partial outputs removed; {args.out}/manifest.jsonl is "
              "valid and the same command runs the rest", file=sys.stderr)
        return 130
    print(json.dumps(result), file=args.result)
    return 0 if result["failed"] == 0 else 1


COMMANDS = {"render": cmd_render, "view": cmd_view, "simulate": cmd_simulate, "splat": cmd_splat,
            "bench": cmd_bench, "scenes": cmd_scenes, "sweep": cmd_sweep}

if __name__ == "__main__":
    sys.exit(main())
