"""The metrics table: a CSV row per recorded tap (and per replica for a batch).

Columns: k, [replica,] mass, l, V, max_slope, unstable_fraction, peaks, iterations,
seconds (the record of a tap, ``schema.MEASURES``; see the paper's Eq. for l and
V = l**3). ``Table`` is what every CSV a recorder writes shares: the file is rewritten
atomically at most every ``flush_seconds``, before every checkpoint and at the end of
the run, so it is never half-written, and a resumed run keeps its rows up to its tap.
"""
from __future__ import annotations

import csv
import io
import math
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from ..schema import INTEGER_MEASURES, MEASURES
from .base import Recorder
from .files import write_text
from .registry import RecorderKind, register
from .schedule import Schedule

METRICS_FILE = "metrics.csv"
INTEGER_COLUMNS = (*INTEGER_MEASURES, "replica")


def cell(value) -> str:
    """A real number as a CSV cell: its shortest exact text, or nan."""
    x = float(value)
    if math.isnan(x):
        return "nan"
    return repr(x)


class Table(Recorder):
    """A CSV file of rows whose first column is the tap k, written by a recorder.

    path           the CSV file.
    schedule       when to add rows.
    flush_seconds  rewrite the file at most this often while running.

    Subclasses give ``columns(sim)`` (the header) and ``rows(sim, record)`` (the cells
    of the tap's rows).
    """

    def __init__(self, path, schedule: Schedule, *, flush_seconds: float = 2.0, start: bool = True):
        super().__init__(schedule, start=start)
        self.path = Path(path)
        self.flush_seconds = float(flush_seconds)
        self._lines: list[str] = []
        self._header: str | None = None
        self._dirty = False
        self._last_flush = 0.0
        self._resume_k: int | None = None

    def columns(self, sim) -> list[str]:
        raise NotImplementedError

    def rows(self, sim, record) -> Iterable[list[str]]:
        raise NotImplementedError

    def open(self, sim) -> None:
        self._header = ",".join(self.columns(sim))
        self._last_flush = time.monotonic()
        if self._resume_k is not None and self.path.exists():
            self._lines = self._rows_up_to(self._resume_k)
        else:
            self._lines = []

    def _rows_up_to(self, k: int) -> list[str]:
        text = self.path.read_text(encoding="utf-8").splitlines()
        if not text or text[0] != self._header:
            raise ValueError(f"{self.path}: header {text[:1]} does not match this run's columns {self._header!r}")
        header = text[0].split(",")
        for number, line in enumerate(text[1:], start=2):
            _check_row(self.path, number, line.split(",") if line else [], header)
        return [line for line in text[1:] if line and int(line.split(",", 1)[0]) <= k]

    def handle(self, sim, record) -> None:
        self._lines.extend(",".join(cells) for cells in self.rows(sim, record))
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


class Metrics(Table):
    """Write the measures of each scheduled tap to a CSV file.

    path           the CSV file.
    schedule       when to write a row (default every tap).
    flush_seconds  rewrite the file at most this often while running.
    """

    def __init__(self, path, schedule: Schedule | None = None, *, flush_seconds: float = 2.0,
                 start: bool = True):
        super().__init__(path, schedule or Schedule(every=1), flush_seconds=flush_seconds, start=start)

    def columns(self, sim) -> list[str]:
        cols = list(MEASURES)
        if sim.batched:
            cols.insert(1, "replica")
        return cols

    def rows(self, sim, record) -> Iterable[list[str]]:
        cols = self.columns(sim)
        for r in range(sim.replicas):
            cells = []
            for c in cols:
                if c == "replica":
                    cells.append(str(r))
                elif c in INTEGER_COLUMNS:
                    cells.append(str(int(record[c][r])))
                else:
                    cells.append(cell(record[c][r]))
            yield cells


def _check_row(path, number: int, cells: list[str], header: list[str]) -> None:
    """ValueError naming the file and line where a row of a table is damaged (cut short, or
    a cell that is not a number): a table is written whole, so only a change from outside
    does that, and a resumed run would carry the damage on."""
    width = len(header)
    what = f"has {len(cells)} cells where the header has {width}" if len(cells) != width else None
    if what is None:
        try:
            for name, c in zip(header, cells):
                int(c) if name in INTEGER_COLUMNS else float(c)
        except ValueError:
            what = "holds a cell that is not a number of its column's kind"
    if what is not None:
        raise ValueError(f"{path}: line {number} is damaged: it {what}; restore the file (or remove it, and its "
                         "rows are lost)")


def read_metrics(path) -> dict[str, np.ndarray]:
    """Read a metrics CSV into columns (integers where the column is one)."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(io.StringIO(f.read())))
    if not rows:
        raise ValueError(f"{path}: empty metrics file")
    header, body = rows[0], rows[1:]
    try:            # the cells parsed once; only a damaged table is read again, row by row
        if any(len(row) != len(header) for row in body):
            raise IndexError
        return {name: np.array([int(row[j]) for row in body], dtype=np.int64) if name in INTEGER_COLUMNS
                else np.array([float(row[j]) for row in body]) for j, name in enumerate(header)}
    except (ValueError, IndexError):
        for number, row in enumerate(body, start=2):     # the damaged line, named
            _check_row(path, number, row, header)
        raise


register(RecorderKind(
    "metrics", rank=0, schedule=Schedule(every=1),
    build=lambda spec, context: Metrics(context.directory / METRICS_FILE, spec.schedule, start=context.start)))
