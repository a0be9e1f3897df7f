"""A run of a scene, written to one folder, that survives interruption.

    RUN_DIR/
      scene.toml       the scene as run (every default filled in, overrides applied)
      run.json         status (running, completed, stopped, interrupted, failed), reason, tap k,
                       backend, times, version and realisation (schema.REALISATION; after a
                       resume across realisations, realisation_before); a failure's error
      run.log          the log of every segment of the run (a start, each resume)
      metrics.csv      the metrics table (when the scene records metrics)
      structure_factor.csv  S(q) and L_S at the scheduled taps (when the scene records them)
      snapshots/       k0000012.npz: field, k, scene, random state (they are checkpoints)
      checkpoint.npz   the state at the end of the last segment, and every
                       ``run.checkpoint_every`` seconds (default 60) while it runs (same format)
      frames/          the movies' frames (colour indices), from which the movies are encoded
      stills/          PNG stills (and panel.png)
      metrics.png      V(k), l(k) and the iterations per tap (when the scene records movies or stills)
      movie.mp4 ...    the movies

Ctrl-C or SIGTERM lets the current tap finish, then writes ``checkpoint.npz`` and the
other files and returns with status "interrupted"; a second signal aborts at once.
``resume_run`` continues from the newest readable checkpoint or snapshot (a damaged one
is named and passed over; with none readable it refuses and changes nothing) and gives
the same result as a run that was never interrupted. Every file but the log is written
atomically (a temporary file, then rename); a resume removes the temporary files that a
killed run left.

Before a folder is made or touched, ``start_run`` and ``resume_run`` check what can be
checked: TI_ARCH and the arch (Taichi is started), the memory the scene needs against
the memory available (``taichi_heaplets.memory``; ``allow_large`` overrides), and the
mass of the initial state. While a run goes on, its process holds an exclusive lock
(``flock``) on the folder, so a second run or resume of it is refused at once.

A run that fails records status "failed" with a reason ("disk_full", "os_error" or
"error") and the error; an OSError (a full disk, a folder that cannot be written) is
raised as a RunError that names the file and says how to continue
(``heaplets resume RUN_DIR``).
"""
from __future__ import annotations

import errno
import json
import logging
import os
import re
import shlex
import socket
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from . import __version__
from . import memory as _memory
from .plots import RUN_FIGURE
from .recorders import Progress, registry
from .recorders.files import file_in_the_way, not_a_folder, remove_stray_temporaries, timestamp, write_text
from .recorders.metrics import METRICS_FILE, Metrics, Table
from .recorders.movie import MetricsFigure
from .recorders.registry import BuildContext
from .recorders.snapshots import SNAPSHOTS_DIR, CheckpointError, TimedCheckpoints, list_snapshots, read_checkpoint
from .scene import Scene, SceneError, load_scene, overrides_dict
from .runloop import Guard, Interrupt, Saturation, StopRules, WallTime  # noqa: F401  (runner.Saturation etc.)
from .runloop import check_callbacks, run as run_loop
from .schema import REALISATION
from .simulation import MAX_MASS, STATE_KEYS, Simulation

log = logging.getLogger("taichi_heaplets")

SCENE_FILE = "scene.toml"
#: run.json's status while ``heaplets run --force`` empties the folder
REPLACING = "replacing"
STATUS_FILE = "run.json"
#: the shortest time between two writes of run.json's k as snapshots and checkpoints are saved
#: (each write is made durable with fsync: at every tap of a small lattice it would cost more
#: than the tap); a failure or an abort writes the last one
STATUS_EVERY = 1.0
LOG_FILE = "run.log"
CHECKPOINT = "checkpoint.npz"
METRICS = METRICS_FILE
SNAPSHOTS = SNAPSHOTS_DIR
FRAMES = "frames"
FOREVER = 10 ** 15          # the tap budget of a run that only a stop rule ends


def _written(path: str) -> bool:
    """Whether a recorder's output is there to list: a file, or a folder holding anything
    (a stills folder of a run whose stills all lay past its last tap is empty)."""
    p = Path(path)
    return p.is_file() or (p.is_dir() and any(p.iterdir()))


class RunError(RuntimeError):
    """A run folder that cannot be started or resumed as asked."""


class ResumeRefused(RunError):
    """A resume's ``--taps`` or ``--set`` that it cannot take (a total below the tap
    reached, a key the checkpoint fixes, a value the scene refuses): the command line's
    fault, exit status 2."""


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
        """0, or 128 + the signal number where a signal came (the shell's convention, so that
        a loop of runs in a shell stops), also during the last tap, after which the run is
        completed all the same."""
        return 128 + self.signum if self.signum else 0


