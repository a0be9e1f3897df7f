"""heaplets resume RUN_DIR: continue an interrupted run."""
from __future__ import annotations

import argparse
from pathlib import Path

from . import ARCH_CHOICES, add_progress_flags, progress_choice, run_and_report
from .run import add_allow_large_flag


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("resume", help="continue a run folder from its last checkpoint",
                       description="Continue a run from its newest readable checkpoint (checkpoint.npz, "
                                   "written every run.checkpoint_every seconds and at each stop, or a "
                                   "snapshot); a damaged one is named and passed over, and with none "
                                   "readable the folder is left as it was. The result is the same as that "
                                   "of a run never interrupted; a run stopped at its last tap before its movie "
                                   "and figures were written (a second Ctrl-C, a kill) writes them. A folder "
                                   "that another process is running is refused.")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run folder")
    p.add_argument("--taps", type=int, metavar="N", help="a new total number of taps (to run further; a run that saturation "
                        "stopped also needs --set run.saturation.after=N)")
    p.add_argument("--arch", choices=ARCH_CHOICES, help="continue on another backend")
    p.add_argument("--threads", type=int, metavar="N", help="CPU threads")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="change how the run goes on, e.g. --set run.wall_time=3600, run.taps=N (as --taps) or "
                        "'solver.scheme=\"explicit\"' (from the checkpoint on); from a checkpoint the [model], "
                        "[lattice], [initial], run.seed and backend.precision stay those of the run")
    add_allow_large_flag(p)
    add_progress_flags(p)
    p.set_defaults(func=main, kernels=True)       # cli.main imports them first (cli.load_kernels)
    return p


def main(args) -> int:
    from ..runner import resume_run
    from ..scene import parse_overrides
    overrides = parse_overrides(args.set)
    if args.arch is not None:
        overrides["backend.arch"] = args.arch
    if args.threads is not None:
        overrides["backend.threads"] = args.threads
    return run_and_report(args.run_dir, lambda: resume_run(args.run_dir, taps=args.taps, overrides=overrides,
                                                           progress=progress_choice(args),
                                                           allow_large=args.allow_large), resuming=True)
