"""taichi_splat: elastic-plastic simulation and rendering on surface splats, in Taichi.

Importing the package does not import Taichi (so the command line can route
Taichi's start-up lines to stderr); ``taichi_splat.init`` does.
"""

from .errors import InputError

__version__ = "0.1.0"
__all__ = ["InputError", "init", "__version__"]


def __getattr__(name):
    if name == "init":
        from .runtime import init
        return init
    raise AttributeError(f"module 'taichi_splat' has no attribute {name!r}")
