"""Ensembles and parameter sweeps: many metrics-only runs of one scene, on Dask or serially.

    heaplets sweep assets/sweeps/small.toml -o sweeps/small            # a local Dask cluster
    heaplets sweep SWEEP -o DIR --scheduler tcp://host:8786            # an existing cluster
    heaplets sweep SWEEP -o DIR --serial                               # no Dask, one run after another

A sweep file (TOML) names a base scene and the axes to vary::

    name = "small"
    scene = "../scenes/demo.toml"     # optional: a scene file, relative to this file
    [base]                            # optional: scene keys set for every run (dotted or as tables)
    lattice.size = 32
    run.taps = 30
    [axes]                            # every combination of these is run
    A = [8.0, 16.0]                   # = model.tapping_intensity
    size = [32, 48]                   # = lattice.size; a non-square lattice is [[N, M]]
    runs = 3                          # seeds run.seed, run.seed + 1, ... (or seeds = [1, 5, 9])
    [[grid]]                          # optional: several products, run one after the other;
    A = [17.6]                        # each takes [axes] as its defaults
    size = 120
    runs = 5
    [tasks]
    threads = 1                       # CPU threads of each run's Taichi
    batch = 1                         # runs that differ only in A and seed may share one Simulation

Axis keys are dotted scene keys (``model.hop_scale``, ``solver.slope_tolerance``,
``initial.background``, ``backend.precision``, ``run.taps``), a bare field name of
``ModelParams`` or ``SolverParams``, or one of the short names in ``ALIASES``. A value
is a list of values, or one value. Without ``scene`` the ``[base]`` table must give at
least the lattice size, the taps and A (or an A axis).

A run is a plain metrics-only run of the scene: the scene's recorders are dropped (no
movies, frames, stills or snapshots; matplotlib, Pillow and imageio-ffmpeg are not imported), it runs
``run.taps`` taps (``wall_time`` and ``saturation`` are not used: the runs of one point
must have the same length) and returns its history: V(k) and the other measures.

The output folder::

    DIR/
      sweep.json         the sweep: its file, and every run's id, parameters and seed
      runs/<id>.json     one finished run: parameters, seed, the scene as run, the history
                         (k, V, l, mass, iterations, seconds, ...), backend, host, time
      failed/<id>.json   a run that failed: its parameters, seed, the error and traceback
      results.csv        the tidy table: one row per run and tap (results.parquet too when
                         pyarrow is installed)
      mean_curves.csv    per parameter point and tap: runs, mean V and l, their spread
      summary.csv        per parameter point: runs, V at the last tap, z ± error (analysis.fit_ensemble)

A run's id is a readable label of its varied parameters and seed (``A16_N32_M32_s2_``)
and a hash of its scene as run (``5f0c9e1a2b``), so a run whose scene changed is run
again. Each result is written as soon as its run ends (atomically: a temporary file,
then rename); running the sweep again skips every run
whose result is there and retries the failed ones. The scene of every run is checked
before any run starts, with the mass of its initial state and, when the runs go to this
machine (serial, a local cluster), its arch: a bad value at any point (``A = [8.0, -3]``,
``initial.background = 1e9``) stops the sweep with the points and their errors, and
nothing is run. A run that raises is reported with
its error and parameters while the others go on; the run of a worker process that dies
is given to another worker (Dask's ``allowed-failures``, ``--retries``).

Workers are started with spawn and each run calls ``taichi_heaplets.init(arch, precision,
threads)`` inside its worker (Taichi is never started before a fork). Taichi is one per
process, so runs in one worker process take turns (a lock) even when the worker has
several threads: give workers one thread each and Taichi ``threads`` of its own.
A serial sweep runs on the same ``threads`` as the workers, so its table is the same
bit for bit (the float64 sums of the measures are added in thread order).

Importing this module (the command's parser) imports neither Taichi nor Dask; reading a
sweep file imports Taichi (not started), running one imports Dask and tqdm.
"""
from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import logging
import math
import os
import re
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:                                       # Python 3.10: the same parser, as the tomli package
    import tomli as tomllib

log = logging.getLogger("taichi_heaplets")

SWEEP_KEYS = ("name", "description", "scene", "base", "axes", "grid", "tasks")
TASK_KEYS = ("threads", "batch", "workers")
SEED_KEYS = ("runs", "seeds")
ALIASES = {
    "A": "model.tapping_intensity", "xi": "model.hop_scale", "p": "model.screening",
    "theta_c": "model.angle_of_repose", "eta": "model.avalanche_rate",
    "size": "lattice.size", "N": "lattice.size", "taps": "run.taps", "precision": "backend.precision",
}
MEASURE_COLUMNS = ("V", "l", "mass", "iterations", "seconds", "max_slope", "unstable_fraction", "peaks")
MANIFEST, RUNS, FAILED = "sweep.json", "runs", "failed"
RESULTS, CURVES, SUMMARY = "results.csv", "mean_curves.csv", "summary.csv"
DASK_MISSING = ("heaplets sweep runs on Dask unless --serial is given, and dask[distributed] is not installed; "
                "install it with: pip install 'taichi_heaplets[dist]'  (or: pip install 'dask[distributed]'), "
                "or run the sweep with --serial")


