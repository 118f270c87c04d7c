"""field_io.load_fields: many fields written by one kernel hold exactly what from_numpy would write."""
import numpy as np
import pytest
import taichi as ti

from taichi_splat import runtime
from taichi_splat.field_io import load_fields, read_fields


def _element(field):
    if isinstance(field, ti.MatrixField):
        return (field.n, field.m) if field.ndim == 2 else (field.n,)
    return ()


def test_every_kind_of_field_gets_the_values_from_numpy_would_give():
    runtime.ensure_init()
    real = ti.f64 if runtime.on_cpu() else ti.f32
    fields = [ti.field(ti.i32, 7), ti.field(ti.f32, 5), ti.Vector.field(3, ti.f32, 9), ti.Matrix.field(3, 3, ti.f32, 4),
              ti.Matrix.field(9, 9, ti.f32, 3), ti.field(ti.i32, ()), ti.field(ti.i32, (6, 4)),
              ti.Vector.field(4, ti.f32, 2), ti.field(real, 5), ti.Vector.field(3, real, 6)]
    rng = np.random.default_rng(1)
    arrays = [rng.normal(size=tuple(f.shape) + _element(f)) * 1000.0 for f in fields]
    load_fields(list(zip(fields, arrays)))
    for f, a in zip(fields, arrays):
        got = f.to_numpy()
        # numpy's conversion to the field's dtype: from_numpy's (float64 -> float32 rounds to nearest, to int truncates)
        assert got.dtype == a.astype(got.dtype).dtype and np.array_equal(got, a.astype(got.dtype)), f.shape
    # again with other values: the same kernel, new data
    arrays = [a * -0.5 for a in arrays]
    load_fields(list(zip(fields, arrays)))
    assert all(np.array_equal(f.to_numpy(), a.astype(f.to_numpy().dtype)) for f, a in zip(fields, arrays))


def test_a_field_twice_or_of_another_dtype_is_refused():
    runtime.ensure_init()
    f = ti.field(ti.f32, 3)
    with pytest.raises(ValueError, match="twice"):
        load_fields([(f, np.zeros(3)), (f, np.ones(3))])
    with pytest.raises(TypeError, match="not supported"):
        load_fields([(ti.field(ti.u8, 3), np.zeros(3))])
    with pytest.raises(ValueError, match=r"shape \(4,\) for a field of shape \(3,\)"):
        load_fields([(f, np.zeros(4))])


def test_read_fields_gives_what_to_numpy_gives():
    runtime.ensure_init()
    real = ti.f64 if runtime.on_cpu() else ti.f32
    fields = [ti.field(ti.i32, 7), ti.Vector.field(3, ti.f32, 9), ti.Matrix.field(3, 9, ti.f32, 4), ti.field(ti.f32, ()),
              ti.Vector.field(3, ti.f32, (5, 2)), ti.field(real, 6)]
    rng = np.random.default_rng(2)
    load_fields([(f, rng.normal(size=tuple(f.shape) + _element(f)) * 100.0) for f in fields])
    for f, a in zip(fields, read_fields(fields)):
        want = f.to_numpy()
        assert a.dtype == want.dtype and a.shape == want.shape and np.array_equal(a, want), f.shape
