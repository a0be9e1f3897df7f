"""Scene files: a TOML file that says everything about one run.

    name = "demo"
    [lattice]
    size = 128                      # or [N, M]; replicas = R for a batch
    [model]
    tapping_intensity = 16.8        # any ModelParams field; a list of A: one replica each
    [solver]                        # any SolverParams field
    [backend]
    arch = "auto"                   # precision = "f32" | "f64", threads = N
    [run]
    seed = 1
    taps = 40                       # wall_time = seconds, saturation = {...}, progress, guard
    [initial]
    kind = "random"                 # any state of initial.INITIAL_STATES: "file" (path, key, relax), "two_heaps"
    [record.metrics]
    every = 1
    [record.snapshots]
    at = [10, 20, 40]
    [[record.movie]]
    file = "coarsening.mp4"         # every/at/geometric, fps, quality, colormap, range, ...
    every = 1
    [record.stills]
    at = [5, 10, 20, 30]
    panel = true
    [record.structure_factor]       # any kind of recorders.registry.kinds()
    every = 10

``load_scene(path, overrides)`` reads and checks the whole file before any work is
done: an unknown key or a bad value raises ``SceneError`` naming the file, the table,
the key, the value and what is allowed. ``Scene.to_toml()`` writes the scene back out
with every default filled in (the "scene as run" of a run folder). Reading a scene
loads no Taichi.
"""
from __future__ import annotations

import difflib
import logging
import math
import re
import sys
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from . import initial as initial_states
from .initial import load_heights, two_heaps  # noqa: F401  (scene.load_heights, scene.two_heaps)
from .params import ARCHS, PRECISIONS, ModelParams, SolverParams, check_choice, check_int
from .recorders import registry
from .recorders.registry import RecorderSpec, check_range  # noqa: F401  (scene.RecorderSpec, scene.check_range)
from .recorders.registry import boolean as _bool
from .recorders.registry import filename as _filename
from .recorders.registry import frames_name
from .recorders.registry import number as _number
from .recorders.registry import string as _str

if sys.version_info >= (3, 11):
    import tomllib
else:                                       # Python 3.10: the same parser, as the tomli package
    import tomli as tomllib

log = logging.getLogger("taichi_heaplets")

TABLES = ("name", "description", "lattice", "model", "solver", "backend", "run", "initial", "record")
SATURATION_MEASURES = ("V", "l", "peaks", "max_slope")


class SceneError(ValueError):
    """A scene file that cannot be run; the message names the key, the value and what is allowed."""


# ---------------------------------------------------------------- checking tables
class _Table:
    """One table of the scene: hands out its keys and complains about the rest."""

    def __init__(self, data: Any, where: str, source: str):
        self.where, self.source = where, source
        if not isinstance(data, dict):
            self.fail(f"must be a table, got {data!r}")
        self.data = dict(data)
        self.used: set[str] = set()

    def fail(self, message: str):
        raise SceneError(f"{self.source}: [{self.where or 'scene'}] {message}")

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, default: Any = None, check: Callable[[str, Any], Any] | None = None,
            required: bool = False) -> Any:
        self.used.add(key)
        if key not in self.data:
            if required:
                self.fail(f"{key} is required")
            return default
        value = self.data[key]
        if check is None:
            return value
        try:
            return check(key, value)
        except ValueError as e:
            self.fail(str(e))

    def table(self, key: str) -> "_Table":
        return _Table(self.get(key, {}), f"{self.where}.{key}" if self.where else key, self.source)

    def done(self, allowed: tuple[str, ...] | None = None, why: str = "") -> None:
        allowed = tuple(allowed) if allowed is not None else tuple(sorted(self.used))
        unknown = [k for k in self.data if k not in allowed]
        if unknown:
            key = unknown[0]
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            self.fail(f"unknown key {key!r}{hint}; allowed: {', '.join(allowed)}{why}")