def _scene_error():
    from .scene import SceneError
    return SceneError


class SweepError(ValueError):
    """A sweep file or folder that cannot be run; the message names the key and the value."""


# ====================================================================== the sweep file
@dataclass(frozen=True)
class Run:
    """One run of a sweep: a scene and a seed at one parameter point."""

    index: int                  # its place in the sweep (and in the table)
    id: str                     # the file stem of its result
    point: int                  # the index of its parameter point
    params: dict[str, Any]      # column -> value (A, N, M and every varied parameter)
    seed: int
    scene: str | None           # the scene as run (TOML), None when it did not check
    error: str | None           # why the scene did not check
    group: str                  # runs with the same group differ only in A and seed

    @property
    def label(self) -> str:
        return ", ".join(f"{k} = {_fmt(v)}" for k, v in self.params.items()) + f", seed {self.seed}"


@dataclass(frozen=True)
class Sweep:
    """A checked sweep. Build one with ``load_sweep``."""

    name: str
    description: str
    source: str
    text: str                   # the sweep file as read
    runs: tuple[Run, ...]
    columns: tuple[str, ...]    # the parameter columns of the table
    varied: tuple[str, ...]     # those that take more than one value
    threads: int
    batch: int
    workers: int | None

    @property
    def points(self) -> list[dict[str, Any]]:
        seen: dict[int, dict[str, Any]] = {}
        for r in self.runs:
            seen.setdefault(r.point, r.params)
        return [seen[i] for i in sorted(seen)]