# ---------------------------------------------------------------- the run folder
def _tables(recorders) -> list[Callable[[], None]]:
    """What writes each table of ``recorders`` to its file, run before every snapshot and
    checkpoint so that a resumed run finds its rows up to the tap saved: the Tables', and
    that of the metrics table metrics.png keeps where the scene records no metrics."""
    return [r.flush for r in recorders if isinstance(r, (Table, MetricsFigure))]


def build_recorders(scene: Scene, directory: Path, *, extra: Any = None, resume_k: int | None = None,
                    extra_recorders: Iterable[Any] = (), progress: bool | None = False,
                    saved: Callable[[int], None] | None = None) -> list[Any]:
    """The recorders a scene asks for, writing into ``directory``, each built by its kind
    (``recorders.registry``) in the kinds' order: metrics first; then metrics.png when a
    recorder draws the field, and ``extra_recorders``; the ``last`` kinds (snapshots) at
    the end, after every table is flushed, so a snapshot is written after every other
    recorder has its tap. ``saved`` is given the tap k of each snapshot once it is on disk."""
    context = BuildContext(directory, directory / FRAMES, scene=scene.to_toml(), title=scene.name,
                           extra=extra, start=resume_k is None, progress=progress,
                           after_write=(saved,) if saved is not None else ())
    kinds = [(registry.kind(r.kind), r) for r in scene.recorders]
    recs: list[Any] = [kind.build(r, context) for kind, r in kinds if not kind.last]
    if any(kind.pictures for kind, _ in kinds):     # metrics.png, from metrics.csv
        metrics = [rec.path for rec in recs if isinstance(rec, Metrics)]
        recs.append(MetricsFigure(directory / RUN_FIGURE, metrics[0] if metrics else context.frames / METRICS,
                                  keep_table=not metrics, title=scene.name, start=context.start))
    context = replace(context, before_write=tuple(_tables(recs)))
    recs += list(extra_recorders)
    recs += [kind.build(r, context) for kind, r in kinds if kind.last]
    if resume_k is not None:
        for rec in recs:
            if hasattr(rec, "resume_at"):
                rec.resume_at(resume_k)
    return recs


def read_status(directory) -> dict[str, Any]:
    """The run.json of a run folder; RunError naming the file when it is missing or damaged."""
    path = Path(directory) / STATUS_FILE
    wrong = not_a_folder(directory, "a run folder (heaplets run)")
    if wrong:
        raise RunError(wrong)
    if not path.is_file():
        began = ""
        if _only_a_start(Path(directory)):
            what = "a scene.toml" if (Path(directory) / SCENE_FILE).is_file() else "a scene.toml half-written"
            began = f" (it holds only {what}, as a run stopped as it began leaves it: the same `heaplets run` " \
                "starts that run again)"
        raise RunError(f"{directory} is not a run folder (no {STATUS_FILE}){began}")
    try:
        status = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise RunError(f"{path}: not a readable run status ({getattr(e, 'strerror', None) or e}); "
                       "replace the run with `heaplets run --force`") from None
    if not isinstance(status, dict):
        raise RunError(f"{path}: not a readable run status (a JSON object was expected, got "
                       f"{type(status).__name__}); replace the run with `heaplets run --force`")
    return status


def status_or_none(directory) -> dict[str, Any] | None:
    """``read_status``, or None where run.json is missing or cannot be read (for what
    only says what it says)."""
    try:
        return read_status(directory)
    except RunError:
        return None


@dataclass
class Checkpoint:
    """The newest readable checkpoint or snapshot of a run folder, as read."""

    k: int
    path: Path
    data: tuple[dict[str, Any], str, dict]       # read_checkpoint's (state, scene text, extra)
    damaged: list[str]                           # the newer files that could not be read, and why


def find_checkpoint(directory) -> Checkpoint | None:
    """The newest readable checkpoint.npz or snapshot of a run folder (checkpoint.npz
    first at equal k), read in full; None when there is none. Damaged files are passed
    over and listed; RunError when there are files and none of them can be read."""
    directory = Path(directory)
    damaged: list[str] = []
    found: list[tuple[int, bool, Path, Any]] = [(k, False, p, None) for k, p in list_snapshots(directory / SNAPSHOTS)]
    path = directory / CHECKPOINT
    if path.is_file():
        try:
            data = read_checkpoint(path)
            found.append((data[0]["k"], True, path, data))
        except CheckpointError as e:
            damaged.append(str(e))
    for k, _, path, data in sorted(found, key=lambda f: (f[0], f[1]), reverse=True):
        try:
            data = data or read_checkpoint(path)
            if data[0]["k"] != k:
                raise CheckpointError(f"{path}: not a readable checkpoint (it holds tap k = {data[0]['k']}, "
                                      f"its name says {k})")
            missing = [key for key in STATE_KEYS if key not in data[0]]
            if missing:
                raise CheckpointError(f"{path}: not a readable checkpoint (no {', '.join(missing)} in its state)")
        except CheckpointError as e:
            damaged.append(str(e))
            continue
        return Checkpoint(k, path, data, damaged)
    if damaged:
        raise RunError(f"{directory}: no readable checkpoint or snapshot to resume from: {'; '.join(damaged)}; "
                       f"the run folder is left as it was (start it again with `heaplets run --force`)")
    return None


