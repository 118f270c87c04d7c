"""Host arrays into many Taichi fields at once, and back: one kernel with one loop.

Taichi compiles a kernel of its own for every field's `from_numpy`, and every
loop of a kernel is a task of its own to compile: on the 2-core VM a kernel
costs about 0.1 s to compile, each further loop in it 0.035 s, each further field
written in the same loop 0.006 s (2026-12-24, 60 vec3 fields: 60 loops 2.1 s,
one loop 0.45 s). Setting up a simulation writes about a hundred fields, so they
are written here in groups: `load_fields` packs the arrays into one buffer per
dtype and a single loop unpacks them into their fields (`read_fields` the other
way). The kernel is compiled once per group of fields (the fields are template
arguments, the layout too)."""
import warnings

import numpy as np
import taichi as ti

_BUFFERS = {ti.i32: 0, ti.f32: 1, ti.f64: 2}
_NUMPY = {0: np.int32, 1: np.float32, 2: np.float64}


def _element_shape(field) -> tuple[int, ...]:
    if isinstance(field, ti.MatrixField):
        return (field.n, field.m) if field.ndim == 2 else (field.n,)
    return ()


def _layout(fields, what: str):
    """Where each field's values lie in the buffer of its dtype: (buffer, offset,
    rows, columns of a 2-D field, values per element, element shape, ndim) per
    field, the loop's length, each buffer's size and each field's array shape."""
    sizes = {0: 0, 1: 0, 2: 0}
    layout, shapes, rows = [], [], 1
    for k, field in enumerate(fields):
        if any(field is f for f in fields[:k]):
            raise ValueError(f"{what}: a field appears twice")
        if field.dtype not in _BUFFERS:
            raise TypeError(f"{what}: fields of {field.dtype} are not supported")
        b = _BUFFERS[field.dtype]
        shape, element = tuple(field.shape), _element_shape(field)
        count = int(np.prod(element, dtype=np.int64)) if element else 1
        n = shape[0] if shape else 1
        layout.append((b, sizes[b], n, shape[1] if len(shape) == 2 else 1, count, element, len(shape)))
        shapes.append(shape + element)
        sizes[b] += int(np.prod(shape + element, dtype=np.int64))
        rows = max(rows, n)
    return tuple(layout), rows, sizes, shapes


def _transfer(fields, layout, rows, buffers, load: bool) -> None:
    with warnings.catch_warnings():  # a group unrolls a branch per field, more than Taichi's warning limit of 32
        warnings.filterwarnings("ignore", message=r"\s*You are unrolling", category=SyntaxWarning)
        _copy(fields, layout, rows, *buffers, load)


def load_fields(pairs) -> None:
    """Write every (field, array) pair: the array has the field's shape and element
    shape, and any dtype, converted by numpy to the field's as from_numpy converts it.
    Fields of one or two dimensions, or none (shape ()), of i32, f32 or f64."""
    pairs = list(pairs)
    fields = tuple(f for f, _ in pairs)
    layout, rows, _, shapes = _layout(fields, "load_fields")
    parts = {0: [], 1: [], 2: []}
    for (field, array), (b, *_), shape in zip(pairs, layout, shapes):
        a = np.asarray(array)
        if a.shape != shape:
            raise ValueError(f"load_fields: an array of shape {a.shape} for a field of shape {tuple(field.shape)} "
                             f"(elements {_element_shape(field)})")
        parts[b].append(a.astype(_NUMPY[b], copy=False).reshape(-1))
    # An f64 buffer only where an f64 field is written (Vulkan has none of either).
    empty = (np.int32, np.float32, np.float32)
    buffers = [np.concatenate(parts[b]) if parts[b] else np.zeros(1, empty[b]) for b in (0, 1, 2)]
    _transfer(fields, layout, rows, buffers, True)


def read_fields(fields) -> list[np.ndarray]:
    """The fields' values as numpy arrays (as to_numpy gives them), read by one kernel."""
    fields = tuple(fields)
    layout, rows, sizes, shapes = _layout(fields, "read_fields")
    buffers = [np.zeros(max(sizes[0], 1), np.int32), np.zeros(max(sizes[1], 1), np.float32),
               np.zeros(max(sizes[2], 1), np.float64 if sizes[2] else np.float32)]
    _transfer(fields, layout, rows, buffers, False)
    return [buffers[b][offset:offset + int(np.prod(shape, dtype=np.int64))].reshape(shape)
            for (b, offset, *_), shape in zip(layout, shapes)]


@ti.func
def _packed(buf: ti.template(), at, element: ti.template()):
    """The value at `at` of a packed buffer as the field's element (scalar, vector, matrix)."""
    if ti.static(len(element) == 0):
        return buf[at]
    elif ti.static(len(element) == 1):
        return ti.Vector([buf[at + a] for a in ti.static(range(element[0]))])
    else:
        return ti.Matrix([[buf[at + a * element[1] + c] for c in ti.static(range(element[1]))]
                          for a in ti.static(range(element[0]))])


@ti.func
def _pack(buf: ti.template(), at, value, element: ti.template()):
    if ti.static(len(element) == 0):
        buf[at] = value
    elif ti.static(len(element) == 1):
        for a in ti.static(range(element[0])):
            buf[at + a] = value[a]
    else:
        for a, c in ti.static(ti.ndrange(element[0], element[1])):
            buf[at + a * element[1] + c] = value[a, c]


@ti.func
def _move(field: ti.template(), i, c, buf: ti.template(), at, element: ti.template(), ndim: ti.template(),
          load: ti.template()):
    """One element between `field` ([None], [i] or [i, c] by its ndim) and the buffer."""
    if ti.static(load):
        if ti.static(ndim == 0):
            field[None] = _packed(buf, at, element)
        elif ti.static(ndim == 1):
            field[i] = _packed(buf, at, element)
        else:
            field[i, c] = _packed(buf, at, element)
    else:
        if ti.static(ndim == 0):
            _pack(buf, at, field[None], element)
        elif ti.static(ndim == 1):
            _pack(buf, at, field[i], element)
        else:
            _pack(buf, at, field[i, c], element)


@ti.kernel
def _copy(fields: ti.template(), layout: ti.template(), rows: ti.i32, ints: ti.types.ndarray(ndim=1),
          floats: ti.types.ndarray(ndim=1), reals: ti.types.ndarray(ndim=1), load: ti.template()):
    for i in range(rows):
        for j in ti.static(range(len(fields))):
            b, offset, n, inner, count, element, ndim = ti.static(layout[j])
            buf = ti.static(ints if b == 0 else (floats if b == 1 else reals))
            if i < n:
                if ti.static(ndim == 2):
                    for c in range(inner):
                        _move(fields[j], i, c, buf, offset + (i * inner + c) * count, element, ndim, load)
                else:
                    _move(fields[j], i, 0, buf, offset + i * count * ti.static(int(ndim == 1)), element, ndim, load)
