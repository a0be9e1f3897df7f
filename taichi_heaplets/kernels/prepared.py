"""Prepared launches: a kernel launch without Taichi's per-call argument processing.

Taichi 1.7 launches a kernel from Python through a path that checks every argument,
works out the kernel's template instance from all of them and fills a new launch
context: 60-170 µs a launch for this package's kernels on a 2-core CPU (about 9 µs an
ndarray argument, 7 µs a scalar), longer than the whole relaxation of an 8 x 8 lattice.
A tap makes five such launches and the measures two: at 96 x 96 they were a tenth of an
rkl1 tap (docs/PERFORMANCE.md, "Prepared launches").

``prepared(kernel)`` wraps a ``@ti.kernel`` with the same signature. The first call with
a given set of ndarrays and template values compiles (or finds) the kernel's instance as
Taichi's call does and keeps it with a launch context of its own (an entry), its Taichi
ndarrays set into it by their addresses on the host, as NumPy arrays are passed. Later
calls with the same ndarrays and template values set only their scalars and NumPy arrays
into that context, with no checks and no template lookup, and launch. An ndarray passed as
Taichi's call passes it (its allocation) would have to be set again at every launch:
Taichi's CPU launcher writes the array's address over the allocation in the context, which
a second launch would misread; a host address it leaves as it is. The kernel, its
arguments and its results are the same, so the fields are the same bit for bit
(``tests/test_prepared.py``). A call with anything else (keyword arguments, an argument
of another kind or type, a NumPy array for an ndarray of vectors, ndarrays with
gradients, ``ENABLED`` off, Taichi's debug mode or autodiff, a Taichi other than 1.7, or a
GPU) is Taichi's own call, with its checks and its errors. On GPUs Taichi's CUDA launcher also points the context's
argument and result buffers at device memory that it frees after the launch, so a kept
context would need more than its arguments set again: not built without a GPU to test it.

What is kept goes with the ndarrays: an entry holds weak references to its ndarrays, whose
addresses its context holds, and is dropped when one of them is freed, and every entry is
dropped before Taichi restarts (``backend.init``), when Taichi's runtime is found replaced
(a ``ti.reset`` of its own), and at exit. One launch context per entry: like Taichi's own
launches, a prepared kernel must not be launched from two Python threads at once.
"""
from __future__ import annotations

import atexit
import functools
import weakref
from typing import NamedTuple

import numpy as np
import taichi as ti

from .. import backend as _backend

#: prepared launches on (False: every call is Taichi's own; the tests compare the two)
ENABLED = True

try:        # the internals a prepared launch uses (Taichi 1.7)
    from taichi.lang import impl as _impl
    from taichi.lang import runtime_ops as _runtime_ops
    from taichi.lang.util import cook_dtype as _cook_dtype
    from taichi.types import ndarray_type as _ndarray_type
    from taichi.types import primitive_types as _primitive
    from taichi.types.annotations import template as _template
    from taichi.types.utils import is_signed as _is_signed
    # the launch path read (and measured) is Taichi 1.7's; another minor version may differ
    _AVAILABLE = tuple(getattr(ti, "__version__", ()))[:2] == (1, 7)
except ImportError:     # pragma: no cover - another Taichi: Taichi's own calls
    _AVAILABLE = False

_NDARRAY, _NDARRAY_OF_VECTORS, _TEMPLATE, _FLOAT, _INT, _UINT = range(6)
_NDARRAYS = (_NDARRAY, _NDARRAY_OF_VECTORS)
_INTEGERS = (int, np.integer)
_NUMBERS = (float, int, np.floating, np.integer)
_all: "weakref.WeakSet[Prepared]" = weakref.WeakSet()


def _kind(annotation) -> int | None:
    """How an argument of this annotation is passed; None: not by a prepared launch."""
    if isinstance(annotation, _template):
        return _TEMPLATE
    if isinstance(annotation, _ndarray_type.NdarrayType):
        # a NumPy array for an ndarray of vectors or matrices would need its element
        # dimensions taken off its shape, as Taichi's call does: such ones take that call
        scalar = annotation.dtype is None or id(annotation.dtype) in _primitive.type_ids
        return _NDARRAY if scalar else _NDARRAY_OF_VECTORS
    if id(annotation) in _primitive.real_type_ids:
        return _FLOAT
    if id(annotation) in _primitive.integer_type_ids:
        return _INT if _is_signed(_cook_dtype(annotation)) else _UINT
    return None


class _Plan(NamedTuple):
    """Where a kernel's arguments go: how many there are, and for each kind the argument's
    index (and its place in the launch context; for ndarrays also its kind)."""
    count: int
    ndarrays: tuple
    templates: tuple
    ints: tuple
    uints: tuple
    floats: tuple


class _Entry:
    """One combination of ndarrays and template values: the kernel's instance for them, its
    launch context (its Taichi ndarrays set), (argument index, weak reference) of each Taichi
    ndarray."""

    __slots__ = ("kernel", "context", "refs", "__weakref__")

    def __init__(self, kernel, context, refs):
        self.kernel, self.context, self.refs = kernel, context, refs