@contextmanager
def folder_lock(directory: Path):
    """Hold an exclusive ``flock`` on the run folder itself (no lock file) while the
    block runs; RunError at once when another process holds it. The lock goes with the
    process, however it ends."""
    import fcntl
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise _in_use(directory) from None
        except OSError as e:     # a file system without locks: go on unguarded
            log.warning("%s: cannot lock the run folder (%s); make sure no other process runs it",
                        directory, e.strerror)
        yield
    finally:
        os.close(fd)


def _in_use(directory: Path) -> RunError:
    """The refusal of a run folder whose lock another process holds, naming it."""
    who = ""
    try:
        status = read_status(directory)
        if status.get("status") == "running" and status.get("pid"):
            who = f" (pid {status['pid']} on {status.get('host', '?')})"
    except RunError:
        pass
    return RunError(f"{directory} is in use by another heaplets process{who}; wait for it to end, "
                    f"or stop it (Ctrl-C or kill) and then `heaplets resume {shlex.quote(str(directory))}`")


def _locked(directory: Path) -> bool:
    """Whether another process holds the run folder's lock (``folder_lock``) now."""
    import fcntl
    try:
        fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)        # and the lock with it, where it was taken


def preflight(scene: Scene, *, allow_large: bool = False, initial: bool = True):
    """Everything that can refuse a scene before its run folder is touched: TI_ARCH, the
    arch (Taichi is started as the scene asks), the memory (``allow_large`` skips that
    check), and, when ``initial``, the mass of the initial state. Returns the Backend."""
    be = scene.init_backend()
    try:
        _memory.check(scene, be, allow_large)
    except _memory.MemoryRefused as e:
        raise RunError(str(e)) from None
    if initial:
        check_initial_mass(scene)
    return be


def check_initial_mass(scene: Scene) -> None:
    """The initial state's grains per replica against what the fixed-point scatter holds."""
    N, M = scene.shape
    kind = scene.initial["kind"]
    if kind == "random":
        mass = 2.5 * N * M         # uniform in [0, 5]: the mean, within a part in sqrt(N M)
    else:
        a = scene.initial_heights()
        mass = float(np.asarray(a, dtype=np.float64).sum(axis=(-2, -1)).max())
    if mass > MAX_MASS:
        where = f"[initial] path = {scene.initial['path']!r} holds" if kind == "file" else \
            f"[initial] kind = {kind!r} gives" if kind != "random" else \
            f"[lattice] size = {N} x {M}: the random initial state (mean 2.5 per site) holds about"
        raise SceneError(f"{scene.source}: {where} {mass:.4g} grains in one replica; allowed: at most "
                         f"{MAX_MASS:.4g} (2**30, the range of the exact fixed-point scatter)")


def _out_of_memory(e: BaseException) -> bool:
    """A MemoryError, or Taichi failing to allocate (host pool or CUDA)."""
    text = str(e).lower()
    return isinstance(e, MemoryError) or (isinstance(e, RuntimeError) and (
        ("allocation" in text and ("memory" in text or "failed" in text)) or "out of memory" in text
        or "out_of_memory" in text))


def _disk_full(e: BaseException) -> bool:
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
            return True
        if "No space left on device" in str(e):
            return True
        e = e.__cause__ or e.__context__
    return False


