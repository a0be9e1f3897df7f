"""Model and solver parameters: frozen dataclasses, validated on construction.

Names are the paper's words; the symbol of each is given in its docstring.
Every check raises ``ValueError`` naming the parameter, the value and the
allowed range, so a bad scene fails before any work is done.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from .peak_rules import PEAK_RULES

#: the relaxation schemes that take super steps (kernels.rkl)
SUPER_STEP_SCHEMES = ("rkl2", "rkl1")
SCHEMES = ("explicit", *SUPER_STEP_SCHEMES)
#: SolverParams.scheme when none is named (docs/PERFORMANCE.md, "The default scheme")
DEFAULT_SCHEME = "rkl1"
ARCHS = ("auto", "cpu", "gpu", "cuda", "vulkan")     # backend.init's arch (here, so scenes check it without Taichi)
PRECISIONS = ("f32", "f64")
INTENSITY_READINGS = ("figures", "printed")


def _real(name: str, value: Any) -> float:
    if isinstance(value, (bool, str, bytes)):       # "12" is refused here as in a scene file
        raise ValueError(f"{name} must be a real number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def _bound(x: float) -> str:
    """A range's end as text: short where that is the number itself, else every digit (so
    that pi/2 never reads as 1.5708, above the refused 1.5707963267948966)."""
    short = f"{x:g}"
    return short if float(short) == x else repr(float(x))


def check_range(name: str, value: Any, lo: float | None = None, hi: float | None = None,
                lo_open: bool = False, hi_open: bool = False) -> float:
    """Return ``value`` as a float if it lies in the stated range, else raise ValueError."""
    x = _real(name, value)
    bad = (lo is not None and (x < lo or (lo_open and x == lo))) or \
          (hi is not None and (x > hi or (hi_open and x == hi)))
    if bad:
        left = "(" if lo_open else "["
        right = ")" if hi_open or hi is None else "]"      # inf itself is refused as not finite
        lo_s = "-inf" if lo is None else _bound(lo)
        hi_s = "inf" if hi is None else _bound(hi)
        raise ValueError(f"{name} = {value!r} is out of range; allowed: {left}{lo_s}, {hi_s}{right}")
    return x


def check_int(name: str, value: Any, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int,)) and not (
            hasattr(value, "__index__")):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    x = int(value)
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        lo_s = "-inf" if lo is None else str(lo)
        hi_s = "inf" if hi is None else str(hi)
        raise ValueError(f"{name} = {value!r} is out of range; allowed: integers in [{lo_s}, {hi_s}"
                         f"{')' if hi is None else ']'}")
    return x


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"{name} = {value!r} is not allowed; choose one of {', '.join(map(repr, choices))}")
    return value


class _Params:
    """Shared helpers for the parameter dataclasses."""

    def replace(self, **changes):
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = ""):
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}"
                             f"{' in ' + where if where else ''}; allowed: {', '.join(sorted(names))}")
        return cls(**d)


#: a movie's frames per second, (lo, hi], and H.264 quality, [lo, hi] (imageio-ffmpeg's): the
#: ranges of a scene's [record.movie], a Movie recorder and `heaplets movie` alike
MOVIE_FPS_RANGE = (0.0, 120.0)
MOVIE_QUALITY_RANGE = (1.0, 10.0)
#: the smallest angle of repose: beta = 1/tan^2 theta_c = 1e24 there, and the kernels' beta g^2
#: must stay within float32's range (at 1e-18 it overflows and no relaxation ends)
MIN_ANGLE_OF_REPOSE = 1e-12
#: rkl2's largest dt_safety: at 2.5 and 3, 13-21 % and 49-52 % of 180 relaxations of tapped
#: 32 x 32 layers (A = 6, 12, 16.8; float32 and float64; the NumPy twin alike) cycled to
#: max_iterations, their steepest face wandering at 1.2-2x s_c; none did at 2.25 or below
RKL2_MAX_DT_SAFETY = 2.0


@dataclass(frozen=True)
class ModelParams(_Params):
    """Parameters of the Goh & Jacobs model.

    tapping_intensity   A, the dimensionless tap strength (Eq. dv); >= 0.
    hop_scale           xi, with R_max = xi * dv**2 (Eq. R_max); >= 0.
    screening           p, the avalanche screening factor of Eq. mass; >= 0.
    angle_of_repose     theta_c in [1e-12, pi/2) (below it beta = 1/tan^2 theta_c passes what
                        float32 holds); critical slope s_c = tan(theta_c),
                        beta = 1 / tan(theta_c)**2.
    avalanche_rate      eta > 0, the rate of the current J (Eq. J); it sets only the
                        relaxation time unit.
    peak_rule           how n_T, "the altitude of the nearest peak", is found, one of
                        peak_rules.PEAK_RULES: "nearest" (height of the nearest
                        8-neighbour local maximum), "window" (largest n within the square
                        of half-width ``peak_radius``), "ascent" (top reached by steepest
                        ascent) or "none" (n_T = n: no screening term).
    peak_radius         half-width r of the "window" rule; integer >= 1.
    intensity_reading   "figures": dv = A*nbar/n, which reproduces the paper's figures
                        and its transition near A = 18; "printed": dv = A/n as printed.
    """

    tapping_intensity: float
    hop_scale: float = 0.2207
    screening: float = 5.0
    angle_of_repose: float = math.pi / 6
    avalanche_rate: float = 1.0
    peak_rule: str = "nearest"
    peak_radius: int = 1
    intensity_reading: str = "figures"

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "tapping_intensity", check_range("tapping_intensity (A)", self.tapping_intensity, lo=0))
        set_(self, "hop_scale", check_range("hop_scale (xi)", self.hop_scale, lo=0))
        set_(self, "screening", check_range("screening (p)", self.screening, lo=0))
        set_(self, "angle_of_repose", check_range("angle_of_repose (theta_c)", self.angle_of_repose,
                                                  lo=MIN_ANGLE_OF_REPOSE, hi=math.pi / 2, hi_open=True))
        set_(self, "avalanche_rate", check_range("avalanche_rate (eta)", self.avalanche_rate,
                                                 lo=0, lo_open=True))
        check_choice("peak_rule", self.peak_rule, tuple(PEAK_RULES))
        set_(self, "peak_radius", check_int("peak_radius", self.peak_radius, lo=1, hi=1024))
        check_choice("intensity_reading", self.intensity_reading, INTENSITY_READINGS)

    @property
    def critical_slope(self) -> float:
        """s_c = tan(theta_c) = 1/sqrt(beta)."""
        return math.tan(self.angle_of_repose)

    @property
    def beta(self) -> float:
        """beta = 1/tan(theta_c)**2."""
        return 1.0 / math.tan(self.angle_of_repose) ** 2

    def effective_intensity(self, mean_thickness: float) -> float:
        """A_eff, the numerator of dv in the paper's Eq. dv: A*nbar ("figures") or A
        ("printed"), nbar the mean thickness (docs/MODEL.md)."""
        if self.intensity_reading == "figures":
            return self.tapping_intensity * mean_thickness
        return self.tapping_intensity

    @property
    def screening_weight(self) -> float:
        """p sin(theta_c), the weight of the screening term (n_T - n) p sin(theta_c) of
        the paper's Eq. dv."""
        return self.screening * math.sin(self.angle_of_repose)


