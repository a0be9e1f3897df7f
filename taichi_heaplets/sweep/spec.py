"""Sweep files: reading a sweep (TOML), checking it, and the runs it makes.

A run's scene is checked here, when the sweep is read (``Run.scene`` is None and
``Run.error`` says why when it does not check); ``execute.run_sweep`` refuses to start a
sweep with such a run. The package's docstring describes the file.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import logging
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


def _scene_error():
    from ..scene import SceneError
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
        return ", ".join(f"{k} = {format_value(v)}" for k, v in self.params.items()) + f", seed {self.seed}"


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


def format_value(v: Any) -> str:
    """A parameter's value in labels and texts: floats by %g, lists joined by x."""
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "x".join(format_value(x) for x in v)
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

    from ..params import ModelParams, SolverParams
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


def load_sweep(path, *, overrides=None, runs: int | None = None,
               threads: int | None = None, batch: int | None = None) -> Sweep:
    """Read and check a sweep file. ``overrides`` sets dotted scene keys of the base
    (after ``[base]``; axes still win): a dict (``{"run.taps": 5}``) or KEY=VALUE strings,
    as for ``scene.load_scene``; ``runs`` replaces the runs (seeds) of every grid,
    ``threads`` and ``batch`` replace those of ``[tasks]`` (integers >= 1)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SweepError(f"{path}: cannot read the sweep file ({e.strerror})") from None
    return loads_sweep(text, str(path), base=path.parent, overrides=overrides, runs=runs, threads=threads,
                       batch=batch)


def loads_sweep(text: str, source: str = "<sweep>", *, base: Path | None = None,
                overrides=None, runs: int | None = None,
                threads: int | None = None, batch: int | None = None) -> Sweep:
    """Check a sweep given as TOML text (``base``: the folder paths are relative to)."""
    from ..scene import TABLES, apply_overrides, overrides_dict, parse_scene
    SceneError = _scene_error()
    base = Path(base) if base is not None else Path.cwd()
    try:
        overrides = overrides_dict(overrides)
    except SceneError as e:
        raise SweepError(f"{source}: {e}") from None
    for name, value in (("runs", runs), ("threads", threads), ("batch", batch)):
        if value is not None:
            _int_value(source, "", name, value)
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
        # a grid's key overrides the axes' key of the same scene key, however spelt (N, size)
        given = {_axis_key(k, source, where) for k in g if k not in SEED_KEYS}
        merged = {**{k: v for k, v in axes.items()
                     if k in SEED_KEYS or k in g or _axis_key(k, source, "axes") not in given}, **g}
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
    for key, value in _flatten(overrides or {}).items():
        if key in varied_keys:
            log.warning("%s: %s = %r from the command line is not used: the sweep's axes set it, and the "
                        "axes win", source, key, value)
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
        label = "_".join(f"{c}{format_value(m['params'][c])}" for c in varied) or "run"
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
        from ..runner import check_initial_mass      # as a run checks it before its folder is made
        check_initial_mass(scene)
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