def _fail(source: str, where: str, message: str):
    raise SweepError(f"{source}: [{where}] {message}" if where else f"{source}: {message}")


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "x".join(_fmt(x) for x in v)
    return str(v)


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key.count(".") < 1:
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _dotted(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """An axes table with its dotted keys joined again: TOML reads ``model.hop_scale = [..]``
    as ``{"model": {"hop_scale": [..]}}``, the same axis as ``"model.hop_scale" = [..]``."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_dotted(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _axis_key(key: str, source: str, where: str) -> str:
    """The dotted scene key of an axis name; checked against the scene's tables and fields."""
    from dataclasses import fields as dc_fields

    from .params import ModelParams, SolverParams
    model = tuple(f.name for f in dc_fields(ModelParams))
    solver = tuple(f.name for f in dc_fields(SolverParams))
    if key in ALIASES:
        return ALIASES[key]
    if "." not in key:
        if key in model:
            return f"model.{key}"
        if key in solver:
            return f"solver.{key}"
        import difflib
        names = [*SEED_KEYS, *ALIASES, *model, *solver]
        close = difflib.get_close_matches(key, names, n=1)
        _fail(source, where, f"unknown axis {key!r}" + (f" (did you mean {close[0]!r}?)" if close else "")
              + "; give runs, seeds, a short name (" + ", ".join(ALIASES) + "), a model or solver "
              "parameter, or a dotted scene key such as initial.background")
    table, _, name = key.partition(".")
    allowed = {"model": model, "solver": solver, "lattice": ("size",), "backend": ("arch", "precision"),
               "run": ("taps", "guard"), "initial": None}
    if table not in allowed:
        _fail(source, where, f"axis {key!r}: a sweep varies only {', '.join(allowed)} keys")
    names = allowed[table]
    if names is not None and name not in names:
        import difflib
        hint = {"run.seed": "; give the seeds with runs = R or seeds = [...]",
                "lattice.replicas": "; each run is one lattice (use runs = R, and [tasks] batch to share "
                                    "a Simulation)",
                "backend.threads": "; set [tasks] threads (or --threads)"}.get(key, "")
        close = difflib.get_close_matches(name, names, n=1)
        _fail(source, where, f"axis {key!r}: unknown key {name!r}" + (f" (did you mean {close[0]!r}?)" if close
              else "") + hint + f"; allowed: {', '.join(f'{table}.{n}' for n in names)}")
    return key


def _column(key: str) -> str:
    if key == "model.tapping_intensity":
        return "A"
    table, _, name = key.partition(".")
    return name if table in ("model", "solver", "run") else key


def _int_value(source, where, name, value, lo=1):
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        _fail(source, where, f"{name} = {value!r} is not allowed; give an integer >= {lo}")
    return value


def _canonical(d: dict[str, Any]) -> str:
    return json.dumps(d, sort_keys=True, default=str, separators=(",", ":"))


def _digest(d: dict[str, Any]) -> str:
    return hashlib.sha1(_canonical(d).encode()).hexdigest()[:10]


def _lookup(d: dict[str, Any], dotted: str) -> Any:
    for part in dotted.split("."):
        if not isinstance(d, dict) or part not in d:
            return None
        d = d[part]
    return d


def load_sweep(path, *, overrides: dict[str, Any] | None = None, runs: int | None = None,
               threads: int | None = None, batch: int | None = None) -> Sweep:
    """Read and check a sweep file. ``overrides`` sets dotted scene keys of the base
    (after ``[base]``; axes still win), ``runs`` replaces the runs (seeds) of every grid,
    ``threads`` and ``batch`` replace those of ``[tasks]``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SweepError(f"{path}: cannot read the sweep file ({e.strerror})") from None
    return loads_sweep(text, str(path), base=path.parent, overrides=overrides, runs=runs, threads=threads,
                       batch=batch)


def loads_sweep(text: str, source: str = "<sweep>", *, base: Path | None = None,
                overrides: dict[str, Any] | None = None, runs: int | None = None,
                threads: int | None = None, batch: int | None = None) -> Sweep:
    """Check a sweep given as TOML text (``base``: the folder paths are relative to)."""
    from .scene import TABLES, apply_overrides, parse_scene
    SceneError = _scene_error()
    base = Path(base) if base is not None else Path.cwd()
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{source}: not valid TOML: {e}") from None
    unknown = [k for k in raw if k not in SWEEP_KEYS]
    if unknown:
        import difflib
        close = difflib.get_close_matches(unknown[0], SWEEP_KEYS, n=1)
        _fail(source, "", f"unknown key {unknown[0]!r}" + (f" (did you mean {close[0]!r}?)" if close else "")
              + f"; allowed: {', '.join(SWEEP_KEYS)}")
    for key in ("name", "description", "scene"):
        if key in raw and not isinstance(raw[key], str):
            _fail(source, "", f"{key} = {raw[key]!r} is not allowed; give a string")
    for key in ("base", "axes", "tasks"):
        if key in raw and not isinstance(raw[key], dict):
            _fail(source, "", f"{key} must be a table ([{key}])")
    name = raw.get("name", Path(source).stem if source != "<sweep>" else "sweep")
    if not re.fullmatch(r"[A-Za-z0-9._+-]+", name):
        _fail(source, "", f"name = {name!r} is not allowed; use letters, digits and . _ + - (it names the folder)")

    # ---- the base scene
    scene_raw: dict[str, Any] = {}
    scene_source, scene_base = source, base
    if "scene" in raw:
        sp = Path(raw["scene"])
        sp = sp if sp.is_absolute() else base / sp
        try:
            scene_raw = tomllib.loads(sp.read_text(encoding="utf-8"))
        except OSError as e:
            _fail(source, "", f"scene = {raw['scene']!r}: cannot read {sp} ({e.strerror})")
        except tomllib.TOMLDecodeError as e:
            _fail(source, "", f"scene = {raw['scene']!r}: {sp} is not valid TOML: {e}")
        scene_source, scene_base = str(sp), sp.parent
    base_over = _flatten(raw.get("base", {}))
    for key in base_over:
        if key.split(".")[0] == "record":
            _fail(source, "base", f"{key}: sweep runs record only their metrics; drop the record keys")
        if key.split(".")[0] not in TABLES:
            _fail(source, "base", f"unknown scene table {key.split('.')[0]!r} in {key!r}; allowed: "
                  + ", ".join(t for t in TABLES if t != "record"))
    try:
        scene_raw = apply_overrides(scene_raw, {**base_over, **(overrides or {})}, source)
    except SceneError as e:
        raise SweepError(str(e)) from None
    scene_raw.pop("record", None)
    run_t = scene_raw.setdefault("run", {})
    if not isinstance(run_t, dict) or not isinstance(scene_raw.get("lattice", {}), dict):
        _fail(source, "base", "run and lattice must be tables")
    for dropped in ("wall_time", "saturation"):
        if dropped in run_t:
            log.warning("%s: the base scene's run.%s is not used: a sweep run is run.taps taps", source, dropped)
            run_t.pop(dropped)
    run_t["progress"] = False
    if "replicas" in scene_raw.get("lattice", {}):
        _fail(source, "base", "lattice.replicas: each run is one lattice; give runs = R (and [tasks] batch to "
              "share a Simulation)")
    first_seed = run_t.get("seed", 0)
    first_seed = _int_value(source, "base", "run.seed", first_seed, lo=0)

    # ---- tasks
    tasks = raw.get("tasks", {})
    for key in tasks:
        if key not in TASK_KEYS:
            _fail(source, "tasks", f"unknown key {key!r}; allowed: {', '.join(TASK_KEYS)}")
    threads = threads if threads is not None else _int_value(source, "tasks", "threads", tasks.get("threads", 1))
    batch = batch if batch is not None else _int_value(source, "tasks", "batch", tasks.get("batch", 1))
    workers = tasks.get("workers")
    if workers is not None:
        workers = _int_value(source, "tasks", "workers", workers)

    # ---- axes and grids
    axes = _dotted(raw.get("axes", {}))
    grids_raw = raw.get("grid", [{}])
    if not isinstance(grids_raw, list) or not grids_raw or not all(isinstance(g, dict) for g in grids_raw):
        _fail(source, "", "grid must be an array of tables ([[grid]])")
    grids = []
    for gi, g in enumerate(grids_raw):
        where = "axes" if "grid" not in raw else f"grid[{gi}]"
        g = _dotted(g)
        merged = {**axes, **g}
        if "runs" in g and "seeds" in axes and "seeds" not in g:
            merged.pop("seeds")
        if "seeds" in g and "runs" in axes and "runs" not in g:
            merged.pop("runs")
        if "runs" in merged and "seeds" in merged:
            _fail(source, where, "give runs = R or seeds = [...], not both")
        if runs is not None:
            merged.pop("seeds", None)
            merged["runs"] = runs
        if "seeds" in merged:
            seeds = merged.pop("seeds")
            seeds = seeds if isinstance(seeds, list) else [seeds]
            if not seeds:
                _fail(source, where, "seeds = [] is not allowed; give at least one seed")
            seeds = [_int_value(source, where, "seeds[]", s, lo=0) for s in seeds]
        else:
            n = _int_value(source, where, "runs", merged.pop("runs", 1))
            seeds = [first_seed + r for r in range(n)]
        keyed: dict[str, list[Any]] = {}
        for key, values in merged.items():
            dotted = _axis_key(key, source, where)
            if dotted in keyed:
                _fail(source, where, f"axis {key!r} gives {dotted} a second time")
            values = values if isinstance(values, list) else [values]
            if not values:
                _fail(source, where, f"{key} = [] is not allowed; give at least one value")
            keyed[dotted] = values
        grids.append((keyed, seeds))

    varied_keys: list[str] = []
    for keyed, _ in grids:
        for k in keyed:
            if k not in varied_keys:
                varied_keys.append(k)
    columns: list[str] = ["A", "N", "M"]
    for k in varied_keys:
        for c in (("N", "M") if k == "lattice.size" else (_column(k),)):
            if c not in columns:
                columns.append(c)

    # ---- the runs
    made: list[dict[str, Any]] = []
    seen: set[str] = set()
    for keyed, seeds in grids:
        keys = list(keyed)
        for combo in itertools.product(*(keyed[k] for k in keys)):
            over = dict(zip(keys, combo))
            for seed in seeds:
                entry = _make_run(scene_raw, over, seed, scene_source, scene_base, columns, parse_scene,
                                  apply_overrides, SceneError)
                if entry["id_hash"] in seen:
                    continue
                seen.add(entry["id_hash"])
                made.append(entry)
    if not made:
        _fail(source, "", "the sweep has no runs")
    varied = tuple(c for c in columns if len({_canonical({"v": m["params"].get(c)}) for m in made}) > 1)
    points: dict[str, int] = {}
    runs_out = []
    for i, m in enumerate(made):
        key = _canonical(m["params"])
        point = points.setdefault(key, len(points))
        label = "_".join(f"{c}{_fmt(m['params'][c])}" for c in varied) or "run"
        label = re.sub(r"[^A-Za-z0-9.+-]+", "-", label)[:80]
        runs_out.append(Run(index=i, id=f"{label}_s{m['seed']}_{m['id_hash']}", point=point, params=m["params"],
                            seed=m["seed"], scene=m["scene"], error=m["error"], group=m["group"]))
    return Sweep(name=name, description=raw.get("description", ""), source=source, text=text,
                 runs=tuple(runs_out), columns=tuple(columns), varied=varied, threads=threads, batch=batch,
                 workers=workers)


def _make_run(scene_raw, over, seed, scene_source, scene_base, columns, parse_scene, apply_overrides,
              SceneError) -> dict[str, Any]:
    over = {**over, "run.seed": seed}
    try:
        raw = apply_overrides(scene_raw, over, scene_source)
        scene = parse_scene(raw, scene_source, scene_base)
        if scene.taps is None:
            raise SceneError(f"{scene_source}: [run] taps is required: a sweep run is a fixed number of taps")
        from .runner import _check_initial_mass      # as a run checks it before its folder is made
        _check_initial_mass(scene)
    except SceneError as e:
        params = _params_from_overrides({**_flatten_scene(scene_raw), **over}, columns)
        error = str(e).removeprefix(f"{scene_source}: ")
        return {"params": params, "seed": seed, "scene": None, "error": error,
                "id_hash": _digest({"failed": {k: over[k] for k in sorted(over)}, "base": scene_raw}),
                "group": "failed"}
    d = scene.to_dict()
    for k in ("name", "description"):
        d.pop(k)
    d["run"].pop("progress", None)
    d["backend"].pop("threads", None)
    g = json.loads(_canonical(d))
    g["run"].pop("seed")
    g["model"].pop("tapping_intensity", None)
    params = _params_from_scene(scene, columns)
    return {"params": params, "seed": seed, "scene": scene.to_toml(), "error": None, "id_hash": _digest(d),
            "group": _digest(g)}


def _flatten_scene(raw: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for t, v in raw.items():
        if isinstance(v, dict):
            for k, x in v.items():
                out[f"{t}.{k}"] = x
    return out


def _params_from_overrides(flat: dict[str, Any], columns) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in flat.items():
        if key == "lattice.size":
            n = value if isinstance(value, list) else [value, value]
            out["N"], out["M"] = (n + [None, None])[:2]
        elif _column(key) in columns:
            out[_column(key)] = value
    return {c: out.get(c) for c in columns}


def _params_from_scene(scene, columns) -> dict[str, Any]:
    m, s = scene.models[0], scene.solver
    d = scene.to_dict()
    out: dict[str, Any] = {"A": m.tapping_intensity, "N": scene.shape[0], "M": scene.shape[1]}
    for c in columns[3:]:
        if hasattr(m, c):
            out[c] = getattr(m, c)
        elif hasattr(s, c):
            out[c] = getattr(s, c)
        elif c == "taps":
            out[c] = scene.taps
        elif c == "guard":
            out[c] = scene.guard
        else:
            out[c] = _lookup(d, c)
    return {c: (list(v) if isinstance(v, tuple) else v) for c, v in out.items()}


# ====================================================================== one task (in a worker)
_TASK_LOCK = threading.Lock()       # Taichi is one per process: runs in one process take turns


def run_task(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """Run one task: ``spec = {"runs": [{"id", "scene"}], "threads": T}``; runs of one
    task differ only in A and seed and share one Simulation (replicas). Returns one
    result per run: ``{"id", "status": "ok", "history", ...}`` or ``{"id", "status":
    "failed", "error", "traceback"}``. Errors are returned, not raised; a batch that
    fails is run again one run at a time, so that a bad run fails alone."""
    with _TASK_LOCK:
        results = _run_runs(spec["runs"], spec.get("threads"))
        if len(spec["runs"]) > 1 and any(r["status"] != "ok" for r in results):
            log.warning("a batch of %d runs failed (%s); running its runs one at a time",
                        len(spec["runs"]), results[0].get("error"))
            results = [x for run in spec["runs"] for x in _run_runs([run], spec.get("threads"))]
        return results


def _run_runs(runs: list[dict[str, Any]], threads: int | None) -> list[dict[str, Any]]:
    import traceback
    import warnings
    t0 = time.perf_counter()
    common = {"host": socket.gethostname(), "pid": os.getpid()}
    try:
        from .backend import init
        from .scene import loads_scene
        from .simulation import Guard, Simulation
        scenes = [loads_scene(r["scene"], r["id"]) for r in runs]
        s0 = scenes[0]
        be = init(arch=s0.arch, precision=s0.precision, threads=threads)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if len(scenes) == 1:
                sim = s0.build_simulation()
            else:
                heights = s0.initial_heights()
                R = len(scenes)
                sim = Simulation(s0.shape, [s.models[0] for s in scenes], s0.solver, seed=[s.seed for s in scenes],
                                 replicas=R, initial=None if heights is None else np.stack([heights] * R))
                if heights is not None and s0.initial.get("relax", True):
                    sim.relax()
            history = sim.run(s0.taps, guard=Guard(enabled=s0.guard))
        seconds = time.perf_counter() - t0
        notes = sorted({f"{w.category.__name__}: {w.message}" for w in caught})
        out = []
        for r, run in enumerate(runs):
            h = {k: (v[:, r] if sim.batched else v).tolist() for k, v in history.items()}
            out.append({"id": run["id"], "status": "ok", "history": h, "seconds": seconds, "replicas": len(runs),
                        "backend": {"arch": be.arch, "precision": be.precision, "threads": be.threads},
                        "warnings": notes, **common})
        return out
    except Exception as e:      # a failed run is a result: the others go on
        err = f"{type(e).__name__}: {e}"
        tb = traceback.format_exc()
        return [{"id": run["id"], "status": "failed", "error": err, "traceback": tb,
                 "seconds": time.perf_counter() - t0, **common} for run in runs]


# ====================================================================== running a sweep
@dataclass
class Failure:
    id: str
    params: dict[str, Any]
    seed: int
    error: str

    def __str__(self) -> str:
        return f"{', '.join(f'{k} = {_fmt(v)}' for k, v in self.params.items())}, seed {self.seed}: {self.error}"


@dataclass
class SweepResult:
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
    from .recorders.files import write_text
    write_text(path, json.dumps(data, indent=1, allow_nan=True) + "\n")


def read_result(directory, run: Run) -> dict[str, Any] | None:
    """The stored result of a run, or None (missing, unreadable or of another scene)."""
    path = Path(directory) / RUNS / f"{run.id}.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if data.get("status") != "ok" or data.get("scene") != run.scene or "history" not in data:
        return None
    return data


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
    task_function  what runs one task (default ``run_task``)
    """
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
    todo, skipped, failures = [], 0, []
    for run in sweep.runs:
        if not force and read_result(directory, run) is not None:
            skipped += 1
            continue
        todo.append(run)
    by_id = {r.id: r for r in sweep.runs}
    computed: list[str] = []
    tasks = _tasks(todo, sweep.batch, sweep.threads)
    bar = _bar(len(todo), progress, sweep.name, skipped)
    if skipped:
        bar.say(f"{sweep.name}: {skipped} of {len(sweep.runs)} runs already done in {directory}")

    def handle(result: dict[str, Any]) -> None:
        run = by_id[result["id"]]
        meta = {"id": run.id, "sweep": sweep.name, "params": run.params, "seed": run.seed}
        if result["status"] == "ok":
            _write_json(results_dir / f"{run.id}.json", {**meta, **result, "scene": run.scene,
                                                          "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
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
    write_table(directory / SUMMARY, _columns_of(summary))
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
    lines = [f"{', '.join(f'{k} = {_fmt(v)}' for k, v in r.params.items())}: {r.error}"
             for r in list(bad.values())[:5]]
    more = f"; and {len(bad) - 5} more points" if len(bad) > 5 else ""
    raise SweepError(f"{sweep.source}: {n_runs} of {len(sweep.runs)} runs ({len(bad)} of {len(sweep.points)} "
                     f"parameter points) cannot run, so nothing was run: " + "; ".join(lines) + more)


def check_archs(sweep: Sweep) -> None:
    """Raise SweepError, before any work, when the runs name an arch this machine does not
    have (as a run checks it before its folder is made; the drivers are asked, Taichi is
    not started). For sweeps whose runs go to this machine's processes."""
    from . import backend
    archs = sorted({tomllib.loads(r.scene)["backend"]["arch"] for r in sweep.runs if r.scene is not None})
    try:
        backend.check_ti_arch()
        for arch in archs:
            backend._resolve(arch)
    except ValueError as e:
        raise SweepError(f"{sweep.source}: {e}") from None


def _prepare_folder(sweep: Sweep, directory: Path) -> None:
    if directory.exists() and not directory.is_dir():
        raise SweepError(f"{directory} is not a folder")
    if directory.is_dir() and any(directory.iterdir()) and not (directory / MANIFEST).is_file():
        raise SweepError(f"{directory} exists and is not a sweep folder (no {MANIFEST}); choose another output folder")
    (directory / RUNS).mkdir(parents=True, exist_ok=True)
    (directory / FAILED).mkdir(exist_ok=True)
    from . import __version__
    _write_json(directory / MANIFEST, {
        "name": sweep.name, "description": sweep.description, "source": sweep.source, "version": __version__,
        "threads": sweep.threads, "batch": sweep.batch, "columns": list(sweep.columns),
        "runs": [{"id": r.id, "point": r.point, "params": r.params, "seed": r.seed} for r in sweep.runs],
        "sweep_file": sweep.text, "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z")})


def _run_serial(tasks, fn, handle) -> None:
    from . import backend
    before = backend._current
    try:
        for task in tasks:
            for result in fn(task):
                handle(result)
    finally:
        if before is not None and backend._current != before:
            backend.init(arch=before.requested, precision=before.precision, threads=before.threads)


def _run_dask(tasks, fn, handle, scheduler, workers: int, retries: int) -> None:
    distributed = import_distributed()
    import dask
    from contextlib import ExitStack
    with ExitStack() as stack:
        if scheduler is None:
            stack.enter_context(dask.config.set({"distributed.worker.multiprocessing-method": "spawn",
                                                 "distributed.scheduler.allowed-failures": retries}))
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=min(workers, len(tasks)), threads_per_worker=1, processes=True,
                dashboard_address=None, silence_logs=logging.ERROR))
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
        except BaseException:
            client.cancel(list(futures))
            raise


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


