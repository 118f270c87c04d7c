"""Host arrays into many Taichi fields at once, and back: one kernel with one loop.

Taichi compiles a kernel of its own for every field's `from_numpy`, and every
loop of a kernel is a task of its own to compile: on the 2-core VM a kernel
costs about 0.1 s to compile, each further loop in it 0.035 s, each further field
written in the same loop 0.006 s (2026-12-24, 60 vec3 fields: 60 loops 2.1 s,
one loop 0.45 s). Setting up a simulation writes about a hundred fields, so they
are written here in groups: `load_fields` packs the arrays into one buffer per
dtype and a single loop unpacks them into their fields. The kernel is compiled
once per group of fields (the fields are template arguments, the layout too)."""
import warnings

import numpy as np
import taichi as ti

_BUFFERS = {ti.i32: 0, ti.f32: 1, ti.f64: 2}
_NUMPY = {0: np.int32, 1: np.float32, 2: np.float64}


def _element_shape(field) -> tuple[int, ...]:
    if isinstance(field, ti.MatrixField):
        return (field.n, field.m) if field.ndim == 2 else (field.n,)
    return ()


def load_fields(pairs) -> None:
    """Write every (field, array) pair: the array has the field's shape and element
    shape, and any dtype, converted by numpy to the field's as from_numpy converts it.
    Fields of one or two dimensions, or none (shape ()), of i32, f32 or f64."""
    buffers = {0: [], 1: [], 2: []}
    sizes = {0: 0, 1: 0, 2: 0}
    fields, layout, rows = [], [], 1
    for field, array in pairs:
        if any(field is f for f in fields):
            raise ValueError("load_fields: a field appears twice")
        dtype = field.dtype
        if dtype not in _BUFFERS:
            raise TypeError(f"load_fields: fields of {dtype} are not supported")
        b = _BUFFERS[dtype]
        shape, element = tuple(field.shape), _element_shape(field)
        a = np.asarray(array)
        if a.shape != shape + element:
            raise ValueError(f"load_fields: an array of shape {a.shape} for a field of shape {shape} "
                             f"(elements {element})")
        a = np.ascontiguousarray(a.astype(_NUMPY[b], copy=False))
        count = int(np.prod(element, dtype=np.int64)) if element else 1
        inner = shape[1] if len(shape) == 2 else 1
        n = shape[0] if shape else 1
        layout.append((b, sizes[b], n, inner, count, element, len(shape)))
        buffers[b].append(a.reshape(-1))
        sizes[b] += a.size
        fields.append(field)
        rows = max(rows, n)
    packed = [np.concatenate(buffers[b]) if buffers[b] else np.zeros(1, _NUMPY[b]) for b in (0, 1)]
    # An f64 buffer only where an f64 field is written (Vulkan has none of either).
    reals = np.concatenate(buffers[2]) if buffers[2] else np.zeros(1, np.float32)
    with warnings.catch_warnings():  # a group unrolls a branch per field, more than Taichi's warning limit of 32
        warnings.filterwarnings("ignore", message=r"\s*You are unrolling", category=SyntaxWarning)
        _load(tuple(fields), tuple(layout), rows, packed[0], packed[1], reals)


@ti.func
def _element(buf: ti.template(), at, element: ti.template()):
    """The value at `at` of a packed buffer as the field's element (scalar, vector, matrix)."""
    if ti.static(len(element) == 0):
        return buf[at]
    elif ti.static(len(element) == 1):
        return ti.Vector([buf[at + a] for a in ti.static(range(element[0]))])
    else:
        return ti.Matrix([[buf[at + a * element[1] + c] for c in ti.static(range(element[1]))]
                          for a in ti.static(range(element[0]))])


@ti.kernel
def _load(fields: ti.template(), layout: ti.template(), rows: ti.i32, ints: ti.types.ndarray(ndim=1),
          floats: ti.types.ndarray(ndim=1), reals: ti.types.ndarray(ndim=1)):
    for i in range(rows):
        for j in ti.static(range(len(fields))):
            b, offset, n, inner, count, element, ndim = ti.static(layout[j])
            buf = ti.static(ints if b == 0 else (floats if b == 1 else reals))
            if i < n:
                if ti.static(ndim == 0):
                    fields[j][None] = _element(buf, offset, element)
                elif ti.static(ndim == 1):
                    fields[j][i] = _element(buf, offset + i * count, element)
                else:
                    for c in range(inner):
                        fields[j][i, c] = _element(buf, offset + (i * inner + c) * count, element)


def read_fields(fields) -> list[np.ndarray]:
    """The fields' values as numpy arrays (as to_numpy gives them), read by one kernel."""
    fields = tuple(fields)
    sizes = {0: 0, 1: 0, 2: 0}
    layout, rows, shapes = [], 1, []
    for field in fields:
        if field.dtype not in _BUFFERS:
            raise TypeError(f"read_fields: fields of {field.dtype} are not supported")
        b = _BUFFERS[field.dtype]
        shape, element = tuple(field.shape), _element_shape(field)
        count = int(np.prod(element, dtype=np.int64)) if element else 1
        n = shape[0] if shape else 1
        layout.append((b, sizes[b], n, shape[1] if len(shape) == 2 else 1, count, element, len(shape)))
        shapes.append((b, sizes[b], shape + element))
        sizes[b] += int(np.prod(shape + element, dtype=np.int64))
        rows = max(rows, n)
    reals_type = np.float64 if sizes[2] else np.float32
    out = [np.zeros(max(sizes[0], 1), np.int32), np.zeros(max(sizes[1], 1), np.float32),
           np.zeros(max(sizes[2], 1), reals_type)]
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"\s*You are unrolling", category=SyntaxWarning)
        _read(fields, tuple(layout), rows, out[0], out[1], out[2])
    return [out[b][offset:offset + int(np.prod(shape, dtype=np.int64))].reshape(shape) for b, offset, shape in shapes]


@ti.func
def _store(buf: ti.template(), at, value, element: ti.template()):
    if ti.static(len(element) == 0):
        buf[at] = value
    elif ti.static(len(element) == 1):
        for a in ti.static(range(element[0])):
            buf[at + a] = value[a]
    else:
        for a, c in ti.static(ti.ndrange(element[0], element[1])):
            buf[at + a * element[1] + c] = value[a, c]


@ti.kernel
def _read(fields: ti.template(), layout: ti.template(), rows: ti.i32, ints: ti.types.ndarray(ndim=1),
          floats: ti.types.ndarray(ndim=1), reals: ti.types.ndarray(ndim=1)):
    for i in range(rows):
        for j in ti.static(range(len(fields))):
            b, offset, n, inner, count, element, ndim = ti.static(layout[j])
            buf = ti.static(ints if b == 0 else (floats if b == 1 else reals))
            if i < n:
                if ti.static(ndim == 0):
                    _store(buf, offset, fields[j][None], element)
                elif ti.static(ndim == 1):
                    _store(buf, offset + i * count, fields[j][i], element)
                else:
                    for c in range(inner):
                        _store(buf, offset + (i * inner + c) * count, fields[j][i, c], element)
