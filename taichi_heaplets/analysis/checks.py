"""The checks of the analysis functions' inputs: each raises ValueError naming the
argument, the value found (and where, in an array) and what is allowed."""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np


def check_real(name: str, value: Any) -> float:
    """``value`` as a finite float (never a bool)."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def check_integer(name: str, value: Any, lo: int) -> int:
    """``value`` as an int of at least ``lo`` (never a bool)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < lo:
        raise ValueError(f"{name} must be at least {lo}, got {value!r}")
    return int(value)


def _index(idx) -> str:
    idx = tuple(int(i) for i in idx)
    return str(idx[0]) if len(idx) == 1 else str(idx)


def real_array(name: str, a: Any) -> np.ndarray:
    """``a`` as a float64 array: refused where it is complex or boolean, or a masked array
    with values masked (whose masked values np.asarray would read as data)."""
    if isinstance(a, np.ma.MaskedArray) and np.ma.getmaskarray(a).any():
        raise ValueError(f"{name} is a masked array with {int(np.ma.getmaskarray(a).sum())} masked values; "
                         "pass only the values to use (with their k), e.g. the taps before the first masked one")
    try:
        given = np.asarray(a)
        kind = given.dtype.kind
        arr = given.astype(np.float64, copy=False) if kind not in "cb" else None
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of real numbers") from None
    if arr is None:
        raise ValueError(f"{name} must be an array of real numbers, got a {'complex' if kind == 'c' else 'boolean'} "
                         "array")
    return arr


def check_finite(name: str, arr: np.ndarray) -> None:
    """Refuse a NaN or an infinity, naming its index."""
    bad = ~np.isfinite(arr)
    if bad.any():
        at = np.argwhere(bad)[0]
        raise ValueError(f"{name} must be finite; found {float(arr[tuple(at)])!r} at index {_index(at)}")


def _positive(name: str, arr: np.ndarray) -> None:
    bad = arr <= 0
    if bad.any():
        at = np.argwhere(bad)[0]
        raise ValueError(f"{name} must be positive (its logarithm is taken); "
                         f"found {arr[tuple(at)]:g} at index {_index(at)}")


def curves(table: Mapping[str, Any], measure: str = "V") -> tuple[np.ndarray, np.ndarray]:
    """The curves of ``measure`` in a history or a table, as the fits take them: (V, k)
    with V 1-D (taps,) for one lattice or 2-D (runs, taps) for a batch, and k 1-D (taps,).

    ``table`` is ``Simulation.run``'s history (columns (taps,) or (taps, replicas)) or a
    metrics table as ``recorders.read_metrics`` reads metrics.csv (one row a tap, or a
    tap and a replica, tap by tap, with a ``replica`` column). The initial state's row
    (k = 0, which metrics.csv starts with and a log axis cannot hold) is left out."""
    for key in ("k", measure):
        if key not in table:
            raise ValueError(f"the table has no column {key!r}; it has {', '.join(map(str, table)) or 'none'}")
    k, V = real_array("k", table["k"]), real_array(measure, table[measure])
    if k.shape != V.shape:
        raise ValueError(f"the table's k has shape {k.shape} and its {measure} {V.shape}; they must match")
    if "replica" in table and V.ndim == 1:          # metrics.csv of a batch: rows tap by tap, replicas within
        replica = np.asarray(table["replica"])
        R = int(replica.max()) + 1 if replica.size else 1
        if replica.shape != V.shape or V.size % R or (replica.reshape(-1, R) != np.arange(R)).any():
            raise ValueError("the table's rows are not tap by tap with replicas 0, 1, ... within each tap")
        k, V = k.reshape(-1, R), V.reshape(-1, R)
    if V.ndim == 2:                                 # (taps, replicas): one column a replica
        if (k != k[:, :1]).any():
            raise ValueError("the table's replicas were recorded at different taps")
        k, V = k[:, 0], V.T
    elif V.ndim != 1:
        raise ValueError(f"the table's {measure} has shape {V.shape}; give a history or a metrics table")
    keep = k > 0
    return (V[..., keep], k[keep])


def check_curves(V: Any, k: Any, ndim: int | tuple[int, ...], need: int,
                 why: str = " (early_bins + min_bins + late_bins of the rule)") -> tuple[np.ndarray, np.ndarray]:
    """Validate V (1-D, or 2-D runs x taps) and k; return float64 arrays (V as 2-D). V
    may also be a history or a metrics table (``curves``), with k left out."""
    if isinstance(V, Mapping):
        if k is not None:
            raise ValueError("k is taken from the table when V is a history or a table; give no k")
        V, k = curves(V)
    V = real_array("V", V)
    allowed = (ndim,) if isinstance(ndim, int) else ndim
    if V.ndim not in allowed:
        want = " or ".join([{1: "1-D (taps,)", 2: "2-D (runs, taps)"}[d] for d in allowed])
        raise ValueError(f"V must be {want}, got shape {V.shape}")
    V2 = V[None, :] if V.ndim == 1 else V
    if V2.shape[0] < 1:
        raise ValueError(f"V must hold at least one run, got shape {V.shape}")
    T = V2.shape[1]
    if k is not None and V.ndim == 2:
        given = np.asarray(k)
        if given.shape == V.shape and T != V.shape[0] and given.dtype.kind in "iuf" and \
                (given == given[:, :1]).all() and (given[:, 0] != given[0, 0]).any():
            raise ValueError(f"V of shape {V.shape} has the layout of a batched history's k, (taps, runs); give "
                             "history['V'].T (runs, taps), or the history itself with no k")
    if T < need:
        raise ValueError(f"V has {T} taps; at least {need} are needed{why}")
    check_finite("V", V)
    _positive("V", V)
    if k is None:
        k = np.arange(1, T + 1, dtype=np.float64)
    else:
        k = real_array("k", k)
        runs = V2.shape[0]
        if k.ndim == 2 and k.shape in ((T, runs), (runs, T)):    # a batched history's k, one column a run
            check_finite("k", k)
            same = [by_run for by_run, shape in ((k.T, (T, runs)), (k, (runs, T)))
                    if k.shape == shape and (by_run == by_run[:1]).all()]
            if not same:
                raise ValueError(f"k of shape {k.shape} gives the runs different taps; give one 1-D k of {T} taps")
            k = same[0][0]
        if k.ndim != 1 or k.shape[0] != T:
            raise ValueError(f"k must be 1-D with one tap number per sample of V ({T}), got shape {k.shape}")
        check_finite("k", k)
        if k[0] == 0:
            raise ValueError("k must be positive (its logarithm is taken); found 0 at index 0: the initial state "
                             "(metrics.csv's first row) is not a tap of the curve; leave it out, or give the table "
                             "itself with no k")
        _positive("k", k)
        step = np.diff(k)
        if (step <= 0).any():
            i = int(np.argmax(step <= 0)) + 1
            raise ValueError(f"k must be strictly increasing; k[{i}] = {k[i]:g} follows k[{i - 1}] = {k[i - 1]:g}")
    return V2, k


def log_average(V2: np.ndarray, average: str) -> np.ndarray:
    """ln of the ensemble curve: ln <V> ("mean") or <ln V> ("geometric")."""
    if average == "mean":
        return np.log(V2.mean(axis=0))
    if average == "geometric":
        return np.log(V2).mean(axis=0)
    raise ValueError(f"average must be 'mean' or 'geometric', got {average!r}")
