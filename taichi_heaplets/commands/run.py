"""heaplets run SCENE: run a scene file into a run folder."""
from __future__ import annotations

import argparse
from pathlib import Path

from ..params import PRECISIONS
from . import ARCH_CHOICES, add_progress_flags, path_arg, progress_choice, run_and_report


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="run a scene file into a run folder",
                       description="Run a scene (TOML) and write one folder: the scene as run, run.json, "
                                   "run.log, metrics.csv, snapshots/, movies and stills. Ctrl-C or SIGTERM "
                                   "finishes the tap, writes a checkpoint and exits (status 128 + signal); "
                                   "`heaplets resume` continues it. The arch, the memory the scene needs and "
                                   "its initial state are checked before the folder is made.")
    p.add_argument("scene", type=Path, help="the scene file (e.g. assets/scenes/demo.toml)")
    p.add_argument("-o", "--output", type=path_arg, metavar="DIR",
                   help="the run folder (default: runs/<scene name>)")
    p.add_argument("--arch", choices=ARCH_CHOICES, help="the backend (overrides [backend] arch)")
    p.add_argument("--taps", type=int, metavar="N", help="number of taps (overrides [run] taps)")
    p.add_argument("--seed", type=int, help="the random seed (overrides [run] seed)")
    p.add_argument("--precision", choices=PRECISIONS, help="overrides [backend] precision")
    p.add_argument("--threads", type=int, metavar="N", help="CPU threads (overrides [backend] threads)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any scene key, e.g. --set lattice.size=64 --set model.tapping_intensity=6 "
                        "(the value is read as TOML; repeat for more; record.movie.fps=5 sets every movie, "
                        "record.movie[1].fps=5 the second)")
    p.add_argument("--force", action="store_true",
                   help="replace an earlier run in the output folder (everything in that run folder is deleted; a "
                        "folder that holds anything but a run is refused)")
    add_allow_large_flag(p)
    add_progress_flags(p)
    p.set_defaults(func=main, kernels=True)       # cli.main imports them first (cli.load_kernels)
    return p


def add_allow_large_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-large", action="store_true",
                   help="run even when the scene needs more memory than is available (before any folder is "
                        "made, the memory of the lattice's fields and the host's working copies is estimated "
                        "and held against MemAvailable, and on a CUDA GPU against its free memory; a scene "
                        "that does not fit is refused, naming both figures)")


def overrides_of(args) -> dict:
    from ..scene import parse_overrides
    out = parse_overrides(args.set)
    for key, value in (("backend.arch", getattr(args, "arch", None)), ("run.taps", getattr(args, "taps", None)),
                       ("run.seed", getattr(args, "seed", None)),
                       ("backend.precision", getattr(args, "precision", None)),
                       ("backend.threads", getattr(args, "threads", None))):
        if value is not None:
            out[key] = value
    return out


def main(args) -> int:
    from ..runner import start_run
    from ..scene import load_scene
    scene = load_scene(args.scene, overrides_of(args))
    out = args.output or Path("runs") / scene.name
    return run_and_report(out, lambda: start_run(scene, out, force=args.force, progress=progress_choice(args),
                                                 allow_large=args.allow_large))