#: the largest slope_tolerance: past every slope a layer of 2**30 grains can have (and
#: (s_c + tolerance)^2 stays within float32)
MAX_SLOPE_TOLERANCE = 1e12


@dataclass(frozen=True)
class SolverParams(_Params):
    """Numerical settings of the relaxation (the avalanche current J).

    dt_safety           c in eta*dt = c / (4*max(3*beta*s**2 - 1, 2)), s the steepest face
                        of the previous iteration's field; in (0, 3] ((0, 2] for rkl2,
                        RKL2_MAX_DT_SAFETY). Each face also caps
                        its weight eta*(beta*g**2 - 1)*dt at 1/4, so every update is a
                        convex combination of neighbours: n never goes negative and the
                        maximum never rises; with c <= 3 the cap binds only where slopes
                        steepened since s was measured. The error is first order in c.
                        At c = 3 the stiffest mode (a checkerboard far above s_c) is
                        only marginally damped, and in float32, where the weight there
                        rounds to the cap, not at all: the explicit scheme then runs to
                        max_iterations (a checkerboard of 1e4 grains; c = 2.99 relaxes
                        it in 17 passes).
    slope_tolerance     relaxed when no face slope exceeds s_c by more than this; in
                        (0, MAX_SLOPE_TOLERANCE = 1e12].
                        Relaxed heaps are steeper by up to this much (V of a heap is about
                        2 % high at 1e-2, 0.1 % at 1e-3).
    check_interval      iterations between host checks of convergence (each check
                        reads one integer back); >= 1, rounded up to an even number,
                        fused into one launch where every sweep is a loop of its own
                        (GPUs; CPU lattices with odd N that relax a row per thread).
                        It does not apply on CPU SIMD lanes, where launches of two
                        sweeps each check, nor where a replica's iterations run on one
                        CPU thread (in all up to 2^20 sites, 2^16 for odd N; batches of
                        at least as many replicas as threads): a launch runs up to 4096
                        there and every replica stops at its own convergence. Results
                        do not depend on it.
    max_iterations      cap on iterations of one relaxation; a relaxation that hits it
                        warns (RelaxationWarning) and leaves the field where it got to.
    scheme              "rkl1" (the default): super time steps of Runge-Kutta-Legendre
                        stages (kernels.rkl), first-order (RKL1) ones in the near-critical
                        tail, which damp a fast local excess; the same stop rule in about a
                        quarter of the explicit scheme's passes, 2-3x less time a tap, and
                        a smaller error against the dt -> 0 limit (docs/PERFORMANCE.md);
                        "rkl2": the same with second-order (RKL2) tail steps, more passes on
                        flat layers; "explicit": one explicit step per stencil pass, the
                        reference of the accuracy study and of the super steps' tests, and
                        the default before version 0.2 (dt_safety's convex updates: the
                        maximum never rises; a super step keeps n >= 0 by refusing one that
                        would break it). Iterations count stencil passes in all.
    """

    dt_safety: float = 1.0
    slope_tolerance: float = 1e-3
    check_interval: int = 16
    max_iterations: int = 200_000
    scheme: str = DEFAULT_SCHEME

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "dt_safety", check_range("dt_safety", self.dt_safety, lo=0, hi=3, lo_open=True))
        set_(self, "slope_tolerance", check_range("slope_tolerance", self.slope_tolerance,
                                                  lo=0, hi=MAX_SLOPE_TOLERANCE, lo_open=True))
        set_(self, "check_interval", check_int("check_interval", self.check_interval, lo=1, hi=256))
        set_(self, "max_iterations", check_int("max_iterations", self.max_iterations, lo=1))
        check_choice("scheme", self.scheme, SCHEMES)
        if self.scheme == "rkl2" and self.dt_safety > RKL2_MAX_DT_SAFETY:
            raise ValueError(f"dt_safety = {self.dt_safety!r} is out of range for scheme = 'rkl2'; allowed: "
                             f"(0, {RKL2_MAX_DT_SAFETY:g}] (above it its super steps can cycle without meeting the "
                             "stop rule; explicit and rkl1 take up to 3)")


def check_heights(a, shape: tuple[int, ...], name: str = "heights") -> np.ndarray:
    """Validate a height array: real dtype, the given shape, finite, >= 0."""
    a = np.asarray(a)
    if a.dtype.kind not in "fiu" or a.dtype == np.float16:
        raise ValueError(f"{name}: dtype {a.dtype} is not allowed; give float32, float64 or an integer array")
    if a.shape != shape:
        raise ValueError(f"{name}: shape {a.shape} does not match the lattice; expected {shape}")
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a)
        if bad.any():
            idx = tuple(int(x) for x in np.argwhere(bad)[0])
            raise ValueError(f"{name}: {int(bad.sum())} non-finite value(s), first {a[idx].item()!r} at {idx}; "
                             "heights must be finite and >= 0")
    if (a < 0).any():
        idx = tuple(int(x) for x in np.argwhere(a < 0)[0])
        raise ValueError(f"{name}: {int((a < 0).sum())} negative value(s), first {a[idx].item()!r} at {idx}; "
                         "heights must be >= 0")
    return a