def _numbers_of(cls, values: dict[str, Any]) -> None:
    """Every float field of the parameter dataclass ``cls`` given in ``values`` is a number."""
    for f in fields(cls):
        if f.name in values and f.type in ("float", float):
            v = values[f.name]
            for x in (v if isinstance(v, list) else [v]):
                _number(f.name, x)


def _size(name: str, value: Any) -> tuple[int, int]:
    if isinstance(value, list):
        if len(value) != 2:
            raise ValueError(f"{name} = {value!r} is not allowed; give N or [N, M]")
        return check_int(f"{name}[0]", value[0], lo=1, hi=2 ** 15), check_int(f"{name}[1]", value[1], lo=1, hi=2 ** 15)
    n = check_int(name, value, lo=1, hi=2 ** 15)
    return n, n


def _seed_of(replicas: int) -> Callable[[str, Any], int]:
    """The check of [run] seed: replica r runs seed + r, each in [0, 2**32)."""
    def check(name: str, value: Any) -> int:
        try:
            return check_int(name, value, lo=0, hi=2 ** 32 - replicas)
        except ValueError as e:
            if replicas == 1 or "out of range" not in str(e):
                raise
            raise ValueError(f"{e} for {replicas} replicas (replica r runs seed + r)") from None
    return check


def _progress(name: str, value: Any) -> str | bool:
    if value == "auto" or isinstance(value, bool):
        return value
    raise ValueError(f"{name} = {value!r} is not allowed; give \"auto\" (a bar when on a terminal), true or false")


def _positive(name: str, value: Any) -> float:
    return check_range(name, value, lo=0, lo_open=True)


# ---------------------------------------------------------------- the scene
@dataclass(frozen=True)
class Scene:
    """A checked scene. Build one with ``load_scene`` or ``parse_scene``."""

    name: str
    description: str
    shape: tuple[int, int]
    replicas: int | None
    models: tuple[ModelParams, ...]
    solver: SolverParams
    arch: str
    precision: str
    threads: int | None
    seed: int
    taps: int | None
    wall_time: float | None
    saturation: dict[str, Any] | None
    guard: bool
    progress: str | bool
    initial: dict[str, Any]
    recorders: tuple[RecorderSpec, ...]
    source: str = "<scene>"
    checkpoint_every: float = 60.0      # [run] checkpoint_every: seconds of wall time between checkpoints

    # ------------------------------------------------------------ derived
    @property
    def batched(self) -> bool:
        return self.replicas is not None

    def recorders_of(self, kind: str) -> list[RecorderSpec]:
        return [r for r in self.recorders if r.kind == kind]

    def unreached(self) -> list[str]:
        """One message per recorder whose ``at`` lists taps after the run's last tap
        (``run.taps``): nothing is recorded at those taps. A recorder is named by its table,
        with its index where the scene has several of its kind (``[record.stills[1]]``)."""
        if self.taps is None:
            return []
        out = []
        for kind in registry.kinds():
            specs = self.recorders_of(kind.name)
            for i, r in enumerate(specs):
                late = [k for k in r.schedule.at if k > self.taps]
                if late:
                    where = f"record.{kind.name}[{i}]" if len(specs) > 1 else f"record.{kind.name}"
                    out.append(f"{self.source}: [{where}] at = {late} lies beyond the run's last tap "
                               f"(run.taps = {self.taps}): nothing is recorded there")
        return out

    # ------------------------------------------------------------ building
    def init_backend(self):
        """Start Taichi as the scene asks (``taichi_heaplets.init``)."""
        from .backend import init
        return init(arch=self.arch, precision=self.precision, threads=self.threads)

    def initial_heights(self) -> np.ndarray | None:
        """The initial field before relaxation (None: the paper's random state, which the
        Simulation draws from the seed itself)."""
        if initial_states.INITIAL_STATES[self.initial["kind"]].seeded:
            return None
        return initial_states.heights(self.initial, self.shape, self.models[0], seeds=None)

    def build_simulation(self):
        """A Simulation in its initial state (relaxed unless [initial] relax = false). Call
        ``init_backend`` first."""
        from .simulation import Simulation
        model = list(self.models) if self.batched else self.models[0]
        return Simulation(self.shape, model, self.solver, seed=self.seed, replicas=self.replicas,
                          initial=self.initial)

    def with_overrides(self, overrides: dict[str, Any]) -> "Scene":
        """The same scene with dotted keys replaced (``{"run.taps": 5}``), checked again."""
        return parse_scene(apply_overrides(self.to_dict(), overrides), self.source)

    # ------------------------------------------------------------ writing back
    def to_dict(self) -> dict[str, Any]:
        """The scene as a TOML-ready dict, every default filled in."""
        model = self.models[0].to_dict()
        if len({m.tapping_intensity for m in self.models}) > 1:
            model["tapping_intensity"] = [m.tapping_intensity for m in self.models]
        lattice: dict[str, Any] = {"size": list(self.shape)}
        if self.replicas is not None:
            lattice["replicas"] = self.replicas
        backend: dict[str, Any] = {"arch": self.arch, "precision": self.precision}
        if self.threads is not None:
            backend["threads"] = self.threads
        run: dict[str, Any] = {"seed": self.seed}
        if self.taps is not None:
            run["taps"] = self.taps
        if self.wall_time is not None:
            run["wall_time"] = self.wall_time
        if self.saturation is not None:
            run["saturation"] = dict(self.saturation)
        run.update(guard=self.guard, progress=self.progress)
        if self.checkpoint_every != 60.0:      # only where given: a sweep run's id hashes this dict
            run["checkpoint_every"] = self.checkpoint_every
        record: dict[str, Any] = {}
        for r in self.recorders:
            spec = r.to_spec()
            if registry.kind(r.kind).many:
                record.setdefault(r.kind, []).append(spec)
            else:
                record[r.kind] = spec
        return {"name": self.name, "description": self.description, "lattice": lattice, "model": model,
                "solver": self.solver.to_dict(), "backend": backend, "run": run,
                "initial": {k: list(v) if isinstance(v, tuple) else v for k, v in self.initial.items()},
                "record": record}

    def to_toml(self) -> str:
        return dumps_toml(self.to_dict())