class _Segment:
    """One segment of a run: from a fresh start or a checkpoint to a stop."""

    def __init__(self, scene: Scene, directory: Path, progress: bool | None, extra_recorders: Iterable[Any]):
        self.scene, self.directory = scene, directory
        self.progress = progress if progress is not None else (None if scene.progress == "auto" else scene.progress)
        self.extra_recorders = list(extra_recorders)
        self.t0 = time.monotonic()
        self.status: dict[str, Any] = {}
        self.rewrite_scene = False      # a resume with changes writes scene.toml once the checkpoint fits
        self.sim: Simulation | None = None
        self.saved_k: int | None = None     # the last tap saved (a snapshot or checkpoint) in this segment
        self.saved_at = -float("inf")       # when run.json last took it
        self.notes: list[tuple[int, str]] = []     # (level, message) of a resume before its segment: run.log too

    # ------------------------------------------------------------ files
    def write_status(self, **changes) -> None:
        self.status.update(changes, updated=timestamp())
        write_text(self.directory / STATUS_FILE, json.dumps(self.status, indent=2) + "\n")

    @contextmanager
    def logging_to_file(self):
        """The package's log into run.log while the run goes on, and the warnings of the
        simulation (RelaxationWarning and the others) into the package's log, so that they
        reach run.log and the console alike, named by their class. Where the package's log
        reaches no console (a script that set up no logging), the first warnings of a class
        are also shown as Python shows warnings. Yields run.log's handler."""
        console = log.hasHandlers()
        handler = logging.FileHandler(self.directory / LOG_FILE, encoding="utf-8")
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        handler.setLevel(logging.INFO)
        old_level = log.level
        log.addHandler(handler)
        if log.getEffectiveLevel() > logging.INFO:
            log.setLevel(logging.INFO)
        try:
            with warnings.catch_warnings():
                warnings.showwarning = _WarningsToLog(None if console else warnings.showwarning)
                yield handler
        finally:
            log.removeHandler(handler)
            log.setLevel(old_level)
            handler.close()

    # ------------------------------------------------------------ running
    def execute(self, resume_from: Checkpoint | None) -> RunResult:
        before = dict(self.status)
        try:
            return self._execute(resume_from)
        except RunError:                # refused before any tap: the run stays as it was
            self.status = before
            self.write_status()
            raise
        except KeyboardInterrupt:
            self.write_status(status="interrupted", reason="aborted", **self._saved())
            raise
        except Exception as e:
            self._failed(e)
            raise

    def _took(self, k: int, *, always: bool = False) -> None:
        """A snapshot (or, ``always``, a checkpoint) of tap k is on disk: run.json's k, at
        every checkpoint (they come every checkpoint_every seconds) and at most every
        STATUS_EVERY seconds for snapshots (each write is fsync'ed)."""
        self.saved_k = k
        if always or time.monotonic() - self.saved_at >= STATUS_EVERY:
            self.write_status(k=k)
            self.saved_at = time.monotonic()

    def _checkpointed(self, k: int) -> None:
        self._took(k, always=True)

    def _saved(self) -> dict[str, int]:
        """run.json's k where this segment saved a tap since run.json last took one."""
        return {} if self.saved_k is None else {"k": self.saved_k}

    def _failed(self, e: Exception) -> None:
        """Record a failure in run.json (best effort: the disk may be full); an OSError
        becomes a RunError that names the file and says how to continue."""
        full = _disk_full(e)
        oom = not full and _out_of_memory(e)
        reason = "disk_full" if full else "out_of_memory" if oom else ("os_error" if isinstance(e, OSError) else "error")
        k = self.sim.k if self.sim is not None else self.status.get("k", 0)
        unwritten = ""
        try:
            self.write_status(status="failed", reason=reason, error=f"{type(e).__name__}: {e}", failed_at_k=k,
                              **self._saved())
        except OSError as e2:
            unwritten = f" ({STATUS_FILE} could not be updated: {e2.strerror or e2})"
        log.info("failed at tap k = %d: %s: %s%s", k, type(e).__name__, e, unwritten)     # run.log; stderr gets the error
        on_disk = self.saved_k if self.saved_k is not None else self.status.get("k", 0)
        lost = "" if on_disk >= k else (f", which goes on from tap {on_disk}, the last state on disk" if on_disk
                                        else ", which starts it afresh (no state on disk yet)")
        if oom:
            raise RunError(f"{self.directory}: out of memory ({type(e).__name__}: {str(e).strip()}); the run stopped "
                           f"at tap k = {k}{unwritten}; the scene needs more memory than this machine gave (see the "
                           f"estimate without --allow-large); continue it with `heaplets resume {shlex.quote(str(self.directory))}` "
                           f"where there is more{lost}") from e
        if full or isinstance(e, OSError):
            named = getattr(e, "filename", None)
            what = ("no space left on device" + ("" if named else f" ({e})")) if full else \
                (getattr(e, "strerror", None) or str(e) if named else str(e))
            where = f" while writing {named}" if named else ""
            fix = "free some space" if full else "fix that"
            raise RunError(f"{self.directory}: {what}{where}; the run stopped at tap k = {k}{unwritten}; {fix}, "
                           f"then continue it with `heaplets resume {shlex.quote(str(self.directory))}`{lost}") from e

    def _execute(self, resume_from: Checkpoint | None) -> RunResult:
        scene = self.scene
        interrupt = Interrupt()
        rules: list[Any] = [interrupt]
        if scene.wall_time is not None:
            rules.append(WallTime(scene.wall_time))
        if scene.saturation is not None:
            rules.append(Saturation(**scene.saturation))
        stops = StopRules(rules)
        notes = [log.makeRecord(log.name, level, __file__, 0, "%s", (message,), None) for level, message in self.notes]
        for note in notes:          # on the console first: run.log may be what cannot be opened
            if log.isEnabledFor(note.levelno):
                log.handle(note)
        with self.logging_to_file() as run_log, interrupt.installed():
            for note in notes:
                run_log.handle(note)
            be = scene.init_backend()
            self.status.pop("error", None)
            self.status.pop("failed_at_k", None)
            self.write_status(backend={"arch": be.arch, "precision": be.precision, "threads": be.threads},
                              pid=os.getpid(), host=socket.gethostname(), status="running", reason=None)
            log.info("backend: arch=%s (asked %s), precision=%s, threads=%s%s", be.arch, scene.arch, be.precision,
                     be.threads or "all", f"; arch 'auto' runs on the CPU: {be.fallback}" if be.fallback else "")
            if resume_from is None:
                R = scene.replicas or 1
                log.info("scene %s: %d x %d, %d replica%s, A = %s, seed %d; building the initial state (%s)",
                         scene.name, *scene.shape, R, "" if R == 1 else "s",
                         ", ".join(f"{m.tapping_intensity:g}" for m in scene.models), scene.seed,
                         scene.initial["kind"])
                sim = scene.build_simulation()
                resume_k = None
            else:
                sim = self._restore(resume_from, stops)
                self.write_status(k=sim.k)      # an older checkpoint than run.json said, where one was damaged
                resume_k = sim.k
                log.info("resuming scene %s at tap k = %d from %s", scene.name, sim.k,
                         resume_from.path.relative_to(self.directory))
            self.sim = sim
            if self.status.get("realisation") != REALISATION:     # a resume of a run of other draws
                self._redrawn(resume_from is not None)
            if self.rewrite_scene:
                write_text(self.directory / SCENE_FILE, scene.to_toml())
            k_start = sim.k
            if interrupt.signum is not None and resume_from is None:
                # nothing recorded yet: leave no checkpoint, so a resume starts afresh
                self.write_status(status="interrupted", reason="interrupted", k=0)
                return RunResult(self.directory, "interrupted", "interrupted", 0, 0,
                                 time.monotonic() - self.t0, [], interrupt.signum)
            recorders = build_recorders(scene, self.directory, extra=lambda: {"stops": stops.state()},
                                        resume_k=resume_k, extra_recorders=self.extra_recorders,
                                        progress=self.progress, saved=self._took)
            recorders.append(TimedCheckpoints(     # last: every other recorder has its tap on disk first
                self.directory / CHECKPOINT, scene.checkpoint_every, scene=scene.to_toml(),
                extra=lambda: {"stops": stops.state()},
                before_write=_tables(recorders), after_write=[self._checkpointed]))
            target = scene.taps if scene.taps is not None else FOREVER
            progress = Progress(scene.taps, initial=sim.k, enabled=self.progress, desc=scene.name)
            # the checkpoints' end writes the last one, before the other recorders finalize
            run_loop(sim, max(0, target - sim.k), [Guard(enabled=scene.guard), *recorders, progress, stops])
            reason = stops.reason
            if reason == "interrupted" and sim.k >= target:
                reason = None           # the signal came during the last tap: nothing is left to do
            status = "interrupted" if reason == "interrupted" else ("stopped" if reason else "completed")
            seconds = time.monotonic() - self.t0
            outputs = [o for rec in recorders if hasattr(rec, "outputs") for o in rec.outputs() if _written(o)]
            self.write_status(status=status, reason=reason, k=sim.k, taps=scene.taps,
                              elapsed_s=round(self.status.get("elapsed_s", 0.0) + seconds, 3), outputs=outputs)
            log.info("%s at tap k = %d after %d tap%s in %.1f s%s", status, sim.k, sim.k - k_start,
                     "" if sim.k - k_start == 1 else "s", seconds,
                     f" ({reason})" if reason else "")
            return RunResult(self.directory, status, reason, sim.k, sim.k - k_start, seconds, outputs,
                             interrupt.signum)

    def _redrawn(self, resumed: bool) -> None:
        """A resume of a run that another realisation ran so far: from a checkpoint it says
        from which tap on the draws are this version's, and run.json keeps both; from the
        start, the whole run is this version's."""
        if not resumed:
            self.status.pop("realisation_before", None)
        else:
            k, version = self.sim.k, self.status.get("version", "?")
            log.warning("%s was started by taichi_heaplets %s, which draws another realisation: the taps from k = %d "
                        "on follow this version's draws (realisation %s), not those an uninterrupted run of %s takes",
                        self.directory, version, k + 1, REALISATION, version)
            earlier = self.status.get("realisation_before")
            mine = f"{self.status.get('realisation') or 'version ' + version} to k = {k}"
            self.status["realisation_before"] = f"{earlier}; {mine}" if earlier else mine
        self.write_status(realisation=REALISATION)

    def _restore(self, found: Checkpoint, stops: StopRules):
        path = found.path
        state, _, extra = found.data
        if state.get("precision", self.scene.precision) != self.scene.precision:
            raise RunError(f"{path}: the checkpoint is in {state['precision']}, the scene asks for "
                           f"{self.scene.precision}; a run continues in its own precision")
        try:
            sim = Simulation.from_state(state)
        except ValueError as e:
            raise RunError(f"{path}: not a readable checkpoint ({e})") from None
        if tuple(sim.models) != tuple(self.scene.models) or sim.lattice != self.scene.shape:
            raise RunError(f"{path}: the checkpoint's lattice or model differs from {SCENE_FILE}; "
                           "a resumed run keeps the model it started with")
        if sim.solver != self.scene.solver:     # --set solver.KEY: the relaxation goes on as asked
            log.info("the relaxation goes on with %s (the checkpoint's: %s)", self.scene.solver, sim.solver)
            sim.solver = self.scene.solver
        stops.load(extra.get("stops", {}))
        return sim


