"""The record of a tap: the measures the run loop hands to every callback, and the
columns of metrics.csv and of a sweep's results, defined once. No Taichi here.

A record is a dict of NumPy arrays with one value per replica:

    k                  the tap
    mass               sum n (grains)
    l, V               l = sum n^2 / sum n and V = l^3 (the paper's measures of heap size)
    max_slope          the steepest face slope after the relaxation
    unstable_fraction  the share of sites with dv > 0 in this tap (NaN for the starting state)
    peaks              the local maxima of n
    iterations         the relaxation's passes in this tap
    seconds            the tap's wall time (NaN for the starting state)

A tap's record also carries the guard's measures, which no table writes: ``min``,
``max`` (the extreme heights) and ``nonfinite`` (sites that are NaN or infinite).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

#: The version whose draws a run's fields follow: a hop's direction, range and landing and the
#: initial state, from the same seed (since 0.4 the direction comes from polynomials,
#: docs/MODEL.md). A sweep runs again a stored result of another realisation, and a resume
#: warns of one, rather than mix two realisations unsaid. It changes only with the draws.
REALISATION = "0.4"

MEASURES = ("k", "mass", "l", "V", "max_slope", "unstable_fraction", "peaks", "iterations", "seconds")
INTEGER_MEASURES = ("k", "peaks", "iterations")
GUARD_MEASURES = ("min", "max", "nonfinite")


def tap_record(k: int, measures: Mapping[str, np.ndarray], unstable_sites: np.ndarray, sites: int,
               iterations: np.ndarray, seconds: float) -> dict[str, np.ndarray]:
    """The record of tap ``k`` from ``Simulation.measure()``'s measures, the unstable
    sites per replica (of ``sites`` each), the relaxation's iterations and the wall time."""
    R = len(measures["mass"])
    return {"k": np.full(R, k, dtype=np.int64), "mass": measures["mass"], "l": measures["l"], "V": measures["V"],
            "max_slope": measures["max_slope"],
            "unstable_fraction": np.asarray(unstable_sites, dtype=np.int64) / sites, "peaks": measures["peaks"],
            "iterations": np.asarray(iterations, dtype=np.int64).copy(), "seconds": np.full(R, seconds),
            **{key: measures[key] for key in GUARD_MEASURES}}


def initial_record(sim: Any) -> dict[str, np.ndarray]:
    """The record of the state a run starts from (no tap yet: unstable_fraction and
    seconds are NaN; iterations are those of the last relaxation)."""
    m = sim.measure()
    R = sim.replicas
    nan = np.full(R, np.nan)
    return {"k": np.full(R, sim.k, dtype=np.int64), "mass": m["mass"], "l": m["l"], "V": m["V"],
            "max_slope": m["max_slope"], "unstable_fraction": nan, "peaks": m["peaks"],
            "iterations": np.asarray(sim.last_iterations, dtype=np.int64).copy(), "seconds": nan.copy()}


def stack(rows: Sequence[Mapping[str, np.ndarray]], replicas: int, batched: bool) -> dict[str, np.ndarray]:
    """The history of a run from its records: per measure, (taps, R) for a batch, (taps,)
    for one lattice."""
    out = {}
    for key in MEASURES:
        a = np.stack([r[key] for r in rows]) if rows else np.zeros((0, replicas))
        out[key] = a if batched else a[:, 0]
    return out