def _model(t: _Table, replicas: int | None) -> tuple[tuple[ModelParams, ...], int | None]:
    names = tuple(f.name for f in fields(ModelParams))
    t.done(names)
    d = dict(t.data)
    if "tapping_intensity" not in d:
        t.fail("tapping_intensity (A) is required")
    A = d.pop("tapping_intensity")
    As = A if isinstance(A, list) else [A]
    if not As:
        t.fail("tapping_intensity = [] is not allowed; give a number or a list of numbers (one per replica)")
    if isinstance(A, list):
        if replicas is None:
            replicas = len(As)
        elif replicas != len(As):
            t.fail(f"tapping_intensity lists {len(As)} values but [lattice] replicas = {replicas}; "
                   "give one value per replica or a single value")
    try:
        _numbers_of(ModelParams, {"tapping_intensity": As, **d})
        models = tuple(ModelParams(tapping_intensity=a, **d) for a in As)
    except ValueError as e:
        t.fail(str(e))
    except TypeError as e:
        t.fail(f"bad value: {e}")
    if replicas is not None and len(models) == 1:
        models = models * replicas
    return models, replicas


def _solver(t: _Table) -> SolverParams:
    t.done(tuple(f.name for f in fields(SolverParams)))
    try:
        _numbers_of(SolverParams, t.data)
        return SolverParams(**t.data)
    except ValueError as e:
        t.fail(str(e))


def _saturation(t: _Table) -> dict[str, Any]:
    out = {"measure": t.get("measure", "V", lambda n, v: check_choice(n, v, SATURATION_MEASURES)),
           "window": t.get("window", 20, lambda n, v: check_int(n, v, lo=1)),
           "tolerance": t.get("tolerance", 0.01, _positive),
           "after": t.get("after", 0, lambda n, v: check_int(n, v, lo=0))}
    t.done()
    return out