# ====================================================================== tables
def build_table(sweep: Sweep, directory) -> dict[str, list[Any]]:
    """The tidy table of the runs that have a result: one row per run and tap, in the
    sweep's order; columns: point, the parameters, seed, k, the measures, run (id)."""
    cols = ["point", *sweep.columns, "seed", "k", *MEASURE_COLUMNS, "run"]
    table: dict[str, list[Any]] = {c: [] for c in cols}
    for run in sweep.runs:
        data = read_result(directory, run) if run.scene is not None else None
        if data is None:
            continue
        h = data["history"]
        T = len(h["k"])
        for c in ("point", *sweep.columns):
            v = run.point if c == "point" else run.params[c]
            table[c].extend([v] * T)
        table["seed"].extend([run.seed] * T)
        for c in ("k", *MEASURE_COLUMNS):
            table[c].extend(h[c])
        table["run"].extend([run.id] * T)
    return table


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (list, tuple)):
        return json.dumps(v)
    if isinstance(v, (np.floating, np.integer)):
        v = v.item()
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def table_csv(table: dict[str, list[Any]]) -> str:
    """A table (columns -> equal-length lists) as CSV text; floats written exactly (repr)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = list(table)
    w.writerow(cols)
    n = len(table[cols[0]]) if cols else 0
    for i in range(n):
        w.writerow([_cell(table[c][i]) for c in cols])
    return buf.getvalue()


def write_table(path: Path, table: dict[str, list[Any]]) -> list[Path]:
    """Write ``table`` as CSV (atomically) and, when pyarrow is installed, as Parquet
    beside it. Returns the files written."""
    from .recorders.files import atomic_path, write_text
    write_text(path, table_csv(table))
    out = [path]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return out
    cols = {}
    for c, values in table.items():
        if any(isinstance(v, (list, tuple, dict)) for v in values):
            values = [None if v is None else json.dumps(v) for v in values]
        cols[c] = values
    pq_path = path.with_suffix(".parquet")
    with atomic_path(pq_path) as tmp:
        pq.write_table(pa.table(cols), tmp)
    out.append(pq_path)
    return out


def read_table(path) -> dict[str, np.ndarray]:
    """A CSV table written by a sweep, as numpy arrays per column (numbers where every
    cell is a number, else strings)."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        return {}
    header, body = rows[0], rows[1:]
    out = {}
    for j, c in enumerate(header):
        cells = [r[j] for r in body]
        for kind in (int, float):
            try:
                out[c] = np.array([kind(x) for x in cells])
                break
            except ValueError:
                continue
        else:
            out[c] = np.array(cells, dtype=object)
    return out


