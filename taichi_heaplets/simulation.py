"""Simulation: the height field n(x, k) of one lattice or a batch of replicas, and
the tap -> relax cycle of the model.

Fields have a leading replica axis (R, N, M) from the start. A Simulation made
without ``replicas=`` is one lattice: ``heights()`` is (N, M) and each history
column is 1-D. With ``replicas=R`` (or a list of models or seeds) ``heights()`` is
(R, N, M) and history columns are (taps, R); every replica has its own seed and
tapping intensity and evolves exactly as it would alone.
"""
from __future__ import annotations

import math
import os
import sys
import warnings
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import taichi as ti

from . import backend as _backend
from . import initial as _initial
from . import reference as _ref
from .kernels import reductions as _red
from .kernels import tap as _tap
from .kernels.launch import LaunchPlan, Relaxation
from .kernels.launch import (IN_THREAD_ITERATIONS, IN_THREAD_LANES_WORK, IN_THREAD_LAYOUTS,  # noqa: F401  (re-exported)
                             IN_THREAD_WORK, LANES_BLOCK, LANES_REPLICA_MIN_SITES, LANES_SERIAL_MAX_SITES,
                             MIN_LANES, REPLICA_MAX_SITES, REPLICA_MIN_SITES, SERIAL_MAX_SITES)
from .kernels.launch import small as _small
from .params import ModelParams, SolverParams, check_heights, check_int
from .peak_rules import PEAK_RULES
from .runloop import Guard, SimulationError, stop_rule  # noqa: F401  (simulation.SimulationError)
from .schema import MEASURES  # noqa: F401  (simulation.MEASURES)

STATE_KEYS = ("heights", "k", "seeds", "models", "solver", "batched")     # what from_state needs
MAX_MASS = 2.0 ** 30   # grains per replica: the fixed-point scatter holds 2**31 on one site
# How the kernels are launched (loop layouts, lanes, spreads): kernels/launch.py; why: docs/PERFORMANCE.md.


class RelaxationWarning(UserWarning):
    """A relaxation stopped at ``SolverParams.max_iterations`` before it converged."""


def _shape(shape) -> tuple[int, int]:
    if isinstance(shape, (int, np.integer)) and not isinstance(shape, bool):
        shape = (shape, shape)
    try:
        if isinstance(shape, (str, bytes)):
            raise TypeError
        N, M = shape
    except (TypeError, ValueError):
        raise ValueError(f"shape = {shape!r} is not allowed; give (N, M) or N, with N, M >= 1") from None
    return (check_int("shape[0] (N)", N, lo=1, hi=2 ** 15), check_int("shape[1] (M)", M, lo=1, hi=2 ** 15))


def _listed(value) -> list | None:
    """A list of the items of a sequence (list, tuple, array, ...); None for anything else."""
    if isinstance(value, (str, bytes, dict)) or value is None:
        return None
    try:
        return list(value)
    except TypeError:
        return None


def _models(model, R: int | None) -> list[ModelParams]:
    if isinstance(model, ModelParams):
        return [model] * (R or 1)
    models = _listed(model)
    if not models or not all(isinstance(m, ModelParams) for m in models):
        raise ValueError(f"model = {model!r} is not allowed; give a ModelParams or a non-empty list of them "
                         "(one per replica)")
    if R is not None and len(models) != R:
        raise ValueError(f"model: {len(models)} ModelParams given for replicas = {R}")
    first = models[0].replace(tapping_intensity=0.0)
    for m in models[1:]:
        if m.replace(tapping_intensity=0.0) != first:
            raise ValueError("model: replicas of one Simulation may differ only in tapping_intensity; "
                             "run other parameters as separate Simulations")
    return models


def _seeds(seed, R: int) -> list[int]:
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        if R > 1 and 0 <= seed and seed + R - 1 > 2 ** 32 - 1:
            raise ValueError(f"seed = {seed!r} is out of range for {R} replicas (replica r runs seed + r); "
                             f"allowed: integers in [0, {2 ** 32 - R}]")
        seeds = [int(seed) + r for r in range(R)]
    else:
        seeds = _listed(seed)
        if seeds is None or not all(isinstance(s, (int, np.integer)) and not isinstance(s, bool) for s in seeds):
            raise ValueError(f"seed = {seed!r} is not allowed; give an integer in [0, 2**32) or a list of "
                             "them (one per replica)")
        seeds = [int(s) for s in seeds]
        if len(seeds) != R:
            raise ValueError(f"seed: {len(seeds)} seeds given for {R} replicas")
    for s in seeds:
        check_int("seed", s, lo=0, hi=2 ** 32 - 1)
    return seeds


