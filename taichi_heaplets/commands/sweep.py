"""heaplets sweep SWEEP: run a parameter sweep into a sweep folder (``taichi_heaplets.sweep``)."""
from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from ..params import PRECISIONS
from ..sweep import SweepError, load_sweep, read_result, run_sweep
from . import ARCH_CHOICES, Terminated, add_progress_flags, path_arg, progress_choice


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("sweep", help="run a parameter sweep (every combination of the axes, many seeds)",
                       description="Run every combination of a sweep file's axes as a metrics-only run, on a "
                                   "local Dask cluster (default), an existing one (--scheduler) or serially "
                                   "(--serial). Each result is written as soon as it is done; running the "
                                   "sweep again skips the finished runs and retries the failed ones. Writes "
                                   "results.csv (V(k) of every run), mean_curves.csv and summary.csv (z ± error "
                                   "per parameter point) and prints the summary.")
    p.add_argument("sweep", type=Path, help="the sweep file (e.g. assets/sweeps/small.toml)")
    p.add_argument("-o", "--output", type=path_arg, metavar="DIR", help="the sweep folder (default: sweeps/<name>)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--serial", action="store_true", help="run in this process, one run after another, "
                                                             "without Dask")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run on an existing Dask cluster (e.g. tcp://host:8786); start its workers with "
                            "--nthreads 1")
    p.add_argument("--workers", type=int, metavar="N", help="worker processes of the local cluster "
                                                           "(default: CPU cores / threads)")
    p.add_argument("--threads", type=int, metavar="T", help="CPU threads of each run (overrides [tasks] threads)")
    p.add_argument("--batch", type=int, metavar="B",
                   help="runs that differ only in A and seed share one Simulation, up to B of them "
                        "(overrides [tasks] batch; each run gives the field it gives alone)")
    p.add_argument("--runs", type=int, metavar="R", help="runs (seeds) per parameter point, for every grid")
    p.add_argument("--arch", choices=ARCH_CHOICES, help="the backend of every run (overrides backend.arch)")
    p.add_argument("--precision", choices=PRECISIONS, help="overrides backend.precision")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="set a scene key of the base, e.g. --set run.taps=20 (axes still win; repeat for more)")
    p.add_argument("--retries", type=int, default=2, metavar="N",
                   help="times a run is given to another worker when its worker dies (the local cluster's "
                        "allowed-failures; an existing cluster keeps its own) (default 2)")
    p.add_argument("--force", action="store_true", help="run again the runs that already have a result")
    p.add_argument("--list", action="store_true", help="list the runs and whether each is done; run nothing")
    add_progress_flags(p)
    # cli.main imports the kernels first (cli.load_kernels) where this process runs them: --serial
    p.set_defaults(func=main, kernels=lambda args: args.serial and not args.list)
    return p


def main(args) -> int:
    try:
        return _main(args)
    except SweepError as e:
        print(f"heaplets: error: {e}", file=sys.stderr)
        return 2


def _main(args) -> int:
    from ..scene import parse_overrides
    overrides = parse_overrides(args.set)
    if args.arch:
        overrides["backend.arch"] = args.arch
    if args.precision:
        overrides["backend.precision"] = args.precision
    for name in ("threads", "batch", "runs", "workers", "retries"):
        v = getattr(args, name)
        if v is not None and v < (0 if name == "retries" else 1):
            raise SweepError(f"--{name} {v} is not allowed; give an integer >= {0 if name == 'retries' else 1}")
    sweep = load_sweep(args.sweep, overrides=overrides, runs=args.runs, threads=args.threads, batch=args.batch)
    out = args.output or Path("sweeps") / sweep.name
    if args.list:
        for r in sweep.runs:
            state = ("bad: " + r.error) if r.scene is None else \
                ("done" if read_result(out, r) is not None else "to do")
            print(f"{r.id}  {r.label}  {state}")
        print(f"{len(sweep.runs)} runs at {len(sweep.points)} parameter points")
        return 0
    stop = Terminated()     # SIGTERM (a batch system's stop, kill) ends the sweep as Ctrl-C does
    with stop.installed():
        try:
            result = run_sweep(sweep, out, serial=args.serial, scheduler=args.scheduler, workers=args.workers,
                               retries=args.retries, force=args.force, progress=progress_choice(args))
        except KeyboardInterrupt:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            done = sum(read_result(out, r) is not None for r in sweep.runs)
            print(f"heaplets: sweep {'terminated' if stop.signum else 'interrupted'}: {done} of {len(sweep.runs)} "
                  f"runs have their result in {out} (kept); "
                  + ("the same command without --force" if args.force else "the same command")
                  + " goes on, skipping them, and writes the tables at the end", file=sys.stderr)
            return stop.status
    print(result.text)
    return result.exit_code