def _columns_of(rows: list[dict[str, Any]]) -> dict[str, list[Any]]:
    cols: dict[str, list[Any]] = {}
    for r in rows:
        for c in r:
            cols.setdefault(c, [])
    return {c: [r.get(c) for r in rows] for c in cols}


def _point_curves(sweep: Sweep, table: dict[str, list[Any]]) -> dict[int, dict[str, np.ndarray]]:
    """point -> {"k": (T,), "V": (runs, T), "l": (runs, T)} (runs cut to their common length)."""
    per: dict[int, dict[str, list[Any]]] = {}
    points = np.asarray(table["point"], dtype=np.int64)
    runs = np.asarray(table["run"], dtype=object)
    for p in dict.fromkeys(points.tolist()):
        idx = np.flatnonzero(points == p)
        ids = list(dict.fromkeys(runs[idx].tolist()))
        curves = {"V": [], "l": [], "k": []}
        for rid in ids:
            j = idx[runs[idx] == rid]
            for c in curves:
                curves[c].append(np.asarray([table[c][i] for i in j], dtype=np.float64))
        T = min(len(x) for x in curves["k"])
        per[p] = {"k": curves["k"][0][:T], "V": np.stack([x[:T] for x in curves["V"]]),
                  "l": np.stack([x[:T] for x in curves["l"]])}
    return per