class _WarningsToLog:
    """``warnings.showwarning`` during a run: each warning into the package's log, named
    by its class; after the first ``SHOWN`` of a class, the rest at INFO (run.log, and the
    console with -v), so that a run of many cut-short relaxations does not fill the screen."""

    SHOWN = 3

    def __init__(self, show=None):
        self.seen: dict[str, int] = {}
        self.show = show            # Python's own showwarning, where the log reaches no console

    def __call__(self, message, category, filename, lineno, file=None, line=None) -> None:
        name = category.__name__
        n = self.seen[name] = self.seen.get(name, 0) + 1
        if n <= self.SHOWN and self.show is not None:
            self.show(message, category, filename, lineno, file, line)
        if n < self.SHOWN:
            log.warning("%s: %s", name, message)
        elif n == self.SHOWN:
            log.warning("%s: %s (any later ones go to run.log only)", name, message)
        else:
            log.info("%s: %s", name, message)


#: the temporary files of scene.toml's and run.json's atomic writes (recorders.files.atomic_path)
_STARTED = re.compile(r"^\.(scene\.tmp\d+\.toml|run\.tmp\d+\.json)$")


def _only_a_start(directory: Path, scene_text: str | None = None) -> bool:
    """Whether ``directory`` holds nothing but what a run writes before its run.json: the
    temporary files of an atomic write and a scene.toml, which must be ``scene_text``
    byte for byte where that is given (the same run again; a user's own scene.toml in a
    folder is never taken): a run killed as it began."""
    entries = list(directory.iterdir()) if directory.is_dir() else []

    def written(p: Path) -> bool:
        if p.name == SCENE_FILE:
            return scene_text is None or p.read_bytes() == scene_text.encode("utf-8")
        return bool(_STARTED.match(p.name))
    return bool(entries) and not (directory / STATUS_FILE).exists() and all(p.is_file() and written(p)
                                                                             for p in entries)


