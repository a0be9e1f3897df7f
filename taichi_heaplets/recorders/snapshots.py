"""Snapshots: the field at scheduled taps, as ``.npz`` files that double as checkpoints.

Each file holds ``heights`` (R, N, M), ``k``, ``seeds``, the rest of
``Simulation.state()`` (``state_json``), the scene as run (``scene``, TOML text) and the
random state. The random numbers are a counter-based hash of (seed, tap, site, grain),
so the seeds and k are the whole random state: a run continued from a snapshot draws
exactly the numbers the uninterrupted run would have drawn.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .base import Recorder, host_state
from .files import write_npz
from .schedule import Schedule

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


def read_checkpoint(path) -> tuple[dict[str, Any], str, dict]:
    """Read a snapshot or checkpoint: (state for ``Simulation.from_state``, scene text, extra)."""
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["state_json"]))
        reserved = {"k", "state_json", "scene", "rng", "extra_json"}
        state = {key: f[key] for key in f.files if key not in reserved}
        state.update(meta)
        state["k"] = int(f["k"])
        scene = str(f["scene"]) if "scene" in f.files else ""
        extra = json.loads(str(f["extra_json"])) if "extra_json" in f.files else {}
    return state, scene, extra


def checkpoint_tap(path) -> int:
    """The tap k of a snapshot or checkpoint (reads only that entry)."""
    with np.load(path, allow_pickle=False) as f:
        return int(f["k"])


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


class Snapshots(Recorder):
    """Save the state at scheduled taps into ``directory`` as ``k0000012.npz``.

    scene         the scene text stored in every snapshot.
    extra         a callable returning more run state to store (e.g. stop rules).
    before_write  callables run before each snapshot (e.g. flushing the metrics), so the
                  other files on disk cover at least the snapshot's tap.
    """

    def __init__(self, directory, schedule: Schedule, *, scene: str = "", compress: bool = True,
                 extra: Callable[[], dict] | None = None, before_write: Iterable[Callable[[], None]] = (),
                 start: bool = True):
        super().__init__(schedule, start=start)
        self.directory = Path(directory)
        self.scene = scene
        self.compress = compress
        self.extra = extra
        self.before_write = list(before_write)
        self.written: list[Path] = []

    def open(self, sim) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)

    def handle(self, sim, record) -> None:
        for hook in self.before_write:
            hook()
        path = self.directory / snapshot_name(sim.k)
        write_checkpoint(path, host_state(sim), self.scene, self.extra() if self.extra else None, self.compress)
        self.written.append(path)

    def resume_at(self, k: int) -> None:
        super().resume_at(k)
        for kk, path in list_snapshots(self.directory):
            if kk > k:
                path.unlink()

    def outputs(self) -> list[str]:
        return [str(self.directory)]
