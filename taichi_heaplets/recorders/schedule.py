"""When a recorder acts: one schedule vocabulary shared by every recorder.

    every = K                            taps 0, K, 2K, ...
    at = [5, 10, 20, 30]                 exactly these taps
    geometric = {start = 1, factor = 2}  taps round(start * factor**i): 1, 2, 4, 8, ...
                                         (log-spaced, suited to coarsening)

Keys may be combined; the schedule is then their union. Tap 0 is the state the run
starts from (after the initial relaxation).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Iterator

from ..params import check_int, check_range

SCHEDULE_KEYS = ("every", "at", "geometric")


@dataclass(frozen=True)
class Schedule:
    """A set of taps k >= 0. Build with ``every``, ``at``, ``geometric`` or ``from_spec``."""

    every: int | None = None
    at: tuple[int, ...] = ()
    geometric: tuple[float, float] | None = None    # (start, factor)

    def __post_init__(self):
        if self.every is not None:
            object.__setattr__(self, "every", check_int("every", self.every, lo=1))
        if isinstance(self.at, (str, bytes)) or not hasattr(self.at, "__iter__"):
            raise ValueError(f"at = {self.at!r} is not allowed; give a list of taps, e.g. at = [5, 10, 20]")
        at = tuple(sorted({check_int(f"at[{i}]", k, lo=0) for i, k in enumerate(self.at)}))
        object.__setattr__(self, "at", at)
        if self.geometric is not None:
            start, factor = self.geometric
            object.__setattr__(self, "geometric", (check_range("geometric.start", start, lo=1),
                                                   check_range("geometric.factor", factor, lo=1, lo_open=True)))
        if self.every is None and not self.at and self.geometric is None:
            raise ValueError("a schedule needs at least one of every = K, at = [...], geometric = {start, factor}")

    # ------------------------------------------------------------ queries
    def _geometric_taps(self) -> Iterator[int]:
        start, factor = self.geometric
        last, i = -1, 0
        while True:
            t = math.floor(start * factor ** i + 0.5)
            if t != last:
                yield t
                last = t
            i += 1

    def due(self, k: int) -> bool:
        """Is tap ``k`` on this schedule?"""
        if self.every is not None and k % self.every == 0:
            return True
        if k in self.at:
            return True
        if self.geometric is not None:
            for t in self._geometric_taps():
                if t >= k:
                    return t == k
        return False

    def taps(self, last: int, first: int = 0) -> list[int]:
        """The scheduled taps in [first, last], in order."""
        out: set[int] = set()
        if self.every is not None:
            out.update(range(first + (-first) % self.every, last + 1, self.every))
        out.update(k for k in self.at if first <= k <= last)
        if self.geometric is not None:
            for t in self._geometric_taps():
                if t > last:
                    break
                if t >= first:
                    out.add(t)
        return sorted(out)

    # ------------------------------------------------------------ scene tables
    @classmethod
    def from_spec(cls, table: dict[str, Any]) -> "Schedule":
        """The schedule of a recorder's table (its ``every``/``at``/``geometric`` keys)."""
        geometric = table.get("geometric")
        if geometric is not None:
            if not isinstance(geometric, dict):
                raise ValueError(f"geometric = {geometric!r} is not allowed; give a table, "
                                 "e.g. geometric = {start = 1, factor = 2}")
            unknown = sorted(set(geometric) - {"start", "factor"})
            if unknown:
                raise ValueError(f"geometric: unknown key {unknown[0]!r}; allowed: 'start', 'factor'")
            if "factor" not in geometric:
                raise ValueError("geometric needs factor (> 1), e.g. geometric = {start = 1, factor = 2}")
            geometric = (geometric.get("start", 1), geometric["factor"])
        return cls(every=table.get("every"), at=table.get("at", ()), geometric=geometric)

    def to_spec(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.every is not None:
            out["every"] = self.every
        if self.at:
            out["at"] = list(self.at)
        if self.geometric is not None:
            out["geometric"] = {"start": self.geometric[0], "factor": self.geometric[1]}
        return out

    def __str__(self) -> str:
        return ", ".join(f"{k} = {v}" for k, v in self.to_spec().items())


def every(K: int) -> Schedule:
    """Taps 0, K, 2K, ..."""
    return Schedule(every=K)


def at(*taps) -> Schedule:
    """Exactly the given taps: ``at(5, 10, 20, 30)``, or one list of them, ``at([5, 10, 20])``
    (as a scene's ``at = [...]``)."""
    if len(taps) == 1 and hasattr(taps[0], "__iter__") and not isinstance(taps[0], str):
        taps = tuple(taps[0])
    return Schedule(at=taps)


def geometric(start: float = 1, factor: float = 2) -> Schedule:
    """Log-spaced taps round(start * factor**i)."""
    return Schedule(geometric=(start, factor))
