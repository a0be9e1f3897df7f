"""Running a sweep: the checks before any run, the folder, the tasks on Dask or in this
process, each result written as it comes in, then the tables (``results``).

Workers are spawned processes; each task runs ``tasks.run_task`` (or the
``task_function`` given), so Taichi is never started before a fork. Running a sweep on
Dask imports Dask; the progress bar imports tqdm.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .results import (CURVES, FAILED, MANIFEST, RESULTS, RUNS, SUMMARY, build_table, columns_of, format_summary,
                      mean_curves, read_result, summarize, write_table)
from ..recorders.files import TEMPORARY, remove_stray_temporaries, timestamp
from ..schema import REALISATION
from .spec import Run, Sweep, SweepError, format_value, tomllib
from .tasks import run_task

#: the module each local worker runs as it starts (SIGINT ignored)
WORKER_SETUP = "taichi_heaplets.sweep.worker"

log = logging.getLogger("taichi_heaplets")

DASK_MISSING = ("heaplets sweep runs on Dask unless --serial is given, and dask[distributed] is not installed; "
                "install it with: pip install 'taichi_heaplets[dist]'  (or: pip install 'dask[distributed]'), "
                "or run the sweep with --serial")


@dataclass
class Failure:
    """A run that failed: its id, parameters, seed and the error."""

    id: str
    params: dict[str, Any]
    seed: int
    error: str

    def __str__(self) -> str:
        params = ", ".join(f"{k} = {format_value(v)}" for k, v in self.params.items())
        return f"{params}, seed {self.seed}: {self.error}"


@dataclass
class SweepResult:
    """What ``run_sweep`` did: the runs counted, the failures, the tables and the summary
    (``text``, as printed)."""

    directory: Path
    total: int                      # runs in the sweep
    done: int                       # runs with a result now
    computed: list[str]             # ids of the runs computed (ok) in this call
    skipped: int                    # runs whose result was already there
    failed: list[Failure]
    seconds: float
    table: dict[str, list[Any]] = field(default_factory=dict)
    summary: list[dict[str, Any]] = field(default_factory=list)
    text: str = ""

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0


def import_distributed():
    """``distributed``, or SweepError with the line that installs it."""
    try:
        import distributed
    except ImportError:
        raise SweepError(DASK_MISSING) from None
    return distributed


def _write_json(path: Path, data: dict[str, Any]) -> None:
    from ..recorders.files import write_text
    write_text(path, json.dumps(data, indent=1, allow_nan=True) + "\n")



def _tasks(todo: list[Run], batch: int, threads: int) -> list[dict[str, Any]]:
    groups: dict[str, list[Run]] = {}
    for r in todo:
        groups.setdefault(r.group, []).append(r)
    tasks = []
    for runs in groups.values():
        for i in range(0, len(runs), batch):
            chunk = runs[i:i + batch]
            tasks.append({"runs": [{"id": r.id, "scene": r.scene} for r in chunk], "threads": threads})
    tasks.sort(key=lambda t: t["runs"][0]["id"])
    return tasks


def run_sweep(sweep: Sweep, directory, *, serial: bool = False, scheduler: Any = None,
              workers: int | None = None, retries: int = 2, force: bool = False,
              progress: bool | None = None, task_function: Callable[[dict], list[dict]] | None = None
              ) -> SweepResult:
    """Run every run of ``sweep`` that has no result in ``directory`` yet; write each
    result as it comes in, then the tables; return what happened.

    serial         run in this process, one task after another, without Dask
    scheduler      None: start a local Dask cluster (spawned worker processes, one
                   thread each); an address ("tcp://host:8786"), a ``distributed.Client``
                   or a cluster: run there
    workers        worker processes of the local cluster (default: [tasks] workers, or
                   the CPU count over the threads per run)
    retries        how often a run is given to another worker when its worker dies
                   (the local cluster's allowed-failures) or its task cannot run
    force          run again the runs that have a result
    progress       a bar over runs: True, False, None (only when stderr is a terminal)
    task_function  what runs one task (default ``run_task``); a result it returns with
                   status "ok" names the realisation that drew it ("realisation":
                   ``schema.REALISATION``), or the next sweep runs it again

    A script that starts the local cluster must do so under ``if __name__ ==
    "__main__":``: the spawned workers import the script again, and one that runs a
    sweep at its top level stops them with "Nanny failed to start". A serial sweep
    starts Taichi for its runs (``taichi_heaplets.init``), which ends the script's own
    Simulations (``BackendResetError``), and puts the script's backend back after.
    """
    if not isinstance(sweep, Sweep):
        raise ValueError(f"sweep must be a Sweep (load_sweep(path) reads one), got {sweep!r}")
    t0 = time.monotonic()
    directory = Path(directory)
    fn = task_function or run_task
    check_runs(sweep)
    if serial or scheduler is None:         # the runs go to this machine: its archs are theirs
        check_archs(sweep)
    if not serial:
        import_distributed()
    _prepare_folder(sweep, directory)
    results_dir, failed_dir = directory / RUNS, directory / FAILED
    todo, skipped, redrawn, failures = [], 0, 0, []
    for run in sweep.runs:
        stored = None if force else read_result(directory, run, any_realisation=True)
        if stored is not None and stored.get("realisation") == REALISATION:
            skipped += 1
            continue
        redrawn += stored is not None
        todo.append(run)
    by_id = {r.id: r for r in sweep.runs}
    computed: list[str] = []
    tasks = _tasks(todo, sweep.batch, sweep.threads)
    bar = _bar(len(todo), progress, sweep.name, skipped)
    if skipped:
        bar.say(f"{sweep.name}: {skipped} of {len(sweep.runs)} runs already done in {directory}")
    if redrawn:
        bar.say(f"{sweep.name}: {redrawn} stored results in {directory} were drawn by another realisation than "
                f"this version's ({REALISATION}); they run again")

    def handle(result: dict[str, Any]) -> None:
        run = by_id[result["id"]]
        meta = {"id": run.id, "sweep": sweep.name, "params": run.params, "seed": run.seed}
        if result["status"] == "ok":
            _write_json(results_dir / f"{run.id}.json", {**meta, **result, "scene": run.scene,
                                                          "finished": timestamp()})
            (failed_dir / f"{run.id}.json").unlink(missing_ok=True)
            computed.append(run.id)
        else:
            _write_json(failed_dir / f"{run.id}.json", {**meta, **result, "scene": run.scene})
            f = Failure(run.id, run.params, run.seed, result["error"])
            failures.append(f)
            bar.say(f"heaplets: run failed: {f}")
        bar.update(1, len(failures))

    try:
        if not tasks:
            pass
        elif serial:
            _run_serial(tasks, fn, handle)
        else:
            _run_dask(tasks, fn, handle, scheduler, workers or sweep.workers or
                      max(1, (os.cpu_count() or 1) // sweep.threads), retries)
    finally:
        bar.close()
    order = {r.id: r.index for r in sweep.runs}
    failures.sort(key=lambda f: order[f.id])
    table = build_table(sweep, directory)
    write_table(directory / RESULTS, table)
    curves = mean_curves(sweep, table)
    write_table(directory / CURVES, curves)
    summary = summarize(sweep, table, failures)
    write_table(directory / SUMMARY, columns_of(summary))
    done = sum(1 for r in sweep.runs if r.scene is not None and read_result(directory, r) is not None)
    result = SweepResult(directory, len(sweep.runs), done, computed, skipped, failures,
                         time.monotonic() - t0, table, summary)
    result.text = format_summary(sweep, result)
    return result


def check_runs(sweep: Sweep) -> None:
    """Raise SweepError, before any work, when the scene of any run does not check: the
    message names each bad parameter point (its values) and what is wrong there."""
    bad: dict[int, Run] = {}
    for run in sweep.runs:
        if run.scene is None:
            bad.setdefault(run.point, run)
    if not bad:
        return
    n_runs = sum(1 for r in sweep.runs if r.scene is None)
    shown = list(bad.values())[:5]
    points = [", ".join(f"{k} = {format_value(v)}" for k, v in r.params.items()) for r in shown]
    more = f"; and {len(bad) - 5} more points" if len(bad) > 5 else ""
    errors = {r.error for r in bad.values()}
    if len(bad) > 1 and len(errors) == 1:      # one fault at several points (a misspelt --set): said once
        where = "every point" if len(bad) == len(sweep.points) else "; ".join(points) + more
        text = f"at {where}: {errors.pop()}"
    else:
        text = "; ".join(f"{p}: {r.error}" for p, r in zip(points, shown)) + more
    raise SweepError(f"{sweep.source}: {n_runs} of {len(sweep.runs)} runs ({len(bad)} of {len(sweep.points)} "
                     f"parameter points) cannot run, so nothing was run: {text}")


def check_archs(sweep: Sweep) -> None:
    """Raise SweepError, before any work, when the runs name an arch this machine does not
    have (as a run checks it before its folder is made; the drivers are asked, Taichi is
    not started). For sweeps whose runs go to this machine's processes."""
    from .. import backend
    archs = sorted({tomllib.loads(r.scene)["backend"]["arch"] for r in sweep.runs if r.scene is not None})
    try:
        for arch in archs:
            backend.check_available(arch)
    except ValueError as e:
        raise SweepError(f"{sweep.source}: {e}") from None


def _prepare_folder(sweep: Sweep, directory: Path) -> None:
    """The sweep folder, its manifest written first (so that a sweep killed as it began
    leaves a folder its command takes again), and the temporary files of writes that a
    kill cut short removed."""
    if directory.exists() and not directory.is_dir():
        raise SweepError(f"{directory} is not a folder")
    if directory.is_dir() and not (directory / MANIFEST).is_file() and not _only_a_start(directory):
        raise SweepError(f"{directory} exists and is not a sweep folder (no {MANIFEST}); choose another output folder")
    _warn_if_changed(sweep, directory)
    for p in remove_stray_temporaries(directory, writers_gone=True):
        log.info("removed %s, left by an interrupted write", p.relative_to(directory))
    from .. import __version__
    _write_json(directory / MANIFEST, {
        "name": sweep.name, "description": sweep.description, "source": sweep.source, "version": __version__,
        "threads": sweep.threads, "batch": sweep.batch, "columns": list(sweep.columns),
        "runs": [{"id": r.id, "point": r.point, "params": r.params, "seed": r.seed} for r in sweep.runs],
        "sweep_file": sweep.text, "updated": timestamp()})
    (directory / RUNS).mkdir(exist_ok=True)
    (directory / FAILED).mkdir(exist_ok=True)


def _only_a_start(directory: Path) -> bool:
    """Whether ``directory`` holds nothing but what a sweep killed as it began leaves: the
    manifest's temporary file, and empty runs/ and failed/ folders."""
    for p in directory.iterdir():
        if p.is_dir() and p.name in (RUNS, FAILED) and not any(p.iterdir()):
            continue
        match = TEMPORARY.match(p.name)
        if not (p.is_file() and match and p.name.startswith(f".{Path(MANIFEST).stem}.tmp")):
            return False
    return True


def _warn_if_changed(sweep: Sweep, directory: Path) -> None:
    """A warning where the folder holds a sweep whose runs differ from ``sweep``'s (another
    base, other axes): the former's runs stay in runs/ but leave the results table."""
    try:
        former = {r["id"] for r in json.loads((directory / MANIFEST).read_text(encoding="utf-8"))["runs"]}
    except (OSError, ValueError, KeyError, TypeError):
        return
    now = {r.id for r in sweep.runs}
    gone = former - now
    if gone:
        log.warning("%s: %d of the %d runs it held are not in this sweep (another base, axes or seeds): their "
                    "results stay in %s/ but leave %s; %d runs are new", directory, len(gone), len(former), RUNS,
                    RESULTS, len(now - former))


def _run_serial(tasks, fn, handle) -> None:
    from .. import backend
    before = backend.current_or_none()
    try:
        for task in tasks:
            for result in fn(task):
                handle(result)
    finally:
        if before is not None and backend.current_or_none() != before:
            backend.init(arch=before.requested, precision=before.precision, threads=before.threads)


def _run_dask(tasks, fn, handle, scheduler, workers: int, retries: int) -> None:
    distributed = import_distributed()
    import dask
    quieted: dict[str, int] = {}        # distributed's loggers, silenced while a Ctrl-C shuts the cluster
    shutdown = _SigintAfter()           # left after the cluster and the client are closed
    with shutdown, ExitStack() as stack:
        stack.callback(lambda: [logging.getLogger(n).setLevel(level) for n, level in quieted.items()])
        if scheduler is None:
            # the workers ignore SIGINT (sweep.worker), so that a Ctrl-C at the terminal stops this process
            # alone, and their logs are silenced (a run's failure is in its result; a worker whose scheduler
            # has gone logs its heartbeat's traceback)
            stack.enter_context(dask.config.set({"distributed.worker.multiprocessing-method": "spawn",
                                                 "distributed.scheduler.allowed-failures": retries,
                                                 "distributed.worker.preload": [WORKER_SETUP]}))
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=min(workers, len(tasks)), threads_per_worker=1, processes=True,
                dashboard_address=None, silence_logs=logging.CRITICAL))
            client = stack.enter_context(distributed.Client(cluster))
        elif isinstance(scheduler, distributed.Client):
            client = scheduler
        elif isinstance(scheduler, str):
            client = stack.enter_context(distributed.Client(scheduler))
        else:
            client = stack.enter_context(distributed.Client(scheduler))
        futures = {client.submit(fn, task, key=f"heaplets-{task['runs'][0]['id']}-{len(task['runs'])}",
                                 pure=False, retries=retries): task for task in tasks}
        try:
            for fut in distributed.as_completed(futures):
                task = futures[fut]
                try:
                    results = fut.result()
                except Exception as e:      # the worker died more than `retries` times, or the task could not run
                    err = f"{type(e).__name__}: {e}"
                    results = [{"id": r["id"], "status": "failed", "error": err} for r in task["runs"]]
                for r in results:
                    handle(r)
                fut.release()
        except BaseException as e:
            if isinstance(e, KeyboardInterrupt):    # a second Ctrl-C or a SIGTERM would break the shutdown,
                shutdown.ignore()                   # and the shutdown would log its cancelled work as errors
                names = [n for n in logging.root.manager.loggerDict if n.startswith("distributed.")]
                for name in ["distributed", *names]:
                    quieted[name] = logging.getLogger(name).level
                    logging.getLogger(name).setLevel(logging.CRITICAL)
            client.cancel(list(futures))
            raise


