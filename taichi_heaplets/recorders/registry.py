"""Recorder kinds: what a scene's ``[record.<kind>]`` table may say, and the recorder it builds.

A kind is registered, with ``register``, in the module that defines its recorder: its
name, its options (each with its default and its check), whether a scene may give a
list of its tables, and ``build(spec, context) -> Recorder``. ``scene`` parses the
``[record]`` tables through ``kinds()`` and ``parse``; ``runner.build_recorders`` builds
the recorders of a run folder through ``kind(name).build``. A new kind is one module of
this package: ``kinds()`` imports every module here before it answers.

Also here, as both the scene's tables and the kinds' options need them: the checks of
scene values (a string is never a number; file names are plain names). No Taichi here,
nor matplotlib.
"""
from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

from ..params import check_range as _check_range
from .schedule import SCHEDULE_KEYS, Schedule


# ---------------------------------------------------------------- checks of scene values
def number(name: str, value: Any) -> Any:
    """Refuse a string where a number belongs (TOML's "12" is text, not 12)."""
    if isinstance(value, str):
        try:
            float(value)
            hint = " (without quotes)"          # a number written as text: "12"
        except ValueError:
            hint = ""
        raise ValueError(f"{name} = {value!r} is not allowed: it is a string; give a number{hint}")
    return value


def check_range(name: str, value: Any, **limits) -> float:
    """``params.check_range`` for scene values: a number (never a string) in the range."""
    return _check_range(name, number(name, value), **limits)


def boolean(name: str, value: Any) -> bool:
    """``value`` if it is true or false."""
    if not isinstance(value, bool):
        raise ValueError(f"{name} = {value!r} is not allowed; give true or false")
    return value


def string(name: str, value: Any) -> str:
    """``value`` if it is a string."""
    if not isinstance(value, str):
        import datetime
        shown = value.isoformat() if isinstance(value, (datetime.date, datetime.time)) else repr(value)
        raise ValueError(f"{name} = {shown} is not allowed; give a string, in double quotes (\"{shown}\", "
                         "which on a command line is --set 'KEY=\"...\"')")
    return value


def frames_name(file: str) -> str:
    """The folder (under the run folder's frames/) that keeps the frames of the movie
    ``file``: its name with each "." made "_" (coarsening.mp4: frames/coarsening_mp4)."""
    return file.replace(".", "_")


def control_character(c: str) -> bool:
    """A character a TOML basic string must escape and a file name should not hold
    (U+0000-U+001F and U+007F)."""
    return ord(c) < 0x20 or ord(c) == 0x7F


def filename(name: str, value: Any, suffixes: tuple[str, ...] = ()) -> str:
    """A plain file name (no folder, written inside the run folder), ending in one of
    ``suffixes`` when they are given."""
    value = string(name, value)
    p = Path(value)
    if not value or p.is_absolute() or len(p.parts) != 1 or value in (".", ".."):
        raise ValueError(f"{name} = {value!r} is not allowed; give a plain file name (it is written "
                         "inside the run folder)")
    if any(map(control_character, value)):
        raise ValueError(f"{name} = {value!r} is not allowed; give a file name without control characters")
    if suffixes and p.suffix.lower() not in suffixes:
        raise ValueError(f"{name} = {value!r} is not allowed; the name must end in {' or '.join(suffixes)}")
    return value


# ---------------------------------------------------------------- kinds
@dataclass(frozen=True)
class Option:
    """One option of a recorder kind: its default and its check ``(name, value) -> value``,
    which raises ValueError naming the option, the value and what is allowed."""

    default: Any
    check: Callable[[str, Any], Any] | None = None

    def read(self, table: Any, name: str, replicas: int | None) -> Any:
        """The option's value from a scene table (``scene``'s table: ``get``, ``fail``, ...);
        ``replicas``: the scene's batch size (None: one lattice)."""
        return table.get(name, self.default, self.check)


@dataclass(frozen=True)
class RecorderSpec:
    """One recorder of a scene: its kind, schedule and checked options."""

    kind: str
    schedule: Schedule
    options: dict[str, Any] = field(default_factory=dict)

    def to_spec(self) -> dict[str, Any]:
        """The recorder's scene table, every default filled in (an option that is itself a
        group of keys, such as a frame style, spreads its keys into the table)."""
        out = self.schedule.to_spec()
        for key, value in self.options.items():
            out.update(value.to_spec() if hasattr(value, "to_spec") else {key: value})
        return out


