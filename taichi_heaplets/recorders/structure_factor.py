"""The structure factor of the field at scheduled taps: ``structure_factor.csv``.

    [record.structure_factor]
    every = 10

Columns: k, replica, q, S, L_S; one row per tap, replica and shell of |q|: the
circularly averaged structure factor S(q) of the field n (``analysis.radial_structure_factor``)
and its length L_S = 2 pi / <q> (``analysis.structure_factor_length``, the same on
every row of a tap and replica; nan for a flat field). The table is written as the
metrics are (``metrics.Table``): atomically, and a resumed run keeps its rows up to
its tap.
"""
from __future__ import annotations

from typing import Iterable

from .. import analysis
from .base import host_state
from .metrics import Table, cell
from .registry import BuildContext, RecorderKind, RecorderSpec, register
from .schedule import Schedule

STRUCTURE_FACTOR_FILE = "structure_factor.csv"
COLUMNS = ("k", "replica", "q", "S", "L_S")


class StructureFactor(Table):
    """Write S(q) and L_S of each replica's field at each scheduled tap to a CSV file.

    path           the CSV file.
    schedule       when to write the rows.
    flush_seconds  rewrite the file at most this often while running.
    """

    def __init__(self, path, schedule: Schedule, *, flush_seconds: float = 2.0, start: bool = True):
        super().__init__(path, schedule, flush_seconds=flush_seconds, start=start)

    def columns(self, sim) -> list[str]:
        return list(COLUMNS)

    def rows(self, sim, record) -> Iterable[list[str]]:
        heights = host_state(sim)["heights"]
        for r, field in enumerate(heights):
            q, S = analysis.radial_structure_factor(field)
            length = cell(analysis.structure_factor_length(field))
            for qb, Sb in zip(q, S):
                yield [str(int(record["k"][r])), str(r), cell(qb), cell(Sb), length]


def _build(spec: RecorderSpec, context: BuildContext) -> StructureFactor:
    return StructureFactor(context.directory / STRUCTURE_FACTOR_FILE, spec.schedule, start=context.start)


register(RecorderKind("structure_factor", _build, rank=40))
