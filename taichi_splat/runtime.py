"""Taichi initialisation: the arch is a setting, and Taichi is initialised once."""
from __future__ import annotations

import contextlib
import io
import os

import taichi as ti

from .errors import InputError

ARCHES = {
    "cpu": ti.cpu,
    "cuda": ti.cuda,
    "vulkan": ti.vulkan,
    "gpu": ti.gpu,
}

_current_arch: str | None = None
_requested_arch: str | None = None   # what was asked for (a GPU arch may fall back to the CPU)


def default_arch() -> str:
    """The arch named by TAICHI_SPLAT_ARCH, else cpu."""
    return os.environ.get("TAICHI_SPLAT_ARCH", "cpu")


# Taichi's CPU thread pool wakes its workers for every parallel loop and the caller
# sleeps meanwhile. With one worker per core a loop seems often to start on one core
# (Linux waking both workers where the caller runs, is our reading): on this project's
# 2-core VM the 20k-splat substep's median took 1.2x as long as with twice as many
# workers (2026-12-14, README "CPU threads"). Twice the cores, unless told otherwise.
CPU_THREADS_PER_CORE = 2


def cpu_threads() -> int:
    """Worker threads of Taichi's CPU backend: TAICHI_SPLAT_CPU_THREADS, else
    CPU_THREADS_PER_CORE per core this process may use."""
    value = os.environ.get("TAICHI_SPLAT_CPU_THREADS")
    if value is not None:
        try:
            threads = int(value)
        except ValueError:
            threads = 0
        if threads < 1:
            raise InputError(f"TAICHI_SPLAT_CPU_THREADS: expected a whole number >= 1, got {value!r}")
        return threads
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return CPU_THREADS_PER_CORE * cores


# Taichi 1.7 turns every kernel into IR again in each process (its offline cache
# stores the compiled code, keyed by that IR), and for every AST node it formats a
# source excerpt (file, line, the code wrapped to 80 columns with a ^^^ marker) that
# the IR keeps as debug info and compile errors show. Formatting them was about a
# quarter of the CPU time of building and stepping a small scene (8.2 s -> 6.2 s of
# user time, 2026-12-18): the same (function, node position, source lines) gets the
# same excerpt every time a kernel is instantiated again, so it is made once and kept.
# The text is the one Taichi makes (the key holds everything it reads), so the IR,
# the offline cache's keys and the error messages are unchanged.
def _remember_source_excerpts() -> None:
    try:
        from taichi.lang.ast.ast_transformer_utils import ASTTransformerContext
    except ImportError:  # another Taichi layout: leave it as it is
        return
    make = ASTTransformerContext.get_pos_info
    if getattr(make, "_taichi_splat_memo", False):
        return
    memo: dict = {}

    def get_pos_info(self, node):
        try:
            key = (self.file, self.lineno_offset, self.func.func.__name__, self.indent, type(node),
                   node.lineno, node.end_lineno, node.col_offset, node.end_col_offset,
                   getattr(node.body[0], "lineno", None) if isinstance(getattr(node, "body", None), list) and node.body
                   else None,
                   tuple(self.src[node.lineno - 1:node.end_lineno]))
        except Exception:  # anything unexpected: Taichi's own way
            return make(self, node)
        text = memo.get(key)
        if text is None:
            text = memo[key] = make(self, node)
        return text

    get_pos_info._taichi_splat_memo = True
    get_pos_info.__wrapped__ = make
    ASTTransformerContext.get_pos_info = get_pos_info


# Taichi also reads each kernel's and function's source again (inspect: the module
# search, the file's tokens) every time it is made again: kept per function and
# file version (size and modification time, the test by which Python's line cache
# reads a file again), the lines are those inspect gives.
def _remember_sources() -> None:
    try:
        from taichi.lang import kernel_impl
    except ImportError:
        return
    read_file, read_lines = kernel_impl.getsourcefile, kernel_impl.getsourcelines
    if getattr(read_lines, "_taichi_splat_memo", False):
        return
    memo: dict = {}

    def version(obj, which):
        code = getattr(obj, "__code__", None)
        if code is None:
            return None
        try:
            st = os.stat(code.co_filename)
        except (OSError, TypeError, ValueError):
            return None
        return which, code, st.st_size, st.st_mtime_ns

    def getsourcefile(obj):
        key = version(obj, "file")
        if key is None:
            return read_file(obj)
        if key not in memo:
            memo[key] = read_file(obj)
        return memo[key]

    def getsourcelines(obj):
        key = version(obj, "lines")
        if key is None:
            return read_lines(obj)
        if key not in memo:
            lines, start = read_lines(obj)
            memo[key] = (tuple(lines), start)
        lines, start = memo[key]
        return list(lines), start

    getsourcelines._taichi_splat_memo = True
    getsourcefile.__wrapped__, getsourcelines.__wrapped__ = read_file, read_lines
    kernel_impl.getsourcefile, kernel_impl.getsourcelines = getsourcefile, getsourcelines