def mean_curves(sweep: Sweep, table: dict[str, list[Any]]) -> dict[str, list[Any]]:
    """Per parameter point and tap: runs, mean and standard deviation (over runs) of V
    and l, and the standard error of the mean of V."""
    params = {r.point: r.params for r in sweep.runs}
    rows = []
    for p, c in _point_curves(sweep, table).items():
        n = c["V"].shape[0]
        ddof = 1 if n > 1 else 0
        Vm, Vs = c["V"].mean(axis=0), c["V"].std(axis=0, ddof=ddof)
        lm, ls = c["l"].mean(axis=0), c["l"].std(axis=0, ddof=ddof)
        for t, k in enumerate(c["k"]):
            rows.append({"point": p, **params[p], "k": int(k), "runs": n, "V_mean": float(Vm[t]),
                         "V_std": float(Vs[t]), "V_sem": float(Vs[t] / math.sqrt(n)), "l_mean": float(lm[t]),
                         "l_std": float(ls[t])})
    if not rows:
        return {c: [] for c in ("point", *sweep.columns, "k", "runs", "V_mean", "V_std", "V_sem", "l_mean", "l_std")}
    return _columns_of(rows)


def summarize(sweep: Sweep, table: dict[str, list[Any]], failures: Iterable[Failure] = ()) -> list[dict[str, Any]]:
    """One row per parameter point: runs done and failed, taps, V at the last tap (mean
    and spread over runs), the exponent z of V ~ k^z with its error bar
    (``analysis.fit_ensemble``, jackknife over runs; ``fit_power_law`` for one run), the
    fit window and status, and whether a pattern formed (``analysis.detect_pattern``)."""
    from . import analysis
    curves = _point_curves(sweep, table)
    failed_at: dict[int, int] = {}
    ids = {f.id for f in failures}
    for r in sweep.runs:
        if r.id in ids:
            failed_at[r.point] = failed_at.get(r.point, 0) + 1
    params = {}
    for r in sweep.runs:
        params.setdefault(r.point, r.params)
    rows = []
    for p in sorted(params):
        row: dict[str, Any] = {"point": p, **params[p], "runs": 0, "failed": failed_at.get(p, 0), "taps": 0,
                               "V_final_mean": None, "V_final_std": None, "z": None, "z_err": None,
                               "z_sys": None, "fit_k_lo": None, "fit_k_hi": None, "fit_method": None,
                               "fit_status": "no runs", "pattern": None, "growth": None, "note": ""}
        c = curves.get(p)
        if c is not None:
            V, k = c["V"], c["k"]
            n = V.shape[0]
            if k.size:
                row.update(runs=n, taps=int(k[-1]), V_final_mean=float(V[:, -1].mean()),
                           V_final_std=float(V[:, -1].std(ddof=1 if n > 1 else 0)))
            try:
                fit = analysis.fit_ensemble(V, k) if n > 1 else analysis.fit_power_law(V[0], k)
                row.update(fit_status=fit.status, fit_method=fit.method, note=fit.note)
                if fit.ok:
                    row.update(z=fit.z, z_err=fit.z_err, z_sys=fit.z_sys, fit_k_lo=fit.k_range[0],
                               fit_k_hi=fit.k_range[1])
                pt = analysis.detect_pattern(V if n > 1 else V[0], k)
                row.update(pattern=pt.pattern, growth=pt.growth)
            except ValueError as e:
                row.update(fit_status="not_fitted", note=str(e))
        rows.append(row)
    return rows