def _initial(t: _Table, base: Path, shape: tuple[int, int] | None, replicas: int | None,
             read_file: bool = True) -> tuple[dict[str, Any], tuple[int, int] | None]:
    """The [initial] table, through the registry of initial states (``initial.read``)."""
    return initial_states.read(t, base, shape, replicas, read_file)


def _record(t: _Table, replicas: int | None, shape: tuple[int, int]) -> tuple[RecorderSpec, ...]:
    """The [record] table: each kind's table (or list of tables), through the registry;
    a frame style's frames must fit the lattice ``shape`` (``render.frame_size``)."""
    from .render import FrameStyle, frame_size
    out = []
    kinds = registry.kinds()
    for kind in kinds:
        value = t.get(kind.name)
        if value is None:
            continue
        if isinstance(value, list) and not kind.many:
            t.fail(f"{kind.name}: give one [record.{kind.name}] table, not a list")
        for i, item in enumerate(value if isinstance(value, list) else [value]):
            where = f"{kind.name}[{i}]" if isinstance(value, list) else kind.name
            table = _Table(item, f"record.{where}", t.source)
            out.append(registry.parse(kind, table, replicas))
            style = out[-1].options.get("style")
            if isinstance(style, FrameStyle):
                try:
                    frame_size(shape, style, warn=False)
                except ValueError as e:
                    table.fail(str(e))
    t.done(tuple(kind.name for kind in kinds))
    writes = {kind.name: kind.writes for kind in kinds if kind.writes}
    names = [r.options[writes[r.kind]] for r in out if r.kind in writes]
    clash = sorted({n for n in names if names.count(n) > 1})
    if clash:
        t.fail(f"two recorders write {clash[0]!r}; give each movie its own file and each stills its own folder")
    movies = [r.options["file"] for r in out if r.kind == "movie"]
    shared = sorted({(a, b) for a in movies for b in movies if a < b and frames_name(a) == frames_name(b)})
    if shared:
        a, b = shared[0]
        t.fail(f"movies {a!r} and {b!r} would keep their frames in one folder, frames/{frames_name(a)}; "
               "give them names that differ in more than '.' and '_'")
    return tuple(out)


def parse_scene(raw: dict[str, Any], source: str = "<scene>", base: Path | None = None, *,
                read_initial: bool = True) -> Scene:
    """Check a scene dict (as read from TOML) and return the Scene. ``base`` is the folder
    relative file paths are taken from (the scene file's folder). ``read_initial=False``
    leaves an initial file unread (it need not exist) when the lattice size is given: for
    what needs the scene but not its initial state (a movie of a finished run)."""
    base = base or (Path(source).parent if source != "<scene>" else Path.cwd())
    top = _Table(raw, "", source)
    top.done(TABLES)
    name = top.get("name", Path(source).stem if source != "<scene>" else "scene", _filename)
    description = top.get("description", "", _str)

    lattice = top.table("lattice")
    shape = lattice.get("size", None, _size)
    replicas = lattice.get("replicas", None, lambda n, v: check_int(n, v, lo=1, hi=2 ** 16))
    lattice.done(("size", "replicas"))

    if not top.has("model"):
        raise SceneError(f"{source}: [model] is required (at least tapping_intensity = A)")
    models, replicas = _model(top.table("model"), replicas)
    solver = _solver(top.table("solver"))

    be = top.table("backend")
    arch = be.get("arch", "auto", lambda n, v: check_choice(n, v, ARCHS))
    precision = be.get("precision", "f32", lambda n, v: check_choice(n, v, PRECISIONS))
    threads = be.get("threads", None, lambda n, v: check_int(n, v, lo=1, hi=4096))
    be.done()

    run = top.table("run")
    # replica r runs seed + r (Simulation), each in [0, 2**32)
    seed = run.get("seed", 0, _seed_of(replicas or 1))
    taps = run.get("taps", None, lambda n, v: check_int(n, v, lo=0))
    wall_time = run.get("wall_time", None, _positive)
    checkpoint_every = run.get("checkpoint_every", 60.0, _positive)
    saturation = _saturation(run.table("saturation")) if run.has("saturation") else None
    guard = run.get("guard", True, _bool)
    progress = run.get("progress", "auto", _progress)
    run.done(("seed", "taps", "wall_time", "saturation", "guard", "progress", "checkpoint_every"))
    if taps is None and wall_time is None and saturation is None:
        run.fail("needs a length: taps = K, wall_time = seconds, or saturation = {measure, window, tolerance}")

    initial, shape = _initial(top.table("initial"), base, shape, replicas, read_initial)
    if shape is None:
        lattice.fail("size is required (N or [N, M])")
    recorders = _record(top.table("record"), replicas, shape)
    return Scene(name=name, description=description, shape=shape, replicas=replicas, models=models,
                 solver=solver, arch=arch, precision=precision, threads=threads, seed=seed, taps=taps,
                 wall_time=wall_time, saturation=saturation, guard=guard, progress=progress,
                 initial=initial, recorders=recorders, source=source, checkpoint_every=checkpoint_every)


