"""The run loop: tap, relax, measure, and hand each tap's record to the callbacks.

This is the tap loop of every run: ``Simulation.run``, ``runner`` (a run in a
folder), the sweeps and the demos all drive a Simulation through ``run`` here (only
the benchmarks and the accuracy study time ``Simulation.step`` on their own).

Everything the loop drives is a callback with up to six hooks, each optional
(``Callback`` gives the defaults):

    initialize(sim)        once, before the first tap of this run
    due(k) -> bool         whether ``handle`` wants tap k (default: every tap)
    handle(sim, record)    the tap's record (schema.py), when due
    stop(sim, record)      a reason (str) to end the run after this tap, or None
    end(sim)               once when the taps are over (all of them, or a stop's), unless
                           the run failed: every callback's ``end`` before any ``finalize``,
                           so that a run's checkpoint is on disk before its movie is encoded
    finalize(sim)          once at the end, also when the run stops early or fails

Recorders (files, frames), the progress bar, the stop rules (wall time, saturation,
a signal) and the guard are all callbacks; they are called in the order given, so a
guard listed first refuses a bad tap before any recorder writes it. The starting
state's record (tap 0 of a fresh run) is built once and handed to every callback
whose ``start`` is true and that is due at that tap; a resumed run passes
``start=False`` to its recorders, which recorded that tap before.
"""
from __future__ import annotations

import logging
import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Iterable

import numpy as np

from . import schema
from .params import check_int

log = logging.getLogger("taichi_heaplets")


class SimulationError(RuntimeError):
    """The run guard found a NaN, a negative height or a mass drift; names the tap."""


class Callback:
    """The hooks of the run loop, each doing nothing; subclass and override some."""

    def initialize(self, sim) -> None:
        pass

    def due(self, k: int) -> bool:
        return True

    def handle(self, sim, record: dict[str, np.ndarray]) -> None:
        pass

    def stop(self, sim, record: dict[str, np.ndarray]) -> str | None:
        return None

    def end(self, sim) -> None:
        pass

    def finalize(self, sim) -> None:
        pass


def _hook(cb: Any, name: str):
    return getattr(cb, name, None)


#: the hooks a callback may have (each optional, but one at least)
HOOKS = ("initialize", "due", "handle", "stop", "end", "finalize")


def _is_callback(obj: Any) -> bool:
    return any(callable(_hook(obj, h)) for h in HOOKS)


def check_callbacks(callbacks: Iterable[Any], name: str = "callbacks") -> list[Any]:
    """``callbacks`` as a list, each with one of the run loop's hooks at least, else ValueError."""
    one = _is_callback(callbacks)       # a recorder, not a list of them
    if one or not hasattr(callbacks, "__iter__"):
        raise ValueError(f"{name} must be a list of recorders, got {callbacks!r}"
                         + (f"; give [{type(callbacks).__name__}(...)]" if one else ""))
    out = list(callbacks)
    for i, cb in enumerate(out):
        if not _is_callback(cb):
            raise ValueError(f"{name}[{i}] = {cb!r} is not a recorder: it has none of the run loop's hooks "
                             f"({', '.join(HOOKS)})")
    return out


def run(sim, taps: int, callbacks: Iterable[Any] = (), *, start: bool = True) -> dict[str, np.ndarray]:
    """Tap and relax ``sim`` ``taps`` times, driving ``callbacks`` (see the module's
    docstring). ``start``: hand the starting state's record to the callbacks that ask
    for it. Returns the history: per measure (``schema.MEASURES``), (taps, R) arrays
    for a batch, (taps,) for one lattice. A callback's ``stop`` ends the run early."""
    taps = check_int("taps", taps, lo=0)
    callbacks = check_callbacks(callbacks)
    for cb in callbacks:
        if _hook(cb, "initialize"):
            cb.initialize(sim)
    rows: list[dict[str, np.ndarray]] = []
    try:
        first = None
        for cb in callbacks:
            if getattr(cb, "start", False):
                if start and cb.due(sim.k):
                    first = first or schema.initial_record(sim)
                    cb.handle(sim, first)
                cb.start = False
        R, N, M = sim.shape
        for _ in range(taps):
            t0 = time.perf_counter()
            sim.step()          # tap, then relax
            m = sim.measure()
            record = schema.tap_record(sim.k, m, sim.unstable_sites(), N * M, sim.last_iterations,
                                       time.perf_counter() - t0)
            rows.append(record)
            reason = None
            for cb in callbacks:
                if _hook(cb, "handle") and (not _hook(cb, "due") or cb.due(sim.k)):
                    cb.handle(sim, record)
                if _hook(cb, "stop") and reason is None:
                    reason = cb.stop(sim, record)
            if reason:
                break
        for cb in callbacks:
            if _hook(cb, "end"):
                cb.end(sim)
    finally:
        for cb in callbacks:
            if _hook(cb, "finalize"):
                cb.finalize(sim)
    return schema.stack(rows, sim.replicas, sim.batched)


class ProgressCallback(Callback):
    """An object with ``update(record)`` and ``close()`` (a progress bar) as a callback."""

    def __init__(self, progress: Any):
        self.progress = progress
        self._open = True

    def handle(self, sim, record) -> None:
        self.progress.update(record)

    def end(self, sim) -> None:
        self.finalize(sim)          # the taps are over: a finished bar before the work that follows

    def finalize(self, sim) -> None:
        if self._open:              # closed once, at the end or (a failed run) at finalize
            self._open = False
            self.progress.close()