def _killed(status: dict[str, Any]) -> bool:
    """Whether the run of a run.json that says it runs on this host is gone: its process
    no longer exists (a run on another host, or without a pid, is never said to be)."""
    pid = status.get("pid")
    if not isinstance(pid, int) or pid <= 0 or status.get("host") != socket.gethostname():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:
        return False
    return False


def _occupied(directory: Path, force: bool, scene_text: str | None = None) -> bool:
    """Whether ``directory`` holds an earlier run to replace (RunError unless ``force``);
    a folder left by this run killed as it began (``_only_a_start``) is replaced as well."""
    if directory.exists() and not directory.is_dir():
        raise RunError(f"{directory} exists and is not a folder; choose another output folder")
    if not directory.exists() or not any(directory.iterdir()):
        return False
    if scene_text is not None and _only_a_start(directory, scene_text):
        return True
    if not (directory / STATUS_FILE).is_file():
        raise RunError(f"{directory} exists and is not a run folder; choose another output folder")
    if not force:
        status = read_status(directory)
        if status.get("status") == REPLACING:
            raise RunError(f"{directory}: a replacement of its run (heaplets run --force) stopped part way, and its "
                           "files are gone in part; give --force again to replace it")
        said = f"{status.get('status')} at k = {status.get('k', 0)}"
        if status.get("status") == "running" and _killed(status):
            said = f"its run.json says {said}, but its process {status['pid']} has gone: it was stopped without ending"
        raise RunError(f"{directory} already holds a run ({said}); choose another output folder, replace it with "
                       f"--force, or continue it with `heaplets resume {shlex.quote(str(directory))}`")
    return True