Overrides = Mapping[str, Any] | Iterable[str] | str


def load_scene(path, overrides: Overrides | None = None, *, warn: bool = True,
               read_initial: bool = True) -> Scene:
    """Read and check a scene file. ``overrides`` replaces dotted keys first
    (``{"run.taps": 5, "lattice.size": 32}``, or ``["run.taps=5", "lattice.size=32"]``:
    ``parse_overrides``). With ``warn``, a recorder scheduled after the run's last tap is
    logged as a warning (``Scene.unreached``); ``read_initial`` as for ``parse_scene``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise SceneError(f"{path}: cannot read the scene file ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: not a scene file: not UTF-8 text ({e.reason} at byte {e.start})") from None
    scene = loads_scene(text, str(path), overrides, base=path.parent, read_initial=read_initial)
    if warn:
        for message in scene.unreached():
            log.warning("%s", message)
    return scene


def loads_scene(text: str, source: str = "<scene>", overrides: Overrides | None = None,
                base: Path | None = None, *, read_initial: bool = True) -> Scene:
    """Check a scene given as TOML text; ``overrides`` as for ``load_scene``."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{source}: not valid TOML: {e}") from None
    overrides = overrides_dict(overrides)
    try:
        return parse_scene(apply_overrides(raw, overrides, source), source, base, read_initial=read_initial)
    except SceneError as e:
        dotted = _override_named(str(e), source, overrides)
        if dotted is None:
            raise
        raise SceneError(f"{source}: override {dotted!r}: {str(e)[len(source) + 2:]}") from None


def _override_named(message: str, source: str, overrides: dict[str, Any]) -> str | None:
    """The override whose key a SceneError's message (``_Table.fail``'s "SOURCE: [TABLE]
    ...") is about, or None: its value came from --set, not from the file."""
    if not message.startswith(f"{source}: ["):
        return None
    rest = message[len(source) + 3:]
    end = rest.find("] ")
    if end < 0:
        return None
    where, said = rest[:end], rest[end + 2:]
    # the message's subject: the key it begins with ("dt_safety = 5 is ...", "size[1] = 0 ...",
    # "geometric.start = ..."), or the one an "unknown key 'x'" names; never a key of its
    # "allowed:" list, its "did you mean" or its reasons ("for scheme = ...")
    unknown = re.match(r"unknown key '([^']*)'", said)
    subject = unknown.group(1) if unknown else re.match(r"[A-Za-z_][A-Za-z0-9_]*", said)
    if subject is None:
        return None
    subject = subject if unknown else subject.group(0)
    for dotted in reversed(list(overrides)):
        table, _dot, key = dotted.rpartition(".")
        same = table == where or ("[" not in table and re.sub(r"\[\d+\]", "", where) == table)
        if same and key == subject:
            return dotted
    return None


