"""The no-pattern test: whether V grew enough over a run for a pattern to have formed
(rule 4 of the package's docstring, ``detect_pattern``)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .checks import check_curves, check_real
from .fits import WindowRule, analyse, format_g, rule_or_default


@dataclass(frozen=True, repr=False)
class PatternTest:
    """Whether a pattern formed: V grew by at least ``threshold`` over ``reference``.

    pattern    the verdict (for an ensemble: of the ensemble curve)
    growth     late level of V / reference
    reference  V that growth is measured from (the early level unless given)
    late_level V at the end of the run (rule 3)
    threshold  min_growth of the rule
    per_run    for an ensemble: the verdict of each run alone; fraction: how many formed one
    """

    pattern: bool
    growth: float
    reference: float
    late_level: float
    threshold: float
    per_run: np.ndarray | None = None
    fraction: float | None = None

    def __bool__(self) -> bool:
        return bool(self.pattern)

    def __repr__(self) -> str:
        verdict = "pattern" if self.pattern else "no pattern"
        runs = "" if self.per_run is None else f", {int(self.per_run.sum())}/{self.per_run.size} runs formed one"
        return (f"PatternTest({verdict}: V grew by {self.growth:.3g} "
                f"({'>=' if self.pattern else '<'} {self.threshold:g}) from {format_g(self.reference)}{runs})")


def detect_pattern(V: Any, k: Any = None, *, reference: float | None = None,
                   rule: WindowRule | None = None) -> PatternTest:
    """Did a pattern form? True when V at the end of the run (the late level, rule 3)
    is at least ``rule.min_growth`` (2) times ``reference``.

    reference  V to measure growth from: the early level (median of the first log-bins)
               by default; ``n_mean**3`` measures it from the flat layer (l = n_mean),
               a lower bound of V
    V          1-D, or 2-D (runs, taps): the verdict is that of the mean curve, and
               ``per_run``/``fraction`` give each run's own verdict; or a history or
               metrics table with no k (``curves``)
    """
    rule = rule_or_default(rule)
    V2, k = check_curves(V, k, (1, 2), rule.min_taps)
    if reference is not None:
        reference = check_real("reference", reference)
        if reference <= 0:
            raise ValueError(f"reference must be positive, got {reference!r}")
    lnk = np.log(k)

    def one(y):
        a = analyse(y, lnk, rule)
        ref = a.e if reference is None else math.log(reference)
        g = math.exp(a.s - ref)
        return g >= rule.min_growth, g, math.exp(ref), math.exp(a.s)

    pattern, growth, ref, late = one(np.log(V2.mean(axis=0)))
    per_run = fraction = None
    if np.ndim(V) == 2:
        per_run = np.array([one(np.log(v))[0] for v in V2])
        fraction = float(per_run.mean())
    return PatternTest(pattern=bool(pattern), growth=growth, reference=ref, late_level=late,
                       threshold=rule.min_growth, per_run=per_run, fraction=fraction)