def _solver(solver) -> SolverParams:
    """``solver`` itself, or a ValueError naming what was given instead of a SolverParams."""
    if not isinstance(solver, SolverParams):
        raise ValueError(f"solver must be a SolverParams, got {type(solver).__name__} {solver!r}")
    return solver


#: float32 resolves a landing site while the hop's displacement stays below 2**24 sites
#: (kernels.tap.land), float64 below 2**53: beyond it the landing sites are only as random as
#: the float's last bits (in float64 every A past about 1e8 lands the grains alike)
FLOAT32_HOP_LIMIT = 2.0 ** 24
HOP_LIMITS = {np.dtype(np.float32): FLOAT32_HOP_LIMIT, np.dtype(np.float64): 2.0 ** 53}


def _mean_thickness(value, replicas: int) -> np.ndarray:
    """``set_heights``' mean_thickness as one finite value >= 0 per replica, else ValueError."""
    try:
        nb = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"mean_thickness must be a real number or one per replica, got {value!r}") from None
    if nb.ndim > 1 or (nb.ndim == 1 and nb.shape[0] != replicas):
        raise ValueError(f"mean_thickness: give one value or {replicas} (one per replica), got shape {nb.shape}")
    bad = ~np.isfinite(nb) | (nb < 0)
    if bad.any():
        raise ValueError(f"mean_thickness = {float(nb[bad].ravel()[0])!r} is out of range; allowed: [0, inf)")
    return np.broadcast_to(nb, (replicas,)).copy()


def _hops_may_pass(models, a_eff: np.ndarray, dtype) -> bool:
    """Whether a tap's hops can pass the precision's resolution at all: xi A_eff^2 (the
    hop of a site of one grain or fewer) at or past its HOP_LIMITS for a replica. Only
    then does a Simulation read its field for ``_hop_warning`` (at set_heights and, until
    it has warned, before every tap, as sites thin)."""
    xi = np.array([m.hop_scale for m in models])
    with np.errstate(over="ignore"):
        return bool((xi * a_eff * a_eff >= HOP_LIMITS[np.dtype(dtype)]).any())


def _sites(xi: float, a: float, thinnest: float = 1.0) -> str:
    """xi (a / thinnest)^2 sites as text, also past float64's range (A_eff past about 1e154,
    where the product is inf): then from its logarithm."""
    if xi == 0 or a == 0:
        return "0"
    with np.errstate(over="ignore"):
        x = np.float64(xi) * (np.float64(a) / np.float64(thinnest)) ** 2
    if np.isfinite(x):
        return f"{x:.3g}"
    exponent = math.log10(xi) + 2 * (math.log10(a) - math.log10(thinnest))
    e = math.floor(exponent)
    return f"{10 ** (exponent - e):.3g}e+{e}"


def _hop_warning(models, a_eff: np.ndarray, heights: np.ndarray, dtype) -> str | None:
    """The warning where float32 cannot resolve the landing site of a hop of the next tap:
    a site of n grains takes off at dv <= A_eff / max(n, 1) (Eq. dv) and hops up to
    xi dv^2 sites (Eq. R_max), the longest from the thinnest occupied site of ``heights``
    (R, sites); a site of one grain or fewer, which any tap may leave, up to xi A_eff^2.
    None where the next tap's hops stay resolved."""
    if not _hops_may_pass(models, a_eff, dtype):        # the bound of any tap: no field to read
        return None
    limit, single = HOP_LIMITS[np.dtype(dtype)], np.dtype(dtype) == np.float32
    xi = np.array([m.hop_scale for m in models])
    thinnest = np.array([np.min(h, where=h > 0, initial=np.inf) for h in heights], dtype=np.float64)
    with np.errstate(over="ignore", divide="ignore"):
        following = xi * (a_eff / np.maximum(1.0, thinnest)) ** 2
        if not (following >= limit).any():
            return None
        lg = np.log10(xi, where=xi > 0, out=np.full_like(xi, -np.inf)) + 2 * (np.log10(a_eff) - np.log10(
            np.maximum(1.0, thinnest)))
        r = int(np.argmax(lg))
        return (f"the next tap's hops reach up to {_sites(xi[r], a_eff[r], max(1.0, thinnest[r]))} sites, and a "
                f"later tap's up to xi A_eff^2 = {_sites(xi[r], a_eff[r])} (A = {models[r].tapping_intensity:g}, "
                f"hop_scale = {xi[r]:g}, A_eff = {a_eff[r]:.4g}): past {limit:.3g} sites "
                f"{'float32' if single else 'float64'} cannot resolve a landing site, so the landings lose their "
                "randomness; "
                + ("use precision f64" if single else "such hops cross the lattice many times over anyway: a "
                   "smaller A or hop_scale gives the same well-mixed landings"))