def overrides_dict(overrides: Overrides | None) -> dict[str, Any]:
    """Overrides as a dict of dotted keys: a mapping as it is, ``--set`` strings (one, or a
    list) through ``parse_overrides``."""
    if overrides is None:
        return {}
    if isinstance(overrides, Mapping):
        return dict(overrides)
    if isinstance(overrides, str):
        overrides = [overrides]
    try:
        texts = list(overrides)
    except TypeError:
        raise SceneError(f"overrides = {overrides!r} is not allowed; give a dict of dotted keys "
                         "({'run.taps': 5}) or KEY=VALUE strings (['run.taps=5'])") from None
    if not all(isinstance(t, str) for t in texts):
        raise SceneError(f"overrides = {overrides!r} is not allowed; give a dict of dotted keys "
                         "({'run.taps': 5}) or KEY=VALUE strings (['run.taps=5'])")
    return parse_overrides(texts)


# ---------------------------------------------------------------- overrides
_BARE_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_.+/-]*")


#: the keys whose relative paths a ``--set`` string takes from the current folder (a scene
#: file's own paths, and those of a sweep's tables, are taken from the file's folder)
CWD_PATHS = ("initial.path",)


def parse_overrides(texts: Iterable[str]) -> dict[str, Any]:
    """``--set`` strings -> a dict of dotted keys (``parse_override``; a later key wins)."""
    return dict(parse_override(t) for t in texts)


def parse_override(text: str) -> tuple[str, Any]:
    """``"run.taps=5"`` -> ("run.taps", 5). The value is read as TOML (``5``, ``1e-3``,
    ``true``, ``"a string"``, ``[32, 48]``, ``{start = 1, factor = 2}``); a bare word that
    TOML does not read (``cpu``, ``per_frame``, ``viridis``) is that string. Anything else
    that is not valid TOML (``[1, 2``, ``12,5``, ``'x``) is a SceneError naming it. A
    relative path given to a key of CWD_PATHS is made absolute from the current folder, as
    a path typed on a command line is read."""
    key, value = _parse_override(text)
    if key in CWD_PATHS:
        value = _from_cwd(value)
    for path_key in CWD_PATHS:          # the same key inside an inline table: --set 'initial={kind = ..., path = ...}'
        table, _, name = path_key.rpartition(".")
        if key == table and isinstance(value, dict) and name in value:
            value = {**value, name: _from_cwd(value[name])}
    return key, value


def _from_cwd(value: Any) -> Any:
    """A relative path (str) made absolute from the current folder, ``~`` expanded;
    anything else (an empty string, not a string) as it is, for the scene to judge."""
    if isinstance(value, str) and value.strip():
        p = Path(value).expanduser()
        return str(p if p.is_absolute() else Path.cwd() / p)
    return value


def _parse_override(text: str) -> tuple[str, Any]:
    """``parse_override`` before CWD_PATHS."""
    key, sep, value = text.partition("=")
    key, value = key.strip(), value.strip()
    if not sep or not key:
        raise SceneError(f"--set {text!r}: give KEY=VALUE, e.g. --set run.taps=10 or --set lattice.size=[32,32]")
    if not value:
        raise SceneError(f"--set {text!r}: {key} has no value; give KEY=VALUE, e.g. --set run.taps=10")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError as e:
        if _BARE_WORD.fullmatch(value):
            return key, value
        reason = str(e).split(" (at ")[0]
        raise SceneError(f"--set {text!r}: the value {value!r} of {key} is not valid TOML ({reason}); give a "
                         "number, true or false, a list such as [32, 48], or a string in double quotes "
                         "(--set 'KEY=\"text\"')") from None


_ENTRY = re.compile(r"^(.+)\[(\d+)\]$")