@dataclass(frozen=True)
class BuildContext:
    """What the recorders of one run folder are built with.

    directory     the run folder.
    frames        where recorders keep what they encode at the end (movie frames, fields).
    scene         the scene as run (TOML text), stored in snapshots.
    title         the scene's name, for figures.
    start         record the starting state (False for a resumed run).
    extra         a callable returning more run state to store in snapshots (stop rules).
    before_write  callables run before each snapshot (the tables' ``flush``).
    after_write   callables given the tap k of each snapshot once it is on disk.
    progress      progress bars for long work at the end of the run (a movie's encoding):
                  True, False, or None (only when stderr is a terminal), as the run's own.
    """

    directory: Path
    frames: Path
    scene: str = ""
    title: str | None = None
    start: bool = True
    extra: Callable[[], dict] | None = None
    before_write: tuple[Callable[[], None], ...] = ()
    after_write: tuple[Callable[[int], None], ...] = ()
    progress: bool | None = False


@dataclass(frozen=True)
class RecorderKind:
    """A kind of recorder a scene configures as ``[record.<name>]``.

    name      the table's name.
    build     ``build(spec, context) -> Recorder`` (a RecorderSpec, a BuildContext).
    rank      its place among the kinds: in a scene's [record] table, in the scene as
              run and among the recorders built (lower first).
    options   each option's Option (read in this order).
    schedule  the schedule when the table gives none (None: it must give one).
    many      a scene may give a list of these tables ([[record.<name>]]), a recorder each.
    writes    the option that names what it writes in the run folder: no two recorders
              may write the same name.
    pictures  it draws the field: the run also draws metrics.png.
    last      built after every other recorder (and the caller's own), so that it writes
              its tap after all of them: the snapshots, which are checkpoints.
    """

    name: str
    build: Callable[[RecorderSpec, BuildContext], Any]
    rank: int
    options: Mapping[str, Option] = field(default_factory=dict)
    schedule: Schedule | None = None
    many: bool = False
    writes: str | None = None
    pictures: bool = False
    last: bool = False


_KINDS: dict[str, RecorderKind] = {}
_loaded = False


def register(kind: RecorderKind) -> RecorderKind:
    """Add a kind (in the module that defines its recorder); returns it."""
    old = _KINDS.get(kind.name)
    if old is not None and old.build.__module__ != kind.build.__module__:
        raise ValueError(f"recorder kind {kind.name!r} is registered twice ({old.build.__module__}, "
                         f"{kind.build.__module__})")
    _KINDS[kind.name] = kind
    return kind


def kinds() -> tuple[RecorderKind, ...]:
    """Every recorder kind, by rank (metrics first). The first call imports each module
    of this package, so that each registers its kinds."""
    global _loaded
    if not _loaded:
        package = __name__.rpartition(".")[0]
        for module in pkgutil.iter_modules(importlib.import_module(package).__path__):
            importlib.import_module(f"{package}.{module.name}")
        _loaded = True
    return tuple(sorted(_KINDS.values(), key=lambda k: k.rank))


def names() -> tuple[str, ...]:
    """The names of the kinds, by rank."""
    return tuple(k.name for k in kinds())


def kind(name: str) -> RecorderKind:
    """The kind called ``name``; ValueError naming the kinds there are."""
    for k in kinds():
        if k.name == name:
            return k
    raise ValueError(f"recorder kind {name!r} is not allowed; choose one of {', '.join(names())}")


def parse(kind: RecorderKind, table: Any, replicas: int | None) -> RecorderSpec:
    """Check one ``[record.<kind>]`` table (``scene``'s table: ``has``, ``get``, ``data``,
    ``used``, ``fail``, ``done``): its schedule, its options, no other key."""
    if not any(table.has(k) for k in SCHEDULE_KEYS):
        if kind.schedule is None:
            table.fail("needs a schedule: every = K, at = [k1, k2, ...] or geometric = {start = 1, factor = 2}")
        schedule = kind.schedule
    else:
        try:
            geometric = table.data.get("geometric")
            if isinstance(geometric, dict):
                for key, value in geometric.items():
                    number(f"geometric.{key}", value)
            schedule = Schedule.from_spec(table.data)
        except ValueError as e:
            table.fail(str(e))
    table.used.update(SCHEDULE_KEYS)
    options = {name: option.read(table, name, replicas) for name, option in kind.options.items()}
    table.done()
    return RecorderSpec(kind.name, schedule, options)