def _unwritable(directory: Path, e: OSError) -> RunError:
    """The error of a run folder that cannot be made or written, naming the file (where it
    is not the folder itself)."""
    name = getattr(e, "filename", None)
    named = f" ({name})" if name and Path(name) != directory else ""
    return RunError(f"{directory}: cannot make the run folder there: {e.strerror or e}{named}; choose another "
                    "output folder")


def _clear(directory: Path) -> None:
    """Empty a run folder to replace its run: run.json first says "replacing", so that a
    folder left half cleared by a kill never claims to hold the run it held (a resume
    refuses it; ``heaplets run --force`` clears it again)."""
    import shutil
    if (directory / STATUS_FILE).is_file():
        write_text(directory / STATUS_FILE, json.dumps({"status": REPLACING}) + "\n")
    for p in list(directory.iterdir()):
        if p.name != STATUS_FILE:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    (directory / STATUS_FILE).unlink(missing_ok=True)


def _make_folder(directory: Path) -> None:
    """Make the run folder and the folders above it that are missing; where that fails,
    remove those this call made (a name too long for the file system left an empty runs/)."""
    missing = []
    above = directory
    while not above.exists() and above != above.parent:
        missing.append(above)
        above = above.parent
    made = []
    try:
        for folder in reversed(missing):
            try:
                folder.mkdir()
            except FileExistsError:     # made meanwhile (another run), or reached through '..'
                if not folder.is_dir():
                    raise
                continue
            made.append(folder)
    except OSError:
        for folder in reversed(made):
            try:
                folder.rmdir()
            except OSError:
                pass
        raise


