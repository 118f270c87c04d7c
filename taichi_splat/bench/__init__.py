"""Benchmarks, apart from the runtime stages: `compare` (splats vs points at equal
visual quality, and the runner behind `taichi-splat bench`), `solver`, `render`,
`geometry`, `sampling` (outline fidelity of the sampled splats), `solid`, `fidelity`
(render fidelity against an independent ray-cast reference, issue #12), `gallery`
(the README's scene pictures), `peer` (the same shape-matching block in pypbd and
taichi_splat, issue #13; pypbd optional), `moments` (the disk-moment variants on
every shipped scene), and `numpy_reference` (the NumPy float64 reference step the
solver benchmark times and the tests check against).

    python -m taichi_splat.bench [--what all|geometry|solver|render|compare|scaling] [--quick]
    python -m taichi_splat.bench.solver | .render | .geometry | .sampling | .solid | .fidelity | .gallery | .peer | .moments
"""


def main(argv=None) -> int:
    """`python -m taichi_splat.bench` / `taichi-splat bench` (see compare.main)."""
    from .compare import main as compare_main
    return compare_main(argv)