def apply_overrides(raw: dict[str, Any], overrides: dict[str, Any], source: str = "<scene>") -> dict[str, Any]:
    """A copy of ``raw`` with each dotted key set: into every entry of an array of tables
    (``record.movie.fps``), or into one, by its index (``record.movie[1].fps``; a single
    table is entry 0)."""
    import copy
    out = copy.deepcopy(raw)
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        if _ENTRY.match(parts[0]) and _ENTRY.match(parts[0]).group(1) in TABLES:
            raise SceneError(f"{source}: override {dotted!r}: a top-level table takes no index; an index names an "
                             "entry of an array of tables, such as record.movie[1].fps")
        if _ENTRY.match(parts[-1]):
            raise SceneError(f"{source}: override {dotted!r}: give a key after the index (record.movie[1].fps)")
        if parts[0] not in TABLES:
            raise SceneError(f"{source}: override {dotted!r}: unknown table {parts[0]!r}; allowed: {', '.join(TABLES)}")
        targets = [out]
        for depth, part in enumerate(parts[:-1]):
            entry = _ENTRY.match(part)
            name, index = (entry.group(1), int(entry.group(2))) if entry else (part, None)
            nxt = []
            for t in targets:
                child = t.setdefault(name, {}) if index is None else t.get(name)
                entries = child if isinstance(child, list) else [child]
                if index is None:
                    nxt.extend(entries)
                elif child is None or index >= len(entries):
                    there = "none" if child is None else f"{len(entries)} (indices 0-{len(entries) - 1})"
                    raise SceneError(f"{source}: override {dotted!r}: [{'.'.join(parts[:depth] + [name])}] has no "
                                     f"entry {index}; the scene has {there}")
                else:
                    nxt.append(entries[index])
            targets = nxt
        for t in targets:
            if not isinstance(t, dict):
                raise SceneError(f"{source}: override {dotted!r}: {'.'.join(parts[:-1])} is not a table")
            t[parts[-1]] = value
    return out


# ---------------------------------------------------------------- TOML out
def _toml_key(key: str) -> str:
    return key if key and all(c.isalnum() or c in "_-" for c in key) else _toml_value(key)


_TOML_ESCAPES = {"\\": "\\\\", '"': '\\"', "\n": "\\n", "\t": "\\t", "\r": "\\r", "\b": "\\b", "\f": "\\f"}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + "".join(_TOML_ESCAPES.get(c) or (f"\\u{ord(c):04x}" if registry.control_character(c) else c)
                             for c in v) + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def dumps_toml(data: dict[str, Any]) -> str:
    """Write a scene dict as TOML: tables and arrays of tables down to two levels
    (``[record.movie]``), anything deeper inline."""
    lines: list[str] = []

    def is_tables(v):
        return isinstance(v, list) and v and all(isinstance(x, dict) for x in v)

    def section(path: list[str], d: dict[str, Any]):
        subs = []
        for k, v in d.items():
            if len(path) < 2 and (isinstance(v, dict) or is_tables(v)):
                subs.append((k, v))
            else:
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in subs:
            name = ".".join(_toml_key(p) for p in [*path, k])
            for item in (v if isinstance(v, list) else [v]):
                header_only = isinstance(v, dict) and v and all(isinstance(x, dict) or is_tables(x) for x in v.values())
                if not header_only:     # a table holding only tables needs no header of its own
                    lines.append("")
                    lines.append(f"[[{name}]]" if isinstance(v, list) else f"[{name}]")
                section([*path, k], item)

    section([], data)
    return "\n".join(lines).strip() + "\n"


def __getattr__(name: str):
    """The names of the recorder kinds and initial states, from their registries
    (``RECORDER_KINDS``, ``INITIAL_KINDS``), read when asked for."""
    if name == "RECORDER_KINDS":
        return registry.names()
    if name == "INITIAL_KINDS":
        return tuple(initial_states.INITIAL_STATES)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
