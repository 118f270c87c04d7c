"""taichi_splat: elastic-plastic simulation and rendering on surface splats, in Taichi."""

from .errors import InputError
from .runtime import init

__version__ = "0.1.0"
__all__ = ["InputError", "init", "__version__"]