class _SigintAfter:
    """A block after whose ``ignore()`` SIGINT and SIGTERM are ignored until the block
    ends (in the main thread, where handlers are set; elsewhere nothing)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self._previous: dict[int, Any] | None = None

    def __enter__(self):
        return self

    def ignore(self) -> None:
        if self._previous is None and threading.current_thread() is threading.main_thread():
            self._previous = {s: signal.signal(s, signal.SIG_IGN) for s in self.SIGNALS}

    def __exit__(self, *exc):
        for s, handler in (self._previous or {}).items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)   # None: not set from Python
        return False


class _bar:
    """A tqdm bar over runs (only when asked or on a terminal); ``say`` prints above it."""

    def __init__(self, total: int, enabled: bool | None, desc: str, skipped: int):
        self.enabled = sys.stderr.isatty() if enabled is None else bool(enabled)
        self._bar = None
        if self.enabled and total:
            from tqdm import tqdm
            self._bar = tqdm(total=total, desc=desc, unit="run", file=sys.stderr, dynamic_ncols=True)

    def update(self, n: int, failed: int) -> None:
        if self._bar is not None:
            if failed:
                self._bar.set_postfix_str(f"failed={failed}", refresh=False)
            self._bar.update(n)

    def say(self, text: str) -> None:
        if self._bar is not None:
            self._bar.write(text, file=sys.stderr)
        elif self.enabled:
            print(text, file=sys.stderr)
        elif text.startswith("heaplets: run failed"):
            log.warning("%s", text.removeprefix("heaplets: "))
        else:
            log.info("%s", text)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