# ---------------------------------------------------------------- the guard
@dataclass
class Guard(Callback):
    """Checks after every tap: heights finite and >= 0, and the relative mass drift
    from the start of the run below ``mass_drift`` (None: by precision, 1e-3 in f32
    and 1e-9 in f64). Raises SimulationError naming the tap and the replica."""

    enabled: bool = True
    mass_drift: float | None = None
    start_mass: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def initialize(self, sim) -> None:
        if self.enabled:
            self.start_mass = sim.measure()["mass"]

    def handle(self, sim, record) -> None:
        if not self.enabled:
            return
        m = record
        limit = self.mass_drift if self.mass_drift is not None else (
            1e-9 if sim.backend.precision == "f64" else 1e-3)
        if (m["nonfinite"] > 0).any():
            r = int(np.argmax(m["nonfinite"] > 0))
            raise SimulationError(f"tap k = {sim.k}: {int(m['nonfinite'][r])} non-finite height(s) in replica {r}")
        if (m["min"] < 0).any():
            r = int(np.argmin(m["min"]))
            raise SimulationError(f"tap k = {sim.k}: negative height {m['min'][r]:.6g} in replica {r}")
        drift = np.abs(m["mass"] - self.start_mass) / np.maximum(self.start_mass, 1e-300)
        if (drift > limit).any():
            r = int(np.argmax(drift))
            raise SimulationError(f"tap k = {sim.k}: relative mass drift {drift[r]:.3g} in replica {r} "
                                  f"exceeds {limit:g}")


# ---------------------------------------------------------------- stop rules
class StopRule(Callback):
    """A callback that only ends runs: ``__call__(sim, record) -> bool`` says whether
    to stop, ``reason`` names why."""

    reason = "stop"

    def __call__(self, sim, record) -> bool:
        raise NotImplementedError

    def stop(self, sim, record) -> str | None:
        return self.reason if self(sim, record) else None


class Saturation(StopRule):
    """Stop when ``measure`` has levelled off: the mean over the last ``window`` taps
    differs from the mean over the ``window`` taps before by less than ``tolerance``
    (relative), in every replica, at a tap past ``after``."""

    reason = "saturation"

    def __init__(self, measure: str = "V", window: int = 20, tolerance: float = 0.01, after: int = 0):
        self.measure, self.window, self.tolerance, self.after = measure, window, tolerance, after
        self.values: list[list[float]] = []

    def __call__(self, sim, record) -> bool:
        self.values.append([float(x) for x in np.atleast_1d(record[self.measure])])
        self.values = self.values[-2 * self.window:]
        if sim.k <= self.after or len(self.values) < 2 * self.window:
            return False
        a = np.asarray(self.values)
        old, new = a[:self.window].mean(axis=0), a[self.window:].mean(axis=0)
        return bool((np.abs(new - old) <= self.tolerance * np.maximum(np.abs(old), 1e-300)).all())

    def state(self) -> dict:
        return {"values": self.values}

    def load(self, state: dict) -> None:
        self.values = [list(v) for v in state.get("values", [])]


class WallTime(StopRule):
    """Stop after ``seconds`` of wall time in this segment of the run (from its start or resume)."""

    reason = "wall_time"

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.t0 = time.monotonic()

    def __call__(self, sim, record) -> bool:
        return time.monotonic() - self.t0 >= self.seconds


class Interrupt(StopRule):
    """Turns SIGINT and SIGTERM into a request to stop after the current tap; a second
    signal raises KeyboardInterrupt at once."""

    reason = "interrupted"

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum, frame):
        if self.signum is not None:
            self.restore()
            raise KeyboardInterrupt
        self.signum = signum
        log.warning("%s received: finishing this tap and writing a checkpoint, then the run's other outputs "
                    "(again to abort at once)", signal.Signals(signum).name)

    @contextmanager
    def installed(self):
        try:
            for s in (signal.SIGINT, signal.SIGTERM):
                self._previous[s] = signal.signal(s, self._handler)
        except ValueError:      # not the main thread: signals stay as they are
            self._previous.clear()
        try:
            yield self
        finally:
            self.restore()

    def restore(self):
        for s, h in self._previous.items():
            signal.signal(s, h)
        self._previous.clear()

    def __call__(self, sim, record) -> bool:
        return self.signum is not None


class StopRules(StopRule):
    """Any of the rules ends the run; ``reason`` says which did (None until one does)."""

    def __init__(self, rules: Iterable[Any]):
        self.rules = list(rules)
        self.reason: str | None = None

    def __call__(self, sim, record) -> bool:
        for rule in self.rules:
            if rule(sim, record):
                self.reason = rule.reason
                return True
        return False

    def state(self) -> dict:
        return {r.reason: r.state() for r in self.rules if hasattr(r, "state")}

    def load(self, state: dict) -> None:
        for r in self.rules:
            if hasattr(r, "load") and r.reason in state:
                r.load(state[r.reason])


class _Predicate(StopRule):
    """A plain function ``stop(sim, record) -> bool`` as a stop rule."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, sim, record) -> bool:
        return bool(self.fn(sim, record))


def stop_rule(rule: Any) -> Any:
    """A stop rule from a StopRule or a plain ``fn(sim, record) -> bool``."""
    return rule if isinstance(rule, StopRule) else _Predicate(rule)
