"""heaplets accuracy [SCENE]: error against wall time of the relaxation's solver settings
(``taichi_heaplets.accuracy``)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import re
import sys
from pathlib import Path
from typing import Sequence

from ..accuracy import (CHECK_INTERVAL, COSTS, DEFAULT_MODEL, DEFAULT_SEED, DEFAULT_SHAPE, DEFAULT_START_TAP,
                        DEFAULT_TAPS, DT_SAFETY, PRECISIONS, SLOPE_TOLERANCE, default_name, default_problem, grid,
                        AccuracyInterrupted, problem_from_scene, run_accuracy)
from ..params import DEFAULT_SCHEME, SCHEMES, SolverParams
from . import (ARCH_CHOICES, Terminated, UsageError, check_output, comma_list, int_in, integer, nonnegative_float,
               nonnegative_int, number, path_arg, positive_int)

log = logging.getLogger("taichi_heaplets")


def _dt_safeties(text: str) -> list[float]:
    return comma_list(text, number, "0.5,1,2")


def _tolerances(text: str) -> list[float]:
    return comma_list(text, number, "1e-4,1e-3")


def _ints(text: str) -> list[int]:
    return comma_list(text, integer, "4,16,64")


def _one_of(allowed: Sequence[str]):
    def parse(x: str) -> str:
        if x not in allowed:
            raise ValueError(f"choose from {', '.join(allowed)}")
        return x
    return parse


def _schemes(text: str) -> list[str]:
    return comma_list(text, _one_of(SCHEMES), ",".join(SCHEMES))


def _precisions(text: str) -> list[str]:
    return comma_list(text, _one_of(PRECISIONS), "f64,f32")


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "accuracy", help="error against wall time of the relaxation's solver settings",
        description="For one initial state and seed, relax it and run a few whole taps under a grid of "
                    "solver settings (dt_safety, slope_tolerance, check_interval, f32 and f64); compare each "
                    "with a tight float64 reference (L1, Linf, relative error of V, mass drift) beside its "
                    "wall time. Prints the table and writes accuracy.csv, accuracy.png (log-log, Pareto "
                    "front marked) and accuracy.json (versions, date, machine, options) into the output folder; "
                    "a Ctrl-C or SIGTERM keeps the settings finished.")
    p.add_argument("scene", type=Path, nargs="?", metavar="SCENE",
                   help="a scene file: its lattice, first model, seed and initial state are used (default: "
                        f"the paper's random state, {DEFAULT_SHAPE[0]} x {DEFAULT_SHAPE[1]}, "
                        f"A = {DEFAULT_MODEL.tapping_intensity:g}, seed {DEFAULT_SEED})")
    p.add_argument("-o", "--output", type=path_arg, metavar="DIR",
                   help="where accuracy.csv, .json and .png go (default: runs/accuracy-<scene name>)")
    p.add_argument("--taps", type=positive_int, default=DEFAULT_TAPS, metavar="K",
                   help=f"whole taps of the taps case (default {DEFAULT_TAPS})")
    p.add_argument("--from-tap", type=nonnegative_int, default=DEFAULT_START_TAP, metavar="K0",
                   help="the tap cases start from the state after K0 taps (float64, default solver; "
                        f"default {DEFAULT_START_TAP}, when heaps have formed); 0: the relaxed initial state")
    p.add_argument("--size", type=int, metavar="N", help="an N x N lattice instead of the scene's")
    p.add_argument("--seed", type=int_in(0, 2 ** 32 - 1), help="the seed (overrides the scene's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a key of the scene, or of the default problem where no SCENE is given, as in "
                        "`heaplets run` (e.g. --set model.tapping_intensity=6)")
    p.add_argument("--dt-safety", type=_dt_safeties, default=list(DT_SAFETY), metavar="LIST",
                   help=f"dt safety factors c (default {','.join(map(str, DT_SAFETY))})")
    p.add_argument("--tolerance", type=_tolerances, default=list(SLOPE_TOLERANCE), metavar="LIST",
                   help=f"slope tolerances (default {','.join(f'{t:g}' for t in SLOPE_TOLERANCE)})")
    p.add_argument("--check-interval", type=_ints, default=list(CHECK_INTERVAL), metavar="LIST",
                   help=f"check intervals (default {','.join(map(str, CHECK_INTERVAL))})")
    p.add_argument("--scheme", type=_schemes, default=[DEFAULT_SCHEME], metavar="LIST",
                   help=f"relaxation schemes to study, of {','.join(SCHEMES)} (default {DEFAULT_SCHEME}); each runs "
                        "the whole grid (the reference is always the explicit scheme)")
    p.add_argument("--precision", type=_precisions, default=list(PRECISIONS), metavar="LIST",
                   help="precisions to study: f64,f32 (default), f64 or f32")
    p.add_argument("--full", action="store_true",
                   help="the whole product of the three lists (default: dt x tolerance, then the check "
                        "intervals at the default dt and tolerance)")
    p.add_argument("--repeats", type=int, default=3, metavar="R", help="timed runs per setting; the best counts")
    p.add_argument("--time-resolution", type=nonnegative_float, default=0.1, metavar="F",
                   help="relative time differences below F do not count on the Pareto front (default 0.1: "
                        "timing noise); errors within 1 %% count as equal")
    p.add_argument("--cost", choices=COSTS, default="wall",
                   help="what the fronts weigh errors against: wall time (default), the process's CPU time "
                        "(steadier on a shared machine) or relaxation iterations")
    p.add_argument("--arch", choices=ARCH_CHOICES, default=None,
                   help="the backend (default: the scene's, else cpu)")
    p.add_argument("--threads", type=positive_int, metavar="N", help="CPU threads")
    p.add_argument("--no-plot", action="store_true", help="write the CSV only")
    p.add_argument("-v", "--verbose", action="store_true", help="log each setting's result as it finishes")
    p.set_defaults(func=main, kernels=True)       # cli.main imports them first (cli.load_kernels)
    return p


#: what ``--set`` overrides where no SCENE is given: the default problem as a scene
DEFAULT_SCENE = "default scene"


#: the overrides that the default problem's name (``accuracy.default_name``) states itself
NAMED = ("lattice.size", "run.seed", "model.tapping_intensity")


def _default_scene_text() -> str:
    """The default problem (``accuracy.default_problem``) as scene TOML, on the CPU."""
    from ..scene import dumps_toml
    return dumps_toml({"lattice": {"size": list(DEFAULT_SHAPE)}, "model": DEFAULT_MODEL.to_dict(),
                       "backend": {"arch": "cpu"}, "run": {"seed": DEFAULT_SEED, "taps": 1}})


def _default_scene_name(scene, overrides: dict) -> str:
    """``default_name`` of the overridden default problem, and a digest of the overrides
    that the name does not state (so that two studies of it do not share a folder)."""
    import hashlib
    import json
    name = default_name(scene.shape, scene.models[0], scene.seed)
    rest = {k: v for k, v in sorted(overrides.items()) if k not in NAMED}
    if rest:
        name += "_" + hashlib.sha1(json.dumps(rest, sort_keys=True, default=str).encode()).hexdigest()[:8]
    return name


def main(args) -> int:
    if args.output is not None:
        check_output("--output", args.output, folder=True)
    try:
        return _main(args)
    except MemoryError as e:
        raise UsageError(f"the study's lattice needs more memory than this machine gives ({e}); give a smaller "
                         "--size") from None


def _main(args) -> int:
    scene = None
    if args.scene is not None or args.set:
        from ..scene import load_scene, loads_scene
        from .run import overrides_of
        overrides = overrides_of(argparse.Namespace(set=args.set))
        if args.size is not None:
            overrides["lattice.size"] = args.size
        if args.seed is not None:
            overrides["run.seed"] = args.seed
        scene = (load_scene(args.scene, overrides) if args.scene is not None
                 else loads_scene(_default_scene_text(), DEFAULT_SCENE, overrides))   # --set on the default
        problem = problem_from_scene(scene, args.taps, args.from_tap)
        if args.scene is None:
            problem = dataclasses.replace(problem, name=_default_scene_name(scene, overrides))
        extra = [scene.solver] if scene.solver != SolverParams() else []
        arch = args.arch or scene.arch
        threads = args.threads if args.threads is not None else scene.threads
    else:
        size = args.size if args.size is not None else DEFAULT_SHAPE[0]
        if size < 1:
            raise UsageError(f"--size = {size} is out of range; allowed: integers >= 1")
        problem = default_problem((size, size), args.taps,
                                  seed=args.seed if args.seed is not None else DEFAULT_SEED, start_tap=args.from_tap)
        extra = []
        arch = args.arch or "cpu"
        threads = args.threads
    for option, name, values in (("--dt-safety", "dt_safety", args.dt_safety),
                                 ("--tolerance", "slope_tolerance", args.tolerance),
                                 ("--check-interval", "check_interval", args.check_interval)):
        for value in values:
            try:
                SolverParams(**{name: value})
            except ValueError as e:
                raise UsageError(f"{option}: {e}") from None
    settings = grid(args.dt_safety, args.tolerance, args.check_interval, args.precision, full=args.full,
                    extra=extra, schemes=args.scheme)
    out = args.output or Path("runs") / f"accuracy-{problem.name}"
    if args.repeats < 1:
        raise UsageError(f"--repeats = {args.repeats} is out of range; allowed: integers >= 1")
    _say_replaced(out)
    stop = Terminated()
    with stop.installed():
        try:
            report = run_accuracy(problem, settings, repeats=args.repeats, arch=arch, threads=threads,
                                  progress=lambda line: log.info("%s", line), time_resolution=args.time_resolution,
                                  cost=args.cost)
        except AccuracyInterrupted as e:
            if e.report is None:
                print("heaplets: accuracy interrupted before the reference was done: nothing to keep", file=sys.stderr)
                return stop.status
            try:
                paths = _write(out, e.report, args, complete=False)
            except KeyboardInterrupt:
                return _cut_short(out, stop)
            print(f"heaplets: accuracy interrupted: the {len(e.report.settings())} settings done (the reference's "
                  f"among them) are in {', '.join(map(str, paths))} (accuracy.json: \"complete\": false)",
                  file=sys.stderr)
            return stop.status
        print(report.table())
        try:
            paths = _write(out, report, args, complete=True)
        except KeyboardInterrupt:
            return _cut_short(out, stop)
    print("wrote " + ", ".join(map(str, paths)))
    return 0


FILES = ("accuracy.csv", "accuracy.json", "accuracy.png")
#: the temporary files of FILES' atomic writes (recorders.files.atomic_path)
ACCURACY_TEMPORARIES = re.compile(r"^\.accuracy\.tmp\d+\.(csv|json|png)$")


def _say_replaced(out: Path) -> None:
    """A warning where ``out`` holds a study already: this one's files replace its."""
    try:
        about = json.loads((out / "accuracy.json").read_text(encoding="utf-8"))
        said = f"{'a complete' if about.get('complete') else 'an interrupted'} study" + (
            f" of {about['date']}" if about.get("date") else "")
    except (OSError, ValueError, AttributeError):
        if not any((out / name).is_file() for name in FILES):
            return
        said = "the files of a study"
    log.warning("%s holds %s: this study replaces its files", out, said)


