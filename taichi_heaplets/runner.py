"""A run of a scene, written to one folder, that survives interruption.

    RUN_DIR/
      scene.toml       the scene as run (every default filled in, overrides applied)
      run.json         status (running, completed, stopped, interrupted), tap k, backend, times
      run.log          the log of every segment of the run (a start, each resume)
      metrics.csv      the metrics table (when the scene records metrics)
      snapshots/       k0000012.npz: field, k, scene, random state (they are checkpoints)
      checkpoint.npz   the state at the end of the last segment (same format)
      frames/          the movies' frames (colour indices), from which the movies are encoded
      stills/          PNG stills (and panel.png)
      movie.mp4 ...    the movies

Ctrl-C or SIGTERM lets the current tap finish, then writes ``checkpoint.npz`` and the
other files and returns with status "interrupted"; a second signal aborts at once.
``resume_run`` continues from the newest checkpoint or snapshot and gives the same
result as a run that was never interrupted. Every file but the log is written
atomically (a temporary file, then rename).
"""
from __future__ import annotations

import json
import logging
import os
import signal
import socket
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from . import __version__
from .recorders import Metrics, Movie, Progress, Snapshots, Stills
from .recorders.files import write_text
from .recorders.snapshots import checkpoint_tap, list_snapshots, read_checkpoint, write_checkpoint
from .scene import Scene, SceneError, load_scene
from .simulation import Guard, Simulation

log = logging.getLogger("taichi_heaplets")

SCENE_FILE = "scene.toml"
STATUS_FILE = "run.json"
LOG_FILE = "run.log"
CHECKPOINT = "checkpoint.npz"
METRICS = "metrics.csv"
SNAPSHOTS = "snapshots"
FRAMES = "frames"
FOREVER = 10 ** 15          # the tap budget of a run that only a stop rule ends


class RunError(RuntimeError):
    """A run folder that cannot be started or resumed as asked."""


# ---------------------------------------------------------------- stop rules
class Saturation:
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


class WallTime:
    """Stop after ``seconds`` of wall time in this segment of the run (from its start or resume)."""

    reason = "wall_time"

    def __init__(self, seconds: float):
        self.seconds = seconds
        self.t0 = time.monotonic()

    def __call__(self, sim, record) -> bool:
        return time.monotonic() - self.t0 >= self.seconds


class Interrupt:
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
        log.warning("%s received: finishing this tap, then writing a checkpoint (again to abort now)",
                    signal.Signals(signum).name)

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


class StopRules:
    """Any of the rules ends the run; ``reason`` says which did."""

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


# ---------------------------------------------------------------- results
@dataclass
class RunResult:
    directory: Path
    status: str                 # "completed", "stopped", "interrupted"
    reason: str | None          # what stopped it early: "saturation", "wall_time", "interrupted"
    k: int                      # the last tap done
    taps: int                   # taps done in this segment (from the start or resume)
    seconds: float              # wall time of this segment
    outputs: list[str] = field(default_factory=list)
    signum: int | None = None   # the signal that interrupted it

    @property
    def exit_code(self) -> int:
        """0, or 128 + the signal number for an interrupted run (the shell's convention)."""
        return 128 + self.signum if self.signum else 0


# ---------------------------------------------------------------- the run folder
def build_recorders(scene: Scene, directory: Path, *, extra: Any = None, resume_k: int | None = None,
                    extra_recorders: Iterable[Any] = ()) -> list[Any]:
    """The recorders a scene asks for, writing into ``directory`` (metrics first and
    snapshots last, so a snapshot is written after every other recorder has its tap)."""
    text = scene.to_toml()
    start = resume_k is None
    recs: list[Any] = []
    metrics = [Metrics(directory / METRICS, r.schedule, start=start) for r in scene.recorders_of("metrics")]
    recs += metrics
    for r in scene.recorders_of("movie"):
        o = r.options
        recs.append(Movie(directory / o["file"], r.schedule, o["style"], fps=o["fps"], quality=o["quality"],
                          frames_dir=directory / FRAMES / o["file"].replace(".", "_"), start=start))
    for r in scene.recorders_of("stills"):
        recs.append(Stills(directory / r.options["folder"], r.schedule, r.options["style"],
                           panel=r.options["panel"], start=start))
    recs += list(extra_recorders)
    for r in scene.recorders_of("snapshots"):
        recs.append(Snapshots(directory / SNAPSHOTS, r.schedule, scene=text, compress=r.options["compress"],
                              extra=extra, before_write=[m.flush for m in metrics], start=start))
    if resume_k is not None:
        for rec in recs:
            if hasattr(rec, "resume_at"):
                rec.resume_at(resume_k)
    return recs


