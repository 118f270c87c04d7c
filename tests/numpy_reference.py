"""NumPy float64 reference of one shape-matching substep (test-only entry point).

The implementation lives in taichi_splat/bench/numpy_reference.py so that the solver
benchmark can time it in the same process; see that module.
"""
from taichi_splat.bench.numpy_reference import Memberships, plastic_flow, polar_rotation, quadratic_terms, step  # noqa: F401
