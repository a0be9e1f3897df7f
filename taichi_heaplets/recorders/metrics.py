"""The metrics table: a CSV row per recorded tap (and per replica for a batch).

Columns: k, [replica,] mass, l, V, max_slope, unstable_fraction, peaks, iterations,
seconds (the measures of ``Simulation.run``; see the paper's Eq. for l and V = l**3).
The file is rewritten atomically at most every ``flush_seconds``, before every
checkpoint and at the end of the run, so it is never half-written.
"""
from __future__ import annotations

import csv
import io
import math
import time
from pathlib import Path

import numpy as np

from ..simulation import MEASURES
from .base import Recorder
from .files import write_text
from .schedule import Schedule

INTEGER_COLUMNS = ("k", "replica", "peaks", "iterations")


def _cell(value) -> str:
    x = float(value)
    if math.isnan(x):
        return "nan"
    return repr(x)


class Metrics(Recorder):
    """Write the measures of each scheduled tap to a CSV file.

    path           the CSV file.
    schedule       when to write a row (default every tap).
    flush_seconds  rewrite the file at most this often while running.
    """

    def __init__(self, path, schedule: Schedule | None = None, *, flush_seconds: float = 2.0,
                 start: bool = True):
        super().__init__(schedule or Schedule(every=1), start=start)
        self.path = Path(path)
        self.flush_seconds = float(flush_seconds)
        self._lines: list[str] = []
        self._header: str | None = None
        self._dirty = False
        self._last_flush = 0.0
        self._kept: list[str] | None = None     # rows of a resumed run, read in open()
        self._resume_k: int | None = None

    def _columns(self, sim) -> list[str]:
        cols = list(MEASURES)
        if sim.batched:
            cols.insert(1, "replica")
        return cols

    def open(self, sim) -> None:
        self._header = ",".join(self._columns(sim))
        self._last_flush = time.monotonic()
        if self._resume_k is not None and self.path.exists():
            self._lines = self._rows_up_to(self._resume_k)
        else:
            self._lines = []

    def _rows_up_to(self, k: int) -> list[str]:
        text = self.path.read_text(encoding="utf-8").splitlines()
        if not text or text[0] != self._header:
            raise ValueError(f"{self.path}: header {text[:1]} does not match this run's columns {self._header!r}")
        return [line for line in text[1:] if line and int(line.split(",", 1)[0]) <= k]

    def handle(self, sim, record) -> None:
        cols = self._columns(sim)
        for r in range(sim.replicas):
            cells = []
            for c in cols:
                if c == "replica":
                    cells.append(str(r))
                elif c in INTEGER_COLUMNS:
                    cells.append(str(int(record[c][r])))
                else:
                    cells.append(_cell(record[c][r]))
            self._lines.append(",".join(cells))
        self._dirty = True
        if time.monotonic() - self._last_flush >= self.flush_seconds:
            self.flush()

    def flush(self) -> None:
        """Rewrite the CSV (atomically) if rows were added since the last write."""
        if not self._dirty or self._header is None:
            return
        write_text(self.path, "\n".join([self._header, *self._lines]) + "\n")
        self._dirty = False
        self._last_flush = time.monotonic()

    def finalize(self, sim) -> None:
        self._dirty = self._dirty or not self.path.exists()
        self.flush()

    def resume_at(self, k: int) -> None:
        super().resume_at(k)
        self._resume_k = k
        self._dirty = True     # the file is rewritten without rows past k

    def outputs(self) -> list[str]:
        return [str(self.path)]


def read_metrics(path) -> dict[str, np.ndarray]:
    """Read a metrics CSV into columns (integers where the column is one)."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(io.StringIO(f.read())))
    if not rows:
        raise ValueError(f"{path}: empty metrics file")
    header, body = rows[0], rows[1:]
    out = {}
    for j, name in enumerate(header):
        col = [row[j] for row in body]
        out[name] = np.array([int(x) for x in col], dtype=np.int64) if name in INTEGER_COLUMNS \
            else np.array([float(x) for x in col])
    return out
