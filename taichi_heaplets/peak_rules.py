"""The peak rules: how n_T, "the altitude of the nearest peak" (Eq. mass), is found.

A rule is one PeakRule: its name, the kernels that compute n_T (``compute``, which
launches those of ``kernels.peaks``), the scratch buffers they need (``scratch``, from
which ``allocate`` makes them and ``site_bytes`` counts them) and its NumPy twin
(``reference``, in ``taichi_heaplets.reference``). PEAK_RULES holds them by name;
``ModelParams.peak_rule`` takes its choices from it, the Simulation allocates and
launches through it, and the memory estimate asks it for its bytes.

    nearest  the height of the nearest local maximum (8-neighbour, plateaus included)
             by Euclidean distance on the torus; ties go to the higher; n_T >= n
    window   the largest n in the square of half-width ``peak_radius`` around the site
    ascent   the top reached by steepest ascent (pointer jumping)
    none     n_T = n: the screening term (n_T - n) p sin(theta_c) of Eq. dv vanishes,
             as with screening = 0; nothing is computed and no buffer is held

To add a rule: write its kernels (kernels.peaks) and its twin (reference), and enter a
PeakRule here. No Taichi is imported here until a rule allocates or computes, so the
parameters can be checked without it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from . import reference as _ref

SCRATCH_TYPES = ("i8", "i32", "real")
_INT_BYTES = {"i8": 1, "i32": 4}


@dataclass(frozen=True)
class PeakRule:
    """One way of finding n_T.

    name       the value of ``ModelParams.peak_rule`` that selects it.
    doc        one line: what n_T is under this rule.
    scratch    the types of its per-site scratch buffers ("i8", "i32" or "real", the
               backend's float), in the order ``compute`` takes them.
    compute    ``compute(n, top, scratch, model, plan)``: n_T of the field ``n``
               (R, N, M) into ``top``, launched by the plan's layout and spreads
               (kernels.launch.LaunchPlan); None where n_T is n itself (no n_T buffer, nothing to launch:
               the tap then reads n).
    reference  the NumPy twin: ``reference(n, model) -> n_T`` for one lattice (N, M).
    lanes      optionally ``lanes(n, top, lifted, model, plan)``: ``compute`` on two lifted
               buffers of the relaxation (``lifted``, each (R, N / W, M) of W lanes of
               reals), used where the plan has them (``LaunchPlan.lifted_tap``); the same n_T.
    """

    name: str
    doc: str
    scratch: tuple[str, ...]
    compute: Callable[..., None] | None
    reference: Callable[[np.ndarray, Any], np.ndarray]
    lanes: Callable[..., None] | None = None

    def __post_init__(self):
        bad = [t for t in self.scratch if t not in SCRATCH_TYPES]
        if bad:
            raise ValueError(f"peak rule {self.name!r}: scratch type {bad[0]!r} is not allowed; choose one of "
                             f"{', '.join(map(repr, SCRATCH_TYPES))}")

    @property
    def screens(self) -> bool:
        """Whether n_T differs from n, so that the tap reads an n_T buffer."""
        return self.compute is not None

    def on_lanes(self, lifted: bool) -> bool:
        """Whether n_T runs on the relaxation's lifted buffers (``lanes``) where the plan
        has them (``lifted``: ``LaunchPlan.lifted_tap``), so that no scratch of its own is
        needed."""
        return lifted and self.lanes is not None

    def site_bytes(self, real: int, lifted: bool = False) -> int:
        """Bytes per site of the n_T buffer and the scratch, reals being ``real`` bytes
        (``lifted``: see ``on_lanes``)."""
        if not self.screens:
            return 0
        return real + (0 if self.on_lanes(lifted) else sum(_INT_BYTES.get(t, real) for t in self.scratch))

    def allocate(self, shape: tuple[int, int, int], real, lifted: bool = False) -> tuple[Any, tuple]:
        """(n_T, scratch): ndarrays of ``shape`` on the current backend, reals of the
        Taichi type ``real``; (None, ()) where n_T is n itself; no scratch where n_T runs
        on the relaxation's lifted buffers (``on_lanes``)."""
        if not self.screens:
            return None, ()
        from . import backend
        scratch = () if self.on_lanes(lifted) else self.allocate_scratch(shape, real)
        return backend.ndarray(real, shape=shape), scratch

    def allocate_scratch(self, shape: tuple[int, int, int], real) -> tuple:
        """The scratch buffers of ``compute``, ndarrays of ``shape``."""
        import taichi as ti
        from . import backend
        types = {"i8": ti.i8, "i32": ti.i32, "real": real}
        return tuple(backend.ndarray(types[t], shape=shape) for t in self.scratch)


def _nearest(n, top, scratch, model, plan) -> None:
    from .kernels import peaks
    peaks.nearest(n, *scratch, top, plan.layout, plan.row_spread, plan.column_spread)


def _nearest_on_lanes(n, top, lifted, model, plan) -> None:
    from .kernels import peaks
    a, b = lifted
    peaks.nearest_on_lanes(n, a, b, top, plan.layout, plan.lane_spread, plan.column_spread)


def _window(n, top, scratch, model, plan) -> None:
    from .kernels import peaks
    peaks.window_max(n, top, model.peak_radius, plan.layout, plan.row_spread)


def _ascent(n, top, scratch, model, plan) -> None:
    from .kernels import peaks
    p, q = scratch
    peaks.ascent_pointers(n, p, plan.layout, plan.row_spread)
    for _ in range(_ref.pointer_rounds(n.shape[1] * n.shape[2])):
        peaks.jump_pointers(p, q, plan.layout, plan.row_spread)
        p, q = q, p
    peaks.gather_by_pointer(n, p, top, plan.layout, plan.row_spread)


PEAK_RULES: dict[str, PeakRule] = {rule.name: rule for rule in (
    PeakRule("nearest", "the height of the nearest local maximum (ties: the higher), at least n",
             ("i8", "i32", "real"), _nearest, lambda n, model: _ref.peak_nearest(n), _nearest_on_lanes),
    PeakRule("window", "the largest n within peak_radius of the site",
             (), _window, lambda n, model: _ref.peak_window(n, model.peak_radius)),
    PeakRule("ascent", "the top reached by steepest ascent",
             ("i32", "i32"), _ascent, lambda n, model: _ref.peak_ascent(n)),
    PeakRule("none", "n itself: no screening term",
             (), None, lambda n, model: n.copy()),
)}