def _cut_short(out: Path, stop: Terminated) -> int:
    """What an interrupt while the files were written leaves: said, with the exit status."""
    there = [name for name in FILES if (out / name).is_file()]
    print(f"heaplets: accuracy interrupted while its files were written: {out} holds "
          f"{', '.join(there) if there else 'none of them'}"
          + (" (no accuracy.json: the study is not kept whole)" if "accuracy.json" not in there
             else "" if "accuracy.png" in there else " (accuracy.png is not drawn)"),
          file=sys.stderr)
    return stop.status


def _write(out: Path, report, args, *, complete: bool) -> list[Path]:
    """accuracy.csv, accuracy.json (what the study was: versions, date, machine, problem,
    options, settings; "complete" false for an interrupted study) and, unless --no-plot,
    accuracy.png. The files of a study there before go first, and the temporary files a
    kill left; accuracy.json is written after accuracy.csv and before the figure, so an
    interrupt never leaves an accuracy.json beside another study's table or figure."""
    from ..backend import versions
    from ..bench import machine
    from ..recorders.files import remove_stray_temporaries, timestamp, write_text
    out.mkdir(parents=True, exist_ok=True)
    remove_stray_temporaries(out, writers_gone=True, names=ACCURACY_TEMPORARIES)     # its own files alone
    for name in ("accuracy.json", "accuracy.png", "accuracy.csv"):
        (out / name).unlink(missing_ok=True)
    p = report.problem
    about = {"complete": complete, "date": timestamp(), "versions": versions(),
             "machine": {**machine(), "arch": report.arch},
             "problem": {"name": p.name, "shape": list(p.shape), "model": dataclasses.asdict(p.model),
                         "seed": p.seed, "taps": p.taps, "start_tap": p.start_tap},
             "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()
                         if k not in ("func", "command")},
             "settings": [{"precision": s.precision, "role": s.role, **dataclasses.asdict(s.solver)}
                          for s in report.settings()]}
    paths = [report.write_csv(out / "accuracy.csv")]
    write_text(out / "accuracy.json", json.dumps(about, indent=2, default=str) + "\n")
    paths.append(out / "accuracy.json")
    if not args.no_plot:
        paths.append(report.plot(out / "accuracy.png"))
    return paths