def _resolution_warning(solver: SolverParams, thickness: float, dtype) -> str | None:
    """The warning where rkl2 in float32 may not meet the stop rule: a layer of mean
    ``thickness`` is resolved to float32's spacing there, and a slope_tolerance below twice
    it left rkl2's super steps stalling at max_iterations in some relaxations (a layer of
    1e4 grains a site at the default 1e-3; 3e-7 on the paper's layer), where rkl1 and
    explicit met it."""
    if np.dtype(dtype) != np.float32 or solver.scheme != "rkl2" or thickness <= 0:
        return None
    spacing = float(np.spacing(np.float32(thickness)))
    if solver.slope_tolerance >= 2 * spacing:
        return None
    return (f"scheme 'rkl2' in float32: a layer {thickness:.4g} grains thick is resolved to {spacing:.2g}, and its "
            f"super steps may not meet slope_tolerance = {solver.slope_tolerance:g}, below twice that (they can "
            "stall at max_iterations); rkl1 and explicit meet it, or use precision f64 or a larger tolerance")


def _outside_the_package() -> int:
    """The ``stacklevel`` of ``warnings.warn`` that names the first caller outside this
    package (for a warning raised by the function that calls this one)."""
    here = os.path.dirname(os.path.abspath(__file__)) + os.sep
    frame, level = sys._getframe(1), 1
    while frame is not None and os.path.abspath(frame.f_code.co_filename).startswith(here):
        frame, level = frame.f_back, level + 1
    return level