def start_run(scene: Scene, directory, *, force: bool = False, progress: bool | None = None,
              extra_recorders: Iterable[Any] = (), allow_large: bool = False) -> RunResult:
    """Run a scene into a new run folder. ``force`` replaces an earlier run there;
    ``allow_large`` runs a scene that needs more memory than is available. Taichi is
    started as the scene's [backend] says (``Scene.init_backend``): where that differs
    from the backend in use, the Simulations made before end (``BackendResetError``) and
    the scene's backend stays in use after."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a Scene (scene.load_scene(path) reads one), got {scene!r}")
    extra_recorders = check_callbacks(extra_recorders, "extra_recorders")
    directory = Path(directory)
    blocked = file_in_the_way(directory)
    if blocked is not None:
        raise RunError(f"{directory}: cannot make the run folder there: {blocked} is a file, not a folder")
    scene_text = scene.to_toml()
    if directory.is_dir() and _locked(directory):     # a run going on there: say so, whatever run.json says
        raise _in_use(directory)
    _occupied(directory, force, scene_text)
    preflight(scene, allow_large=allow_large)
    try:
        _make_folder(directory)
    except OSError as e:
        raise _unwritable(directory, e) from None
    with folder_lock(directory):
        try:
            if _occupied(directory, force, scene_text):     # again, now that no other process can start here
                _clear(directory)
            write_text(directory / SCENE_FILE, scene_text)
        except OSError as e:
            raise _unwritable(directory, e) from None
        segment = _Segment(scene, directory, progress, extra_recorders)
        segment.write_status(version=__version__, realisation=REALISATION, scene=scene.name, status="starting", k=0,
                             taps=scene.taps)
        return segment.execute(None)


#: what a resume from a checkpoint cannot change, for the checkpoint holds its state: the
#: scene's tables and keys, each with the part of the Scene it sets
KEPT_ON_RESUME = {"model": "models", "lattice": "shape", "initial": "initial", "run.seed": "seed",
                  "backend.precision": "precision"}


def _check_kept(scene: Scene, kept: Scene, changes: dict[str, Any]) -> None:
    """ResumeRefused where the overrides ``changes`` move what the checkpoint fixes
    (KEPT_ON_RESUME), naming the --set keys that do (``run = {seed = 5}`` included)."""
    moved = [key for key, part in KEPT_ON_RESUME.items() if getattr(scene, part) != getattr(kept, part)]
    if not moved:
        return
    given = [k for k in changes if any(k == m or k.startswith(m + ".") or m.startswith(k + ".") for m in moved)]
    raise ResumeRefused(f"--set {', '.join(given or changes)}: a resumed run keeps the [model], [lattice] and "
                        "[initial] tables, the seed and the precision it started with (its checkpoint holds their "
                        "state); start a new run (heaplets run) to change them")


def resume_run(directory, *, taps: int | None = None, overrides=None,
               progress: bool | None = None, extra_recorders: Iterable[Any] = (),
               allow_large: bool = False) -> RunResult | None:
    """Continue a run folder from its newest readable checkpoint (or from the start when it
    has none). ``taps`` sets a new total; ``overrides`` (a dict of dotted keys or KEY=VALUE
    strings, as for ``scene.load_scene``) may change how it runs, e.g. backend.arch, or
    solver.* from the checkpoint on; from a checkpoint not what it holds
    (``KEPT_ON_RESUME``: ResumeRefused); ``allow_large`` as for ``start_run``. Returns None
    when there is nothing left to do."""
    extra_recorders = check_callbacks(extra_recorders, "extra_recorders")
    directory = Path(directory)
    read_status(directory)
    with folder_lock(directory):
        status = read_status(directory)
        if status.get("status") == REPLACING:
            raise RunError(f"{directory}: its run was being replaced (heaplets run --force) when that stopped, and "
                           "its files are gone in part; start the new run again with `heaplets run --force`")
        try:
            changes = overrides_dict(overrides)
        except SceneError as e:
            raise ResumeRefused(str(e)) from None
        if taps is not None:
            changes["run.taps"] = taps
        taps = changes.get("run.taps")          # --set run.taps=N is --taps N
        latest = find_checkpoint(directory)
        try:        # from a checkpoint, the initial state's file is no longer needed
            scene = load_scene(directory / SCENE_FILE, changes, read_initial=latest is None, warn=False)
        except SceneError as e:
            try:                        # the scene as it was reads: the options are at fault
                load_scene(directory / SCENE_FILE, warn=False, read_initial=latest is None)
            except SceneError:
                raise RunError(str(e)) from None
            raise ResumeRefused(str(e)) from None
        if latest is not None and changes:
            _check_kept(scene, load_scene(directory / SCENE_FILE, warn=False, read_initial=False), changes)
        k = latest.k if latest else 0
        done = status.get("status") == "completed" or (status.get("status") == "stopped"
                                                         and status.get("reason") == "saturation")
        if taps is not None and taps < k:   # (of a run that ended at k, a total of k does nothing, and says so)
            raise ResumeRefused(f"--taps {taps}: the run has reached k = {k}, and the taps are a new total (not the "
                                f"taps to add); give {k + 1 if done else k} or more")
        # a run whose last checkpoint is at its last tap but that did not end well (a second
        # signal, a kill or a failure while its movie and figures were written) resumes for
        # no taps, which writes them
        tapped = scene.taps is not None and k >= scene.taps
        unwritten = tapped and status.get("status") in ("interrupted", "running", "failed")
        saturated = status.get("status") == "stopped" and status.get("reason") == "saturation"
        if (tapped and not unwritten) or (done and taps is None):
            hint = "" if taps is not None else "; give --taps to continue further"
            if saturated and taps is None:
                hint = ("; give --taps N to continue further, with --set run.saturation.after=N (the rule that "
                        "stopped it would stop it again at the next tap)")
            log.warning("%s: nothing to do: the run is %s at k = %d%s", directory, status.get("status"), k, hint)
            return None
        if saturated and taps is not None and scene.saturation is not None \
                and scene.saturation.get("after", 0) <= k < taps - 1:      # it can stop the run at k + 1
            log.warning("%s stopped by saturation at k = %d, and its rule stops it again at the next tap; "
                        "--set run.saturation.after=%d lets it run to k = %d", directory, k, taps, taps)
        preflight(scene, allow_large=allow_large, initial=latest is None)
        segment = _Segment(scene, directory, progress, extra_recorders)     # what it says goes to run.log too
        if "run.taps" in changes:   # the start warned of recorders scheduled after the last tap; again if it moved
            segment.notes += [(logging.WARNING, message) for message in scene.unreached()]
        segment.notes += [(logging.WARNING, f"{why}; resuming from {latest.path.relative_to(directory)} instead")
                          for why in (latest.damaged if latest else [])]
        segment.notes += [(logging.INFO, f"removed {p.relative_to(directory)}, left by an interrupted write")
                          for p in remove_stray_temporaries(directory)]
        segment.status = status
        segment.rewrite_scene = bool(changes)
        return segment.execute(latest)