def read_status(directory) -> dict[str, Any]:
    path = Path(directory) / STATUS_FILE
    if not path.is_file():
        raise RunError(f"{directory} is not a run folder (no {STATUS_FILE})")
    return json.loads(path.read_text(encoding="utf-8"))


def latest_checkpoint(directory) -> tuple[int, Path] | None:
    """(k, path) of the newest checkpoint.npz or snapshot in a run folder, or None."""
    directory = Path(directory)
    found = list_snapshots(directory / SNAPSHOTS)
    if (directory / CHECKPOINT).is_file():
        found.append((checkpoint_tap(directory / CHECKPOINT), directory / CHECKPOINT))
    return max(found, key=lambda kp: (kp[0], kp[1].name == CHECKPOINT)) if found else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _check_not_running(directory: Path, status: dict) -> None:
    if status.get("status") == "running" and status.get("host") == socket.gethostname() \
            and status.get("pid") not in (None, os.getpid()) and _pid_alive(int(status["pid"])):
        raise RunError(f"{directory} is in use by a running process (pid {status['pid']})")


class _Segment:
    """One segment of a run: from a fresh start or a checkpoint to a stop."""

    def __init__(self, scene: Scene, directory: Path, progress: bool | None, extra_recorders: Iterable[Any]):
        self.scene, self.directory = scene, directory
        self.progress = progress if progress is not None else (None if scene.progress == "auto" else scene.progress)
        self.extra_recorders = list(extra_recorders)
        self.t0 = time.monotonic()
        self.status: dict[str, Any] = {}
        self.rewrite_scene = False      # a resume with changes writes scene.toml once the checkpoint fits

    # ------------------------------------------------------------ files
    def write_status(self, **changes) -> None:
        self.status.update(changes, updated=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        write_text(self.directory / STATUS_FILE, json.dumps(self.status, indent=2) + "\n")

    @contextmanager
    def logging_to_file(self):
        handler = logging.FileHandler(self.directory / LOG_FILE, encoding="utf-8")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        handler.setLevel(logging.INFO)
        loggers = [log, logging.getLogger("py.warnings")]
        old_level = log.level
        for lg in loggers:
            lg.addHandler(handler)
        if log.getEffectiveLevel() > logging.INFO:
            log.setLevel(logging.INFO)
        logging.captureWarnings(True)
        try:
            yield
        finally:
            logging.captureWarnings(False)
            for lg in loggers:
                lg.removeHandler(handler)
            log.setLevel(old_level)
            handler.close()

    # ------------------------------------------------------------ running
    def execute(self, resume_from: Path | None) -> RunResult:
        before = dict(self.status)
        try:
            return self._execute(resume_from)
        except RunError:                # refused before any tap: the run stays as it was
            self.status = before
            self.write_status()
            raise
        except KeyboardInterrupt:
            self.write_status(status="interrupted", reason="aborted")
            raise
        except Exception as e:
            self.write_status(status="failed", error=f"{type(e).__name__}: {e}")
            raise

    def _execute(self, resume_from: Path | None) -> RunResult:
        scene = self.scene
        interrupt = Interrupt()
        rules: list[Any] = [interrupt]
        if scene.wall_time is not None:
            rules.append(WallTime(scene.wall_time))
        if scene.saturation is not None:
            rules.append(Saturation(**scene.saturation))
        stops = StopRules(rules)
        with self.logging_to_file(), interrupt.installed():
            be = scene.init_backend()
            self.write_status(backend={"arch": be.arch, "precision": be.precision, "threads": be.threads},
                              pid=os.getpid(), host=socket.gethostname(), status="running")
            if resume_from is None:
                log.info("scene %s: %d x %d, %s replicas, A = %s, seed %d; building the initial state (%s)",
                         scene.name, *scene.shape, scene.replicas or 1,
                         ", ".join(f"{m.tapping_intensity:g}" for m in scene.models), scene.seed,
                         scene.initial["kind"])
                sim = scene.build_simulation()
                resume_k = None
            else:
                sim = self._restore(resume_from, stops)
                resume_k = sim.k
                log.info("resuming scene %s at tap k = %d from %s", scene.name, sim.k, resume_from.name)
            if self.rewrite_scene:
                write_text(self.directory / SCENE_FILE, scene.to_toml())
            k_start = sim.k
            if interrupt.signum is not None and resume_from is None:
                # nothing recorded yet: leave no checkpoint, so a resume starts afresh
                self.write_status(status="interrupted", reason="interrupted", k=0)
                return RunResult(self.directory, "interrupted", "interrupted", 0, 0,
                                 time.monotonic() - self.t0, [], interrupt.signum)
            recorders = build_recorders(scene, self.directory, extra=lambda: {"stops": stops.state()},
                                        resume_k=resume_k, extra_recorders=self.extra_recorders)
            target = scene.taps if scene.taps is not None else FOREVER
            progress = Progress(scene.taps, initial=sim.k, enabled=self.progress, desc=scene.name)
            sim.run(max(0, target - sim.k), recorders, progress=progress, guard=Guard(enabled=scene.guard),
                    stop=stops)
            write_checkpoint(self.directory / CHECKPOINT, sim.state(), scene.to_toml(), {"stops": stops.state()})
            reason = stops.reason
            status = "interrupted" if reason == "interrupted" else ("stopped" if reason else "completed")
            seconds = time.monotonic() - self.t0
            outputs = [o for rec in recorders if hasattr(rec, "outputs") for o in rec.outputs()]
            self.write_status(status=status, reason=reason, k=sim.k, taps=scene.taps,
                              elapsed_s=round(self.status.get("elapsed_s", 0.0) + seconds, 3), outputs=outputs)
            log.info("%s at tap k = %d after %d taps in %.1f s%s", status, sim.k, sim.k - k_start, seconds,
                     f" ({reason})" if reason else "")
            return RunResult(self.directory, status, reason, sim.k, sim.k - k_start, seconds, outputs,
                             interrupt.signum)

    def _restore(self, path: Path, stops: StopRules):
        state, _, extra = read_checkpoint(path)
        if state.get("precision", self.scene.precision) != self.scene.precision:
            raise RunError(f"{path}: the checkpoint is in {state['precision']}, the scene asks for "
                           f"{self.scene.precision}; a run continues in its own precision")
        sim = Simulation.from_state(state)
        if tuple(sim.models) != tuple(self.scene.models) or sim.lattice != self.scene.shape:
            raise RunError(f"{path}: the checkpoint's lattice or model differs from {SCENE_FILE}; "
                           "a resumed run keeps the model it started with")
        stops.load(extra.get("stops", {}))
        return sim


def start_run(scene: Scene, directory, *, force: bool = False, progress: bool | None = None,
              extra_recorders: Iterable[Any] = ()) -> RunResult:
    """Run a scene into a new run folder. ``force`` replaces an earlier run there."""
    directory = Path(directory)
    if directory.exists() and any(directory.iterdir()):
        if not (directory / STATUS_FILE).is_file():
            raise RunError(f"{directory} exists and is not a run folder; choose another output folder")
        if not force:
            status = read_status(directory)
            raise RunError(f"{directory} already holds a run ({status.get('status')} at k = {status.get('k', 0)}); "
                           f"choose another output folder, replace it with --force, or continue it with "
                           f"`heaplets resume {directory}`")
        _check_not_running(directory, read_status(directory))
        import shutil
        shutil.rmtree(directory)
    directory.mkdir(parents=True, exist_ok=True)
    write_text(directory / SCENE_FILE, scene.to_toml())
    segment = _Segment(scene, directory, progress, extra_recorders)
    segment.write_status(version=__version__, scene=scene.name, status="starting", k=0, taps=scene.taps)
    return segment.execute(None)


def resume_run(directory, *, taps: int | None = None, overrides: dict[str, Any] | None = None,
               progress: bool | None = None, extra_recorders: Iterable[Any] = ()) -> RunResult | None:
    """Continue a run folder from its newest checkpoint (or from the start when it has none).
    ``taps`` sets a new total; ``overrides`` may change how it runs (e.g. backend.arch), not
    the model. Returns None when there is nothing left to do."""
    directory = Path(directory)
    status = read_status(directory)
    _check_not_running(directory, status)
    changes = dict(overrides or {})
    if taps is not None:
        changes["run.taps"] = taps
    try:
        scene = load_scene(directory / SCENE_FILE, changes)
    except SceneError as e:
        raise RunError(str(e)) from None
    latest = latest_checkpoint(directory)
    k = latest[0] if latest else 0
    done = status.get("status") == "completed" or (status.get("status") == "stopped"
                                                     and status.get("reason") == "saturation")
    if (scene.taps is not None and k >= scene.taps) or (done and taps is None):
        log.warning("%s: nothing to do: the run is %s at k = %d%s", directory, status.get("status"), k,
                    "" if taps is not None else "; give --taps to continue further")
        return None
    segment = _Segment(scene, directory, progress, extra_recorders)
    segment.status = status
    segment.rewrite_scene = bool(changes)
    return segment.execute(latest[1] if latest else None)