class Simulation:
    """A tapped granular layer on an N x M periodic lattice (the paper's model).

    shape       (N, M) or N for N x N.
    model       ModelParams, or a sequence of them (one per replica; they may differ only
                in tapping_intensity).
    solver      SolverParams of the relaxation (default SolverParams()).
    seed        int (replica r gets seed + r) or one seed per replica, each in [0, 2**32).
    replicas    None for one lattice, or the number R of replicas in the batch.
    initial     None: the paper's state (uniform in [0, 5] from the seed, then relaxed);
                the name of an initial state of ``initial.INITIAL_STATES`` or a dict of
                its options with ``kind`` ({"kind": "two_heaps", "overlap": 0.5}), built
                and relaxed unless its relax is false; or an array (N, M) or (R, N, M)
                taken as it is.

    What it holds, besides the methods: ``k`` (the taps done), ``lattice`` (N, M),
    ``replicas`` (R, 1 for one lattice), ``batched`` (whether it was made as a batch:
    ``heights()`` is then (R, N, M) and each history column (taps, R); else (N, M) and
    (taps,)), ``shape`` (R, N, M) in either case, ``models`` and ``seeds`` (one a
    replica; ``model`` is the first), ``solver`` (settable: the next relaxation takes
    it), ``mean_thickness`` (nbar a replica, which sets A_eff = A nbar), ``initial_mass``
    and ``backend`` (``taichi_heaplets.init``'s, whose reset makes the Simulation
    unusable: ``BackendResetError``).
    """

    def __init__(self, shape, model: ModelParams | Sequence[ModelParams], solver: SolverParams | None = None,
                 *, seed: int | Sequence[int] = 0, replicas: int | None = None,
                 initial: np.ndarray | str | dict[str, Any] | None = None):
        N, M = _shape(shape)
        if replicas is not None:
            replicas = check_int("replicas", replicas, lo=1, hi=2 ** 16)
        if replicas is None and not isinstance(model, ModelParams):
            replicas = len(_models(model, None))
        if replicas is None and not isinstance(seed, (int, np.integer)):
            replicas = len(_seeds(seed, len(_listed(seed) or [])))
        self.batched = replicas is not None
        R = replicas or 1
        self.models = _models(model, R)
        self.model = self.models[0]
        solver = _solver(solver if solver is not None else SolverParams())
        self.seeds = _seeds(seed, R)
        spec = _initial.simulation_spec(initial, (N, M), replicas)
        self.shape = (R, N, M)
        self.k = 0
        self.backend = _backend.current()
        self._generation = _backend.generation()
        self._warned: set[str] = set()
        self.plan = LaunchPlan.build(self.backend, R, N, M)
        self._real = self.backend.real
        self._np_real = np.float64 if self.backend.precision == "f64" else np.float32
        self._allocate()
        self.relaxation = Relaxation(self.plan, self._n, self._m, self.model, solver, self.backend.precision)
        self.last_iterations = np.zeros(R, dtype=np.int64)
        if spec is None:
            self.set_heights(initial)
        else:
            start = _initial.heights(spec, (N, M), self.model, self.seeds, self._np_real)
            self.set_heights(start[0] if start.ndim == 3 and not self.batched else start)
            if spec.get("relax", True):
                self.relax()
        self._check_twins()

    @property
    def solver(self) -> SolverParams:
        """The SolverParams of the relaxation; another may be set between relaxations."""
        return self.relaxation.solver

    @solver.setter
    def solver(self, solver: SolverParams) -> None:
        self.relaxation.solver = _solver(solver)
        thickness = getattr(self, "mean_thickness", None)
        if thickness is not None:           # set_heights warns of it for the solver it is made with
            self._say(_resolution_warning(self.solver, float(thickness.max(initial=0.0)), self._np_real))

    def set_layout(self, layout: int, relax: int | None = None, lanes: int | None = None) -> None:
        """Launch the kernels in another loop layout (kernels.lattice; every layout gives
        the same field bit for bit): ``layout`` for the tap and the measures, ``relax`` for
        the relaxation (None: the same) on ``lanes`` lanes (a power of two from 2 that
        divides the rows, or 0; None: as many as divide the rows; none in the ``SITES``
        layout), on which n_T of the rule "nearest" runs too. For tests and benchmarks."""
        self.plan = self.plan.with_layout(self.backend, layout, relax, lanes)
        self.relaxation = Relaxation(self.plan, self._n, self._m, self.model, self.solver, self.backend.precision)

    # ------------------------------------------------------------ allocation
    def _allocate(self):
        R, N, M = self.shape
        real = self._real
        self._n = _backend.ndarray(real, shape=self.shape)
        self._m = _backend.ndarray(real, shape=self.shape)       # second buffer; the scatter's scratch
        self._acc = _backend.ndarray(ti.i64, shape=self.shape)
        # the peak rule (peak_rules) where there is a screening term: its n_T and scratch
        # buffers; the tap reads n_T where the rule computes one, else n itself
        self._peak_rule = PEAK_RULES[self.model.peak_rule] if self.model.screening > 0 else None
        self._screened = self._peak_rule is not None and self._peak_rule.screens
        self._top, self._peak_scratch = (self._peak_rule.allocate(self.shape, real, self.plan.lifted_tap)
                                         if self._screened else (None, ()))
        self._a_eff = _backend.ndarray(real, shape=R)
        self._mean = _backend.ndarray(real, shape=R)
        self._seed = _backend.ndarray(ti.u32, shape=R)
        self._unstable = _backend.ndarray(ti.i32, shape=R)
        self._out = _backend.ndarray(ti.f64, shape=(R, _red.NCOLS))
        self._out_rows = _backend.ndarray(ti.f64, shape=(R, N, _red.NCOLS))
        self._seed.from_numpy(np.asarray(self.seeds, dtype=np.uint32))

    # ------------------------------------------------------------ state
    @property
    def replicas(self) -> int:
        """R, the lattices of the batch (1 for one lattice)."""
        return self.shape[0]

    @property
    def lattice(self) -> tuple[int, int]:
        """(N, M), one lattice's shape."""
        return self.shape[1:]

    @property
    def screened(self) -> bool:
        """Whether the tap reads n_T (``compute_peaks``): a screening term whose peak rule
        computes one."""
        return self._screened

    @property
    def field(self):
        """The device array of n, (R, N, M), for kernels of one's own; a write to it
        bypasses ``set_heights``' checks (and its mass bookkeeping)."""
        return self._n

    def heights(self, replica: int | None = None) -> np.ndarray:
        """A numpy copy of n(x, k): (N, M) for one lattice, (R, N, M) for a batch."""
        if replica is not None:
            return self._n.to_numpy()[check_int("replica", replica, lo=0, hi=self.replicas - 1)]
        a = self._n.to_numpy()
        return a if self.batched else a[0]

    def set_heights(self, heights, mean_thickness=None) -> None:
        """Replace the field. (N, M) sets every replica; (R, N, M) one field each.
        mean_thickness: nbar per replica (None: the mass of ``heights`` over N*M); a
        checkpoint passes the nbar of its run so that a resumed run stays bit-identical."""
        R, N, M = self.shape
        a = np.asarray(heights)
        expected = (R, N, M) if self.batched else (N, M)
        a = check_heights(a, a.shape if a.shape in ((N, M), (R, N, M)) else expected)
        if a.ndim == 2:
            a = np.broadcast_to(a, self.shape)
        given = a
        with np.errstate(over="ignore", under="ignore"):
            a = np.ascontiguousarray(a, dtype=self._np_real)
        if a.dtype != given.dtype:
            self._check_cast(given, a)
        mass = a.astype(np.float64).sum(axis=(1, 2))
        if (mass > MAX_MASS).any():
            raise ValueError(f"heights: total mass {mass.max():.4g} grains exceeds the allowed {MAX_MASS:.4g} "
                             "per replica (the range of the exact fixed-point scatter)")
        nbar = mass / (N * M) if mean_thickness is None else _mean_thickness(mean_thickness, R)
        a_eff = np.array([m.effective_intensity(nb) for m, nb in zip(self.models, nbar)])
        self._check_scales(mass, a_eff)
        self._a_eff_values = a_eff                 # float64, for the hops' check at a tap
        self._hops_watched = _hops_may_pass(self.models, a_eff, self._np_real)
        self._check_hops(a)
        self._say(_resolution_warning(self.solver, float(nbar.max(initial=0.0)), self._np_real))
        self._n.from_numpy(a)
        self.mean_thickness = nbar
        self._mean.from_numpy(self.mean_thickness.astype(self._np_real))
        self._a_eff.from_numpy(a_eff.astype(self._np_real))
        self.initial_mass = mass

    def _check_twins(self) -> None:
        """Warn where two replicas have the same seed, model and initial state: they are one
        run twice, and an ensemble's error bar over the batch comes out too small. The field
        is read only where a seed and a model repeat."""
        firsts: dict[tuple, int] = {}
        pairs = []
        for r, key in enumerate(zip(self.seeds, self.models)):
            if key in firsts:
                pairs.append((firsts[key], r))
            firsts.setdefault(key, r)
        if not pairs:
            return
        h = self._n.to_numpy()
        same = [(a, b) for a, b in pairs if np.array_equal(h[a], h[b])]
        if same:
            a, b = same[0]
            self._say(f"replicas {a} and {b} have the same seed ({self.seeds[a]}), model and initial state"
                      + (f" ({len(same)} such pairs)" if len(same) > 1 else "")
                      + ": they are one run twice, and an ensemble's error bar over them comes out too small; "
                        "give each replica its own seed")

    def _check_scales(self, mass: np.ndarray, a_eff: np.ndarray) -> None:
        """ValueError where a model's numbers pass what the precision holds in the kernels:
        A_eff = A nbar, the screening weight p sin(theta_c), or the relaxation's weights
        beta g^2 of the steepest face a layer of this mass can have (g <= the mass: a
        column holding all of it), which the explicit step's 12 beta g^2 bounds."""
        top = float(np.finfo(self._np_real).max)
        single = self._np_real == np.float32
        name, hint = self._np_real.__name__, "; use precision f64" if single else ""
        for m, grains, intensity in zip(self.models, mass, a_eff):
            if intensity > top:
                raise ValueError(f"tapping_intensity = {m.tapping_intensity:g}: A_eff = A nbar = {intensity:.4g} is "
                                 f"past what {name} holds ({top:.3g}); give a smaller A"
                                 + (" or precision f64" if single else ""))
            if m.screening_weight > top:
                raise ValueError(f"screening = {m.screening:g}: its weight p sin(theta_c) = {m.screening_weight:.3g} "
                                 f"is past what {name} holds ({top:.3g}){hint}, or a smaller screening")
            if 12.0 * m.beta * float(grains) ** 2 > top:
                raise ValueError(f"angle_of_repose = {m.angle_of_repose:g} (beta = 1/tan^2 theta_c = {m.beta:.3g}) "
                                 f"with {float(grains):.3g} grains: the relaxation's weight beta g^2 of a face as "
                                 f"steep as a column of them would pass what {name} holds ({top:.3g}){hint}, or a "
                                 "larger angle_of_repose")

    def _check_cast(self, given: np.ndarray, held: np.ndarray) -> None:
        """Heights given in another type than the precision's: ValueError where a value
        is past what the precision holds, a warning where nonzero values become 0 (the
        grains would be lost unsaid; rounding each value to the precision is not said)."""
        name = self._np_real.__name__
        if not np.isfinite(held).all():
            big = float(np.asarray(given, dtype=np.float64)[~np.isfinite(held)].ravel()[0])
            raise ValueError(f"heights: {big:.4g} is past what {name} holds "
                             f"({float(np.finfo(self._np_real).max):.3g}); use precision f64")
        lost = (held == 0) & (given != 0)
        if lost.any():
            value = float(np.asarray(given[lost], dtype=np.float64).ravel()[0])
            self._say(f"heights: {int(lost.sum())} sites of nonzero height (e.g. {value:.3g}) are 0 in {name}, "
                      f"which holds nothing below {float(np.finfo(self._np_real).smallest_subnormal):.3g}; "
                      "their grains are not in the layer")

    def _say(self, said: str | None) -> None:
        """Warn ``said`` (None: nothing), once a Simulation (from_state sets heights twice),
        naming the caller's line outside the package."""
        if said is not None and said not in self._warned:
            warnings.warn(said, stacklevel=_outside_the_package())
            self._warned.add(said)

    def _check_hops(self, heights: np.ndarray) -> None:
        """Say where the next tap's hops from ``heights`` pass float32's resolution
        (``_hop_warning``), then stop checking; nothing where they cannot (_hops_watched)."""
        if self._hops_watched:
            said = _hop_warning(self.models, self._a_eff_values, heights.reshape(self.replicas, -1), self._np_real)
            if said is not None:
                self._hops_watched = False
                self._say(said)

    # ------------------------------------------------------------ the model
    def peak_heights(self) -> np.ndarray | None:
        """Compute n_T into the device field and return a copy (a copy of n where the peak
        rule's n_T is n itself; None when screening = 0)."""
        if self._peak_rule is None:
            return None
        if not self._screened:
            return self.heights()
        self.compute_peaks()
        a = self._top.to_numpy()
        return a if self.batched else a[0]

    def compute_peaks(self) -> None:
        """n_T of the field into the n_T buffer, by the peak rule's kernels (on the
        relaxation's lifted buffers where the rule and the plan have lanes)."""
        rule = self._peak_rule
        if rule.on_lanes(self.plan.lifted_tap):
            rule.lanes(self._n, self._top, self.relaxation.buffers()[:2], self.model, self.plan)
        else:
            if len(self._peak_scratch) != len(rule.scratch):     # set_layout took the lanes away
                self._peak_scratch = rule.allocate_scratch(self.shape, self._real)
            rule.compute(self._n, self._top, self._peak_scratch, self.model, self.plan)

    def tap(self) -> None:
        """One tap: every site with dv > 0 sends all its grains on random hops."""
        if self._hops_watched:                  # the field read only where the hops may pass
            self._check_hops(self._n.to_numpy())   # float32's resolution (_hops_may_pass)
        if self._screened:
            self.compute_peaks()
        self.k += 1
        self.scatter()

    def scatter(self) -> None:
        """The hops of tap k (n_T computed already)."""
        top = self._top if self._screened else self._n
        _tap.scatter(self._n, top, self._m, self._acc, self._a_eff, self._seed, self._unstable,
                     self.k & 0xFFFFFFFF, self.model.hop_scale, self.model.screening_weight, self._screened,
                     self.plan.layout, self.plan.row_spread, _tap.block_width(self.backend))

    def relax(self) -> int | np.ndarray:
        """Relax until no face slope exceeds s_c + slope_tolerance. Returns the iterations
        (an int, or one per replica); the time it took: ``last_relaxation_time``."""
        self.last_iterations, capped = self.relaxation.relax()
        if capped and self._relaxed_after_all():
            capped = False
        if capped:
            s = self.solver
            warnings.warn(f"relaxation stopped at max_iterations = {s.max_iterations} before every face "
                          f"slope fell below s_c + {s.slope_tolerance:g} (tap k = {self.k})",
                          RelaxationWarning, stacklevel=_outside_the_package())
        return self.last_iterations.copy() if self.batched else int(self.last_iterations[0])

    def _relaxed_after_all(self) -> bool:
        """Whether a relaxation stopped by max_iterations had met the stop rule in its last
        passes, which no check followed (one copy of the field, only then)."""
        from .reference import _steepest
        thr2 = self._np_real(self.relaxation._threshold2())
        return all(_steepest(h) <= thr2 for h in self._n.to_numpy())

    @property
    def last_relaxation_time(self) -> float | np.ndarray:
        """The time the last relaxation took, the sum of its steps' dt (rkl2, rkl1: of their super
        steps' tau) in the time unit that Eq. J's eta (``avalanche_rate``) sets: a float for
        one lattice, one per replica for a batch; 0 before any relaxation."""
        t = self.relaxation.elapsed() / self.model.avalanche_rate
        return t if self.batched else float(t[0])

    def step(self) -> int | np.ndarray:
        """One tap and its relaxation. Returns the relaxation iterations."""
        self.tap()
        return self.relax()

    def set_tap(self, k: int) -> None:
        """Set the tap counter k: the next tap is tap k + 1 and draws that tap's random
        numbers (to continue a run from its field at tap k)."""
        self.k = check_int("k", k, lo=0)

    # ------------------------------------------------------------ measures
    def measure(self) -> dict[str, np.ndarray]:
        """The measures of the current field, one value per replica (always arrays)."""
        _red.measures(self._n, self._mean, self._out_rows, self._out, self.plan.layout, self.plan.row_spread)
        o = _small(self._out)
        mass = o[:, _red.MASS]
        l, V = _ref.heap_size(mass, o[:, _red.SUM_SQ])
        return {"mass": mass, "l": l, "V": V, "max_slope": np.sqrt(o[:, _red.SLOPE2]),
                "peaks": o[:, _red.PEAKS].astype(np.int64), "min": o[:, _red.MIN], "max": o[:, _red.MAX],
                "nonfinite": o[:, _red.NONFINITE].astype(np.int64)}

    def unstable_sites(self) -> np.ndarray:
        """How many sites had dv > 0 in the last tap: an integer array, one a replica."""
        return _small(self._unstable).astype(np.int64)

    def run(self, taps: int, recorders: Iterable[Any] = (), *, progress: Any = None,
            guard: Guard | None = None, stop: Callable[["Simulation", dict], bool] | None = None
            ) -> dict[str, np.ndarray]:
        """Tap and relax ``taps`` times (through ``runloop.run``). Returns the history: one
        record per tap, numpy arrays keyed by measure (``MEASURES``): 1-D for one lattice,
        (taps, R) for a batch.

        recorders  objects with ``initialize(sim)``, ``handle(sim, record)`` (called when
                   ``recorder.due(k)``), ``finalize(sim)`` and optionally ``end(sim)``
                   (the run loop's hooks, ``runloop``): files, frames (see recorders).
        progress   an object with ``update(record)`` and ``close()`` (see recorders).
        guard      Guard(): stop with SimulationError on NaN, negative n or mass drift.
        stop       ``stop(sim, record) -> bool``: end the run early (e.g. saturation).
        """
        from . import runloop
        if guard is not None and not isinstance(guard, Guard):
            raise ValueError(f"guard must be a Guard (Guard(), Guard(mass_drift=1e-6), Guard(enabled=False)) or "
                             f"None, got {guard!r}")
        callbacks = [guard or Guard(), *runloop.check_callbacks(recorders, "recorders")]
        if progress is not None:
            bar = all(callable(getattr(progress, m, None)) for m in ("update", "close"))
            if not (hasattr(progress, "handle") or bar):
                raise ValueError(f"progress must have update(record) and close(), or be a recorder; got {progress!r}")
            callbacks.append(progress if hasattr(progress, "handle") else runloop.ProgressCallback(progress))
        if stop is not None:
            if not callable(stop):
                raise ValueError(f"stop must be a function stop(sim, record) -> bool, got {stop!r}")
            callbacks.append(stop_rule(stop))
        return runloop.run(self, taps, callbacks)

    # ------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, Any]:
        """Everything needed to continue this run exactly (``from_state``): arrays and
        plain values, with the models and the solver as dicts. To keep it in a file, use
        ``recorders.write_checkpoint(path, state)`` and ``read_checkpoint(path)[0]`` (an
        ``np.savez`` of it reads back as arrays that ``from_state`` cannot take)."""
        return {"heights": self._n.to_numpy(), "k": self.k, "seeds": np.asarray(self.seeds, dtype=np.int64),
                "models": [m.to_dict() for m in self.models], "solver": self.solver.to_dict(),
                "batched": self.batched, "precision": self.backend.precision,
                "mean_thickness": self.mean_thickness.copy()}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> "Simulation":
        """A Simulation that continues exactly from ``state`` (``Simulation.state()``, or
        the state of ``recorders.read_checkpoint``). Raises ValueError naming a missing
        or bad entry."""
        if not isinstance(state, dict):
            raise ValueError(f"state must be a dict from Simulation.state(), got {type(state).__name__}")
        missing = [key for key in STATE_KEYS if key not in state]
        if missing:
            raise ValueError(f"state is missing {', '.join(map(repr, missing))}; a state holds "
                             f"{', '.join(STATE_KEYS)} (from Simulation.state() or read_checkpoint)")
        heights = np.asarray(state["heights"])
        if heights.ndim != 3 or 0 in heights.shape:
            raise ValueError(f"state['heights'] has shape {heights.shape}; it must be (R, N, M)")
        try:
            models = [ModelParams(**m) for m in state["models"]]
            solver = SolverParams(**state["solver"])
        except TypeError as e:
            raise ValueError(f"state['models'] or state['solver']: {e}") from None
        if len(models) != heights.shape[0]:
            raise ValueError(f"state['models'] has {len(models)} entries for {heights.shape[0]} replicas")
        seeds = np.asarray(state["seeds"])
        if seeds.shape != (heights.shape[0],) or seeds.dtype.kind not in "iu":
            raise ValueError(f"state['seeds'] = {state['seeds']!r} must hold one integer per replica "
                             f"({heights.shape[0]})")
        batched = bool(state["batched"])
        sim = cls(heights.shape[1:], models if batched else models[0], solver,
                  seed=[int(s) for s in state["seeds"]] if batched else int(state["seeds"][0]),
                  initial=heights if batched else heights[0])
        if "mean_thickness" in state:
            sim.set_heights(heights if batched else heights[0], mean_thickness=state["mean_thickness"])
        sim.k = check_int("state['k']", state["k"], lo=0)
        was = state.get("precision")
        if was is not None and str(was) != sim.backend.precision:
            warnings.warn(f"the state is in {was} and the backend in {sim.backend.precision}: its heights are "
                          f"converted, and the taps from k = {sim.k + 1} on are not those of a run in {was} "
                          f"(th.init(precision={str(was)!r}) continues it as it was)",
                          stacklevel=_outside_the_package())
        return sim


# ---------------------------------------------------------------- a re-initialised backend
def _checked(method):
    """``method``, first checking that Taichi was not re-initialised since the
    Simulation was made (one integer comparison per call; kernels are not touched)."""
    import functools

    @functools.wraps(method)
    def entry(self, *args, **kwargs):
        if self._generation != _backend.generation():
            _backend.check_generation(self._generation)
        return method(self, *args, **kwargs)
    return entry


for _name in ("tap", "relax", "step", "run", "measure", "heights", "set_heights", "state", "peak_heights"):
    setattr(Simulation, _name, _checked(getattr(Simulation, _name)))
del _name