_remember_source_excerpts()
_remember_sources()


def init(arch: str | None = None, *, debug: bool = False) -> str:
    """Initialise Taichi on `arch` once; later calls with the same arch are no-ops.

    Asking for a different arch after initialisation is an error, because every
    field already allocated lives on the first one.
    """
    global _current_arch, _requested_arch
    arch = (arch or default_arch()).lower()
    if arch not in ARCHES:
        raise InputError(f"arch: unknown value {arch!r}; allowed: {', '.join(ARCHES)}")
    if _current_arch is not None:
        if arch not in (_current_arch, _requested_arch):
            raise InputError(
                f"arch: Taichi is already initialised on {_current_arch!r}; cannot switch to {arch!r} in one process"
            )
        return _current_arch
    # Taichi's switch for its version banner also silences its "Starting on arch" line.
    quiet = os.environ.get("ENABLE_TAICHI_HEADER_PRINT", "True").lower() in ("false", "0", "f")
    with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
        ti.init(
            arch=ARCHES[arch],
            default_fp=ti.f32,
            random_seed=0,
            cpu_max_num_threads=cpu_threads(),
            log_level=ti.WARN if debug else ti.ERROR,   # its fallback warnings: one line of ours below
            debug=debug,
            offline_cache=True,
            # Taichi's own IR optimisation passes: off compiles each simulation's kernels
            # about 3x faster (2 s instead of 7 s here) at the same measured step and render
            # speed (LLVM and SPIR-V tools optimise anyway). TAICHI_SPLAT_ADVANCED_OPT=1 turns them on.
            advanced_optimization=os.environ.get("TAICHI_SPLAT_ADVANCED_OPT", "0") == "1",
        )
    ti.set_logging_level(ti.WARN)
    _current_arch, _requested_arch = _running_arch(arch), arch
    return _current_arch


def _running_arch(requested: str) -> str:
    """The arch Taichi actually runs on: it falls back to the CPU when the requested
    GPU backend is not available; say so in one line (stderr) and use that name."""
    import sys
    running = ti.lang.impl.current_cfg().arch
    name = {ti.x64: "cpu", ti.arm64: "cpu", ti.cuda: "cuda", ti.vulkan: "vulkan"}.get(running, str(running))
    if requested != "gpu" and name != requested:
        print(f"arch: {requested} is not available here; running on {name}", file=sys.stderr)
    return name


def ensure_init() -> str:
    """Initialise with the default arch if nobody has yet."""
    return _current_arch or init()


def current_arch() -> str | None:
    return _current_arch


# Every group of fields made between two kernel launches is one SNode tree, and
# Taichi's LLVM (CPU, CUDA) backends hold at most 512 of them in a process, never
# freed: a long-lived process that builds many simulations (a notebook, a test
# suite) runs out after about 80 of them. restart() frees them all.
SNODE_TREE_LIMIT = 512
_restart_hooks: list = []


def on_restart(hook):
    """Register a function that drops module-level caches of Taichi objects
    before a restart (usable as a decorator)."""
    _restart_hooks.append(hook)
    return hook


def snode_trees() -> int:
    """SNode trees (field groups) this process holds; 0 before initialisation."""
    return int(ti.lang.impl.get_runtime().prog.get_snode_tree_size()) if _current_arch is not None else 0


def restart() -> str | None:
    """Free every Taichi field and compiled kernel and start Taichi again on the
    same arch. Every simulation, renderer and field made before is unusable."""
    global _current_arch, _requested_arch
    arch = _requested_arch
    if arch is None:
        return None
    for hook in _restart_hooks:
        hook()
    ti.reset()
    _current_arch = _requested_arch = None
    return init(arch)


# Taichi 1.7's CPU runtime hands a range-for to its threads in blocks of 512
# iterations (neither ti.loop_config(block_dim=...) nor cpu_block_dim_adaptive=False
# changes that; measured), so a loop over a few hundred clusters runs on one core.
# Such loops run over `count * spread` iterations and skip all but every spread-th.
CPU_BLOCK_ITERATIONS = 512
CPU_BLOCKS_WANTED = 8


def on_cpu() -> bool:
    """Taichi runs on the CPU (also after a GPU request fell back to it)."""
    return ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)


def parallel_spread(count: int) -> int:
    """Stretch factor that gives a short CPU range-for of `count` iterations enough
    blocks to keep every core busy; 1 on a GPU and for long loops."""
    if not on_cpu() or count <= 0:
        return 1
    return max(1, -(-CPU_BLOCK_ITERATIONS * CPU_BLOCKS_WANTED // count))
