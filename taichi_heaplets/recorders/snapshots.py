"""Snapshots: the field at scheduled taps, as ``.npz`` files that double as checkpoints.

Each file holds ``heights`` (R, N, M), ``k``, ``seeds``, the rest of
``Simulation.state()`` (``state_json``), the scene as run (``scene``, TOML text) and the
random state. The random numbers are a counter-based hash of (seed, tap, site, grain),
so the seeds and k are the whole random state: a run continued from a snapshot draws
exactly the numbers the uninterrupted run would have drawn.

``read_checkpoint`` reads every entry in full (the zip's CRC checks each one), so a
truncated, empty or altered file raises ``CheckpointError`` naming it.
``TimedCheckpoints`` writes ``checkpoint.npz`` every so many seconds of wall time, so
that a killed run loses at most that much work.
"""
from __future__ import annotations

import json
import re
import time
import zipfile
import zlib
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .base import Recorder, host_state
from .files import write_npz
from .registry import BuildContext, Option, RecorderKind, RecorderSpec, boolean, register
from .schedule import Schedule, every

SNAPSHOTS_DIR = "snapshots"
RNG = "counter-based: hash(seed, tap k, site, grain); the seeds and k are the whole random state"
_NAME = re.compile(r"^k(\d+)\.npz$")


def snapshot_name(k: int) -> str:
    return f"k{k:07d}.npz"


def write_checkpoint(path, state: dict[str, Any], scene: str = "", extra: dict | None = None,
                     compress: bool = True) -> None:
    """Write ``Simulation.state()`` (plus the scene text and any extra run state) atomically."""
    arrays = {key: value for key, value in state.items() if isinstance(value, np.ndarray)}
    meta = {key: value for key, value in state.items() if not isinstance(value, np.ndarray)}
    write_npz(path, compress=compress, **arrays, k=np.int64(state["k"]),
              state_json=np.array(json.dumps(meta)), scene=np.array(scene), rng=np.array(RNG),
              extra_json=np.array(json.dumps(extra or {})))


class CheckpointError(ValueError):
    """A snapshot or checkpoint that cannot be read (truncated, empty, altered); names the file."""


#: what numpy, zipfile and zlib raise on a damaged or truncated .npz file
DAMAGE = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError, TypeError, AttributeError)
REQUIRED = ("heights", "seeds", "k", "state_json")


def _damaged(path, e: BaseException) -> CheckpointError:
    why = str(e) or type(e).__name__
    if isinstance(e, KeyError):
        why = f"no entry {e}"
    elif isinstance(e, OSError) and e.strerror:
        why = e.strerror
    if Path(path).is_file() and Path(path).stat().st_size == 0:
        why = "the file is empty"
    return CheckpointError(f"{path}: not a readable checkpoint ({why})")


def read_checkpoint(path) -> tuple[dict[str, Any], str, dict]:
    """Read a snapshot or checkpoint: (state for ``Simulation.from_state``, scene text, extra).
    Raises CheckpointError, naming the file, when it is damaged."""
    try:
        with np.load(path, allow_pickle=False) as f:
            missing = [key for key in REQUIRED if key not in f.files]
            if missing:
                raise ValueError(f"no entry {', '.join(map(repr, missing))}")
            entries = {key: f[key] for key in f.files}      # every entry read: each one's CRC is checked
        meta = json.loads(str(entries["state_json"]))
        reserved = {"k", "state_json", "scene", "rng", "extra_json"}
        state = {key: value for key, value in entries.items() if key not in reserved}
        state.update(meta)
        state["k"] = int(entries["k"])
        scene = str(entries["scene"]) if "scene" in entries else ""
        extra = json.loads(str(entries["extra_json"])) if "extra_json" in entries else {}
    except DAMAGE as e:
        raise _damaged(path, e) from None
    if not isinstance(meta, dict) or not isinstance(extra, dict) or np.ndim(state["heights"]) != 3:
        raise CheckpointError(f"{path}: not a readable checkpoint (entries of the wrong kind)")
    return state, scene, extra


