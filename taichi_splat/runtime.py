"""Taichi initialisation: the arch is a setting, and Taichi is initialised once."""
from __future__ import annotations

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


def default_arch() -> str:
    """The arch named by TAICHI_SPLAT_ARCH, else cpu."""
    return os.environ.get("TAICHI_SPLAT_ARCH", "cpu")


def init(arch: str | None = None, *, debug: bool = False) -> str:
    """Initialise Taichi on `arch` once; later calls with the same arch are no-ops.

    Asking for a different arch after initialisation is an error, because every
    field already allocated lives on the first one.
    """
    global _current_arch
    arch = (arch or default_arch()).lower()
    if arch not in ARCHES:
        raise InputError(f"arch: unknown value {arch!r}; allowed: {', '.join(ARCHES)}")
    if _current_arch is not None:
        if arch != _current_arch:
            raise InputError(
                f"arch: Taichi is already initialised on {_current_arch!r}; cannot switch to {arch!r} in one process"
            )
        return _current_arch
    ti.init(
        arch=ARCHES[arch],
        default_fp=ti.f32,
        random_seed=0,
        log_level=ti.WARN,
        debug=debug,
        offline_cache=True,
    )
    _current_arch = arch
    return arch


def ensure_init() -> str:
    """Initialise with the default arch if nobody has yet."""
    return _current_arch or init()


def current_arch() -> str | None:
    return _current_arch