def format_summary(sweep: Sweep, result: SweepResult) -> str:
    """The summary as printed: one line per parameter point, then the failures."""
    cols = [c for c in sweep.columns if c in sweep.varied] or ["A"]
    head = [*cols, "runs", "taps", "V(last) mean ± sd", "z ± err", "fit"]
    lines = []
    for row in result.summary:
        vals = [_fmt(row[c]) for c in cols]
        runs = f"{row['runs']}" + (f" (+{row['failed']} failed)" if row["failed"] else "")
        V = "" if row["V_final_mean"] is None else f"{row['V_final_mean']:.4g} ± {row['V_final_std']:.2g}"
        z = "" if row["z"] is None else (f"{row['z']:.3g} ± {row['z_err']:.2g}" if row["z_err"] is not None
                                         and math.isfinite(row["z_err"]) else f"{row['z']:.3g}")
        fit = row["fit_status"] + ("" if row["pattern"] is None else ("" if row["pattern"] else ", no pattern"))
        lines.append([*vals, runs, str(row["taps"]), V, z, fit])
    widths = [max(len(h), *(len(l[i]) for l in lines)) if lines else len(h) for i, h in enumerate(head)]
    out = [f"sweep {sweep.name}: {result.done} of {result.total} runs done ({len(result.computed)} computed now, "
           f"{result.skipped} already done, {len(result.failed)} failed) in {result.seconds:.1f} s",
           "  ".join(h.ljust(w) for h, w in zip(head, widths))]
    out += ["  ".join(v.ljust(w) for v, w in zip(l, widths)).rstrip() for l in lines]
    if result.failed:
        out.append(f"failed runs ({len(result.failed)}; their errors are in {result.directory / FAILED}):")
        out += [f"  {f}" for f in result.failed]
    out.append(f"results: {result.directory / RESULTS}, {result.directory / SUMMARY}, "
               f"{result.directory / CURVES}")
    return "\n".join(out)


