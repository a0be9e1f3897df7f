"""The recorders' share of the run loop's callback protocol (runloop.py) and what
recorders share.

A recorder has ``initialize(sim)``, ``due(k) -> bool``, ``handle(sim, record)`` and
``finalize(sim)``. ``record`` holds the tap's measures (schema.py: numpy arrays, one
value per replica). Recorders that need the field take it through ``host_state``/``host_field``,
which copy it from the device at most once per tap, however many recorders are due.
"""
from __future__ import annotations

import weakref
from typing import Any

import numpy as np

from ..schema import initial_record  # noqa: F401  (re-exported: recorders.initial_record)
from .schedule import Schedule

_copies: "weakref.WeakKeyDictionary[Any, tuple[int, dict]]" = weakref.WeakKeyDictionary()


def host_state(sim) -> dict[str, Any]:
    """``sim.state()`` (the field copied to the host, k, seeds, ...) for the current tap,
    taken once per tap and shared by every recorder due on it."""
    cached = _copies.get(sim)
    if cached is None or cached[0] != sim.k:
        cached = (sim.k, sim.state())
        _copies[sim] = cached
    return cached[1]


def host_field(sim, replica: int = 0) -> np.ndarray:
    """The (N, M) field of one replica at the current tap (see ``host_state``)."""
    heights = host_state(sim)["heights"]
    if not 0 <= replica < heights.shape[0]:
        raise ValueError(f"replica = {replica} is out of range; allowed: [0, {heights.shape[0] - 1}]")
    return heights[replica]


class Recorder:
    """Base of the recorders: a schedule, and whether to record the starting state.

    start   record the state the run starts from when its tap is on the schedule: the
            run loop hands that record to every recorder whose ``start`` is true, then
            sets it False (a resumed run sets it False: that tap was recorded before).
    """

    def __init__(self, schedule: Schedule, *, start: bool = True):
        if not isinstance(schedule, Schedule):
            raise ValueError(f"schedule must be a Schedule (every, at or geometric), got {schedule!r}")
        self.schedule = schedule
        self.start = start
        self._opened = False

    def due(self, k: int) -> bool:
        return self.schedule.due(k)

    def initialize(self, sim) -> None:
        if not self._opened:        # a second run() with the same recorder continues, it does not restart
            self.open(sim)
            self._opened = True

    def open(self, sim) -> None:
        """Prepare for the first run (files, buffers). Called once, by ``initialize``."""

    def handle(self, sim, record: dict[str, np.ndarray]) -> None:
        raise NotImplementedError

    def finalize(self, sim) -> None:
        """Flush and close; called at the end of every ``run`` (also when it stops early)."""

    def resume_at(self, k: int) -> None:
        """Continue a run from its checkpoint at tap ``k``: keep what was recorded up to
        ``k``, drop anything recorded later (a killed run may have gone past its last
        checkpoint), and do not record tap ``k`` again."""
        self.start = False

    def outputs(self) -> list[str]:
        """What this recorder writes (for logs and summaries)."""
        return []