class Prepared:
    """A ``@ti.kernel`` launched through the entry of its first call with the same ndarrays
    and template values (module docstring). Called as the kernel is."""

    def __init__(self, kernel):
        functools.update_wrapper(self, kernel)
        self.kernel = kernel
        self._impl = getattr(kernel, "_primal", None)
        self._entries: dict[tuple, _Entry] = {}
        self._generation = None
        self._runtime = None            # Taichi's runtime object of the entries
        self._plan: _Plan | None = None    # where the arguments go (``_arguments``)
        _all.add(self)

    def clear(self) -> None:
        """Drop every entry (before Taichi restarts, at exit)."""
        self._entries.clear()
        self._plan = None

    def _arguments(self) -> _Plan | None:
        """Where each argument goes (``_Plan``), or None where one is of a kind that a
        prepared launch does not pass."""
        ndarrays, templates, scalars = [], [], {_INT: [], _UINT: [], _FLOAT: []}
        slot = 0
        for index, argument in enumerate(self._impl.arguments):
            kind = _kind(argument.annotation)
            if kind is None:
                return None
            if kind == _TEMPLATE:
                templates.append(index)
                continue
            if kind in _NDARRAYS:
                ndarrays.append((index, slot, kind))
            else:
                scalars[kind].append((index, slot))
            slot += 1
        return _Plan(len(self._impl.arguments), tuple(ndarrays), tuple(templates), tuple(scalars[_INT]),
                     tuple(scalars[_UINT]), tuple(scalars[_FLOAT]))

    def __call__(self, *args, **kwargs):
        if kwargs or not (ENABLED and self._impl is not None):
            return self.kernel(*args, **kwargs)
        runtime = _impl.get_runtime()
        generation = _backend.generation()
        if generation != self._generation or runtime is not self._runtime:     # a new runtime
            self.clear()
            self._generation, self._runtime = generation, runtime
            backend = _backend.current_or_none()
            usable = backend is not None and available(backend) and not _impl.current_cfg().debug
            self._plan = self._arguments() if usable else None
        plan = self._plan
        if plan is None or plan.count != len(args) or runtime.target_tape or runtime.fwd_mode_manager:
            return self.kernel(*args)               # (autodiff records Taichi's calls)
        for index, _slot in plan.ints + plan.uints:
            if not isinstance(args[index], _INTEGERS):
                return self.kernel(*args)           # Taichi's call says what is wrong with it
        for index, _slot in plan.floats:
            if not isinstance(args[index], _NUMBERS):
                return self.kernel(*args)
        key = []
        host = []               # NumPy arrays: their addresses go into the context at each launch
        for index, slot, kind in plan.ndarrays:
            value = args[index]
            if isinstance(value, np.ndarray):
                if kind != _NDARRAY or value.dtype.hasobject or not value.flags.c_contiguous:
                    return self.kernel(*args)
                key.append((value.dtype.str, value.ndim))     # the kernel's instance depends on them
                host.append((slot, value))
            elif isinstance(value, ti.lang._ndarray.Ndarray) and value.grad is None:
                key.append(id(value))
            else:
                return self.kernel(*args)
        for index in plan.templates:
            key.append(args[index])
        try:
            key = tuple(key)
            entry = self._entries.get(key)
        except TypeError:       # a template value that is not hashable
            return self.kernel(*args)
        if entry is None or any(ref() is not args[index] for index, ref in entry.refs):
            entry = self._prepare(key, args)
        context = entry.context
        for slot, value in host:
            context.set_arg_external_array_with_shape((slot,), int(value.ctypes.data), value.nbytes, value.shape, 0)
        for index, slot in plan.floats:
            context.set_arg_float((slot,), float(args[index]))
        for index, slot in plan.ints:
            context.set_arg_int((slot,), int(args[index]))
        for index, slot in plan.uints:
            context.set_arg_uint((slot,), int(args[index]))
        program = runtime.prog
        # the compiled data is looked up at every launch, as Taichi's call does: a reference
        # to it can dangle once other kernels have compiled since
        program.launch_kernel(program.compile_kernel(program.config(), program.get_device_caps(), entry.kernel),
                              context)
        returns = self._impl.return_type
        if returns or self._impl.has_print:       # as Taichi's call does
            _runtime_ops.sync()
        if not returns:
            return None
        values = [self._impl.construct_kernel_ret(context, kind, (i,)) for i, kind in enumerate(returns)]
        return values[0] if len(values) == 1 else values

    def _prepare(self, key: tuple, args) -> _Entry:
        """Compile (or find) the kernel's instance for ``args`` as Taichi's call does, and
        keep it with a launch context of its own, its Taichi ndarrays set into it."""
        instance = self._impl.ensure_compiled(*args)
        compiled = self._impl.compiled_kernels[instance]
        context = compiled.make_launch_context()
        program = _impl.get_runtime().prog
        refs = []
        entries = self._entries
        made: list = []         # a weak reference to the entry: no cycle through the callback

        def forget(_ref, key=key, made=made):
            entry = made[0]() if made else None
            if entry is not None and entries.get(key) is entry:
                del entries[key]

        for index, slot, _kind in self._plan.ndarrays:
            value = args[index]
            if not isinstance(value, np.ndarray):
                # by its address on the host, as a NumPy array is passed: Taichi's CPU launcher
                # leaves such an argument as it is, where it writes an ndarray's address over
                # its allocation, so it is set once for every launch of the entry
                context.set_arg_external_array_with_shape((slot,), program.get_ndarray_data_ptr_as_int(value.arr),
                                                          _backend.nbytes(value), tuple(value.shape), 0)
                refs.append((index, weakref.ref(value, forget)))
        entry = _Entry(compiled, context, tuple(refs))
        made.append(weakref.ref(entry))
        entries[key] = entry
        return entry


def available(backend) -> bool:
    """Whether kernels launch prepared on ``backend`` (when ``ENABLED``): Taichi 1.7, a CPU."""
    return _AVAILABLE and not backend.is_gpu


def prepared(kernel) -> Prepared:
    """``kernel`` (a ``@ti.kernel``) launched by prepared launches (module docstring)."""
    return Prepared(kernel)


def clear_all() -> None:
    """Drop every prepared launch's entries: before Taichi restarts, and at exit."""
    for launch in list(_all):
        launch.clear()


_backend.before_reset(clear_all)
atexit.register(clear_all)