# ====================================================================== the command
def add_parser(sub):
    from .commands import ARCH_CHOICES, add_progress_flags
    p = sub.add_parser("sweep", help="run a parameter sweep (every combination of the axes, many seeds)",
                       description="Run every combination of a sweep file's axes as a metrics-only run, on a "
                                   "local Dask cluster (default), an existing one (--scheduler) or serially "
                                   "(--serial). Each result is written as soon as it is done; running the "
                                   "sweep again skips the finished runs and retries the failed ones. Writes "
                                   "results.csv (V(k) of every run), mean_curves.csv and summary.csv (z ± error "
                                   "per parameter point) and prints the summary.")
    p.add_argument("sweep", type=Path, help="the sweep file (e.g. assets/sweeps/small.toml)")
    p.add_argument("-o", "--output", type=Path, metavar="DIR", help="the sweep folder (default: sweeps/<name>)")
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
    p.add_argument("--precision", choices=("f32", "f64"), help="overrides backend.precision")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="set a scene key of the base, e.g. --set run.taps=20 (axes still win; repeat for more)")
    p.add_argument("--retries", type=int, default=2, metavar="N",
                   help="times a run is given to another worker when its worker dies (the local cluster's "
                        "allowed-failures; an existing cluster keeps its own) (default 2)")
    p.add_argument("--force", action="store_true", help="run again the runs that already have a result")
    p.add_argument("--list", action="store_true", help="list the runs and whether each is done; run nothing")
    add_progress_flags(p)
    p.set_defaults(func=main)
    return p


def main(args) -> int:
    try:
        return _main(args)
    except SweepError as e:
        print(f"heaplets: error: {e}", file=sys.stderr)
        return 2


def _main(args) -> int:
    from .commands import progress_choice
    from .scene import parse_override
    overrides = dict(parse_override(s) for s in args.set)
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
    result = run_sweep(sweep, out, serial=args.serial, scheduler=args.scheduler, workers=args.workers,
                       retries=args.retries, force=args.force, progress=progress_choice(args))
    print(result.text)
    return result.exit_code