def list_snapshots(directory) -> list[tuple[int, Path]]:
    """(k, path) of the snapshots in ``directory``, by k."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    out = []
    for p in directory.iterdir():
        m = _NAME.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def _save(rec, path: Path, sim) -> None:
    """The state of ``sim`` to ``path`` as a Snapshots or TimedCheckpoints recorder ``rec``
    writes it: its ``before_write`` hooks first, its ``after_write`` ones given k after."""
    for hook in rec.before_write:
        hook()
    write_checkpoint(path, host_state(sim), rec.scene, rec.extra() if rec.extra else None, rec.compress)
    for hook in rec.after_write:
        hook(sim.k)


class Snapshots(Recorder):
    """Save the state at scheduled taps into ``directory`` as ``k0000012.npz``.

    scene         the scene text stored in every snapshot.
    extra         a callable returning more run state to store (e.g. stop rules).
    before_write  callables run before each snapshot (e.g. flushing the metrics), so the
                  other files on disk cover at least the snapshot's tap.
    after_write   callables given the tap k of each snapshot once it is on disk.
    """

    def __init__(self, directory, schedule: Schedule, *, scene: str = "", compress: bool = True,
                 extra: Callable[[], dict] | None = None, before_write: Iterable[Callable[[], None]] = (),
                 after_write: Iterable[Callable[[int], None]] = (), start: bool = True):
        super().__init__(schedule, start=start)
        self.directory = Path(directory)
        self.scene = scene
        self.compress = compress
        self.extra = extra
        self.before_write = list(before_write)
        self.after_write = list(after_write)
        self.written: list[Path] = []

    def open(self, sim) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)

    def handle(self, sim, record) -> None:
        path = self.directory / snapshot_name(sim.k)
        _save(self, path, sim)
        self.written.append(path)

    def resume_at(self, k: int) -> None:
        super().resume_at(k)
        for kk, path in list_snapshots(self.directory):
            if kk > k:
                path.unlink()

    def outputs(self) -> list[str]:
        return [str(self.directory)]


def _snapshots(spec: RecorderSpec, context: BuildContext) -> Snapshots:
    return Snapshots(context.directory / SNAPSHOTS_DIR, spec.schedule, scene=context.scene,
                     compress=spec.options["compress"], extra=context.extra, before_write=context.before_write,
                     after_write=context.after_write, start=context.start)


register(RecorderKind("snapshots", _snapshots, rank=10, last=True, options={"compress": Option(True, boolean)}))


class TimedCheckpoints(Recorder):
    """Write the state to ``path`` (``checkpoint.npz``) at the end of the first tap after
    each ``seconds`` of wall time, so that a run killed without warning (``kill -9``,
    a power cut) continues from there; and once more when the taps are over (the run
    loop's ``end``: before any recorder encodes a movie or draws a figure, so a second
    signal then loses no tap). Takes ``scene``, ``extra``, ``before_write`` and
    ``compress`` as Snapshots does; ``after_write``: callables given the tap k of each
    checkpoint once it is on disk; ``clock`` is the time source (``time.monotonic``).
    """

    def __init__(self, path, seconds: float, *, scene: str = "", compress: bool = True,
                 extra: Callable[[], dict] | None = None, before_write: Iterable[Callable[[], None]] = (),
                 after_write: Iterable[Callable[[int], None]] = (), clock: Callable[[], float] = time.monotonic):
        super().__init__(every(1), start=False)
        if not seconds > 0:
            raise ValueError(f"checkpoint_every = {seconds!r} is out of range; allowed: seconds > 0")
        self.path = Path(path)
        self.seconds = float(seconds)
        self.scene, self.compress, self.extra = scene, compress, extra
        self.before_write = list(before_write)
        self.after_write = list(after_write)
        self.clock = clock
        self.last = clock()
        self.count = 0

    def open(self, sim) -> None:
        self.last = self.clock()

    def due(self, k: int) -> bool:
        return self.clock() - self.last >= self.seconds

    def handle(self, sim, record) -> None:
        _save(self, self.path, sim)
        self.count += 1
        self.last = self.clock()

    def end(self, sim) -> None:
        self.handle(sim, None)
