"""Initial states: the height field a run starts from, before its first tap.

One registry, INITIAL_STATES, serves ``Simulation(initial=...)`` and a scene's
``[initial]`` table alike. An entry is an InitialState: how its options are read and
checked (each error names the key, its value and what is allowed), and how its field
is built.

    random     the paper's state: n uniform in [0, 5] per site, drawn from each
               replica's seed (reference.initial_heights); no options
    file       a field from a .npy file, or the array ``key`` of a .npz file (a snapshot
               of a run works): path, key = "heights", relax = true
    two_heaps  two touching conical heaps on a flat layer (the paper's Fig. 2): radii,
               overlap, slope, background, relax = true

A state is relaxed before the first tap, a file or a construction unless relax = false.
A spec is the name of a state or a dict of its options with ``kind`` ({"kind":
"two_heaps", "overlap": 0.5}); ``read`` checks one and returns it with every default
filled in, ``heights`` builds its field.

To add a state: write the function that builds its field and enter it in
INITIAL_STATES, with ``construction`` where the field follows from the lattice and the
model (``build(shape, model, **options)``, each option given with its default and its
check), else as an InitialState with a reader of its own. No Taichi here.
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from .params import check_choice, check_heights
from .recorders.registry import boolean, check_range, string
from .reference import initial_heights

Check = Callable[[str, Any], Any]


# ---------------------------------------------------------------- the options of a spec
class Options:
    """The options of a spec given to ``Simulation(initial=...)`` (None: the random
    state; the name of a state; a dict of its options with kind): hands them out and
    raises ValueError ("initial: ...") naming what is wrong. A scene's [initial] table
    is read the same way (``get``, ``fail``, ``done``), its errors naming the file."""

    def __init__(self, spec: str | Mapping[str, Any] | None):
        self.data = {"kind": spec} if isinstance(spec, str) else dict(spec or {})

    def fail(self, message: str):
        raise ValueError(f"initial: {message}")

    def get(self, key: str, default: Any = None, check: Check | None = None, required: bool = False) -> Any:
        """The option ``key`` through ``check(key, value)``, or ``default`` where it is not given."""
        if key not in self.data:
            if required:
                self.fail(f"{key} is required")
            return default
        if check is None:
            return self.data[key]
        try:
            return check(key, self.data[key])
        except ValueError as e:
            self.fail(str(e))

    def done(self, allowed: tuple[str, ...], why: str = "") -> None:
        """Refuse any option not in ``allowed`` (``why``: said after the allowed ones)."""
        unknown = [k for k in self.data if k not in allowed]
        if unknown:
            close = difflib.get_close_matches(unknown[0], allowed, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            self.fail(f"unknown key {unknown[0]!r}{hint}; allowed: {', '.join(allowed)}{why}")


# ---------------------------------------------------------------- the registry
@dataclass(frozen=True)
class InitialState:
    """One kind of initial state.

    read    ``read(options, base, shape, replicas, read_file) -> (values, shape)``: its
            options from ``options`` (``Options`` or a scene table), checked, with the
            defaults filled in; ``shape`` is the lattice, None where not given yet (a
            file can give it). ``base``: the folder relative paths are taken from.
    build   ``build(shape, model, seeds, dtype, **options) -> heights``: (N, M), one
            field for every replica, or (R, N, M); ``options``: the spec's but kind and
            relax.
    doc     one line: what the state is.
    seeded  drawn from the replicas' seeds in the Simulation's precision (``random``).
    """

    read: Callable[..., tuple[dict[str, Any], tuple[int, int] | None]]
    build: Callable[..., np.ndarray]
    doc: str
    seeded: bool = False


def construction(build: Callable[..., np.ndarray], params: dict[str, tuple[Any, Check]], doc: str) -> InitialState:
    """An initial state built from the lattice and the model alone, ``build(shape, model,
    **params) -> heights (N, M)``; ``params`` maps each option to (default, check); it
    is relaxed unless relax = false."""
    def read(options, base, shape, replicas, read_file):
        values = {key: options.get(key, default, check) for key, (default, check) in params.items()}
        values["relax"] = options.get("relax", True, boolean)
        return values, shape
    return InitialState(read, lambda shape, model, seeds, dtype, **o: build(shape, model, **o), doc)


def _random(shape, model, seeds, dtype) -> np.ndarray:
    return np.stack([initial_heights(shape, s, dtype) for s in seeds])


def _read_random(options, base, shape, replicas, read_file):
    # relax = false only where given: the default spec stays {"kind": "random"} (a sweep's run
    # ids hash the scene)
    return ({} if options.get("relax", True, boolean) else {"relax": False}), shape


def load_heights(path: Path, key: str = "heights") -> np.ndarray:
    """A height field from a .npy file, or the array ``key`` of a .npz file (a snapshot
    of a run works: its ``heights`` is (R, N, M)). A file that is not such an array (a
    pickle, text, a damaged or truncated file) raises ValueError naming the file."""
    path = Path(path)
    kind = "a .npz archive of arrays" if path.suffix == ".npz" else "a .npy array"
    try:
        a = np.load(path, allow_pickle=False)
        if path.suffix == ".npz":
            if isinstance(a, np.ndarray):
                raise ValueError("it holds one array in .npy format, not an archive; name it .npy")
            with a as f:
                if key not in f.files:
                    held = ", ".join(map(repr, f.files)) or "none"
                    raise ValueError(f"{path} holds no array {key!r} (initial.key); it holds {held}")
                return np.asarray(f[key])
        if not isinstance(a, np.ndarray):
            a.close()
            raise ValueError("it is an archive of arrays in .npz format; name it .npz (and give key)")
        return a
    except OSError as e:
        raise ValueError(f"{path}: cannot read it ({e.strerror or e})") from None
    except Exception as e:      # numpy's, zipfile's and zlib's many ways to say "not this format"
        if isinstance(e, ValueError) and str(e).startswith(f"{path} holds no array"):
            raise
        reason = str(e) or type(e).__name__
        if "pickle" in reason:
            reason = "it is not in NumPy's format, as numpy.save writes it"
        raise ValueError(f"{path} is not {kind} ({reason})") from None


def _file(shape, model, seeds, dtype, path: str, key: str) -> np.ndarray:
    a = load_heights(Path(path), key)
    return a[0] if a.ndim == 3 and a.shape[0] == 1 else a      # one field: every replica starts from it


def _read_file(options, base, shape, replicas, read_file):
    """path (.npy or .npz, relative to ``base``), key, relax; unless ``read_file`` is
    False and the lattice is given, the file is read and must hold heights (N, M), or
    (R, N, M) for R replicas (or 1): its lattice is the run's where none is given."""
    raw = options.get("path", check=string, required=True)
    if not raw.strip():
        options.fail(f"path = {raw!r} is not allowed; give a .npy or .npz file")
    path = Path(raw).expanduser()
    path = path if path.is_absolute() else (base / path)
    if path.suffix not in (".npy", ".npz"):
        options.fail(f"path = {str(path)!r} is not allowed; give a .npy or .npz file")
    key = options.get("key", "heights", string)
    if path.suffix == ".npy" and key != "heights":
        options.fail(f"key = {key!r} is not allowed with a .npy file, which holds one array; key names an array "
                     "of a .npz archive")
    values: dict[str, Any] = {}
    if not read_file and shape is not None:          # the state is not built: the file is not needed
        values["path"] = str(path.resolve())
        values["key"] = key
        values["relax"] = options.get("relax", True, boolean)
        return values, shape
    if not path.is_file():
        options.fail(f"path = {str(path)!r}: no such file")
    values["path"] = str(path.resolve())
    values["key"] = key
    try:
        a = load_heights(path, values["key"])
    except ValueError as e:
        options.fail(f"path = {str(path)!r}" + str(e).removeprefix(str(path)))
    lattice = tuple(a.shape[-2:]) if a.ndim in (2, 3) else None
    ok_lead = a.ndim == 2 or (a.ndim == 3 and a.shape[0] in (1, replicas or 1))
    if lattice is None or not ok_lead or (shape is not None and lattice != shape):
        want = f"{shape[0]} x {shape[1]}" if shape else "N x M"
        options.fail(f"path = {str(path)!r} holds an array of shape {a.shape}; the lattice needs ({want})"
                     + (f" or ({replicas}, {want})" if replicas else ""))
    try:
        check_heights(a, a.shape, name="heights")
    except ValueError as e:
        options.fail(f"path = {str(path)!r}: {e}")
    values["relax"] = options.get("relax", True, boolean)
    return values, shape or lattice


def two_heaps(shape: tuple[int, int], model, radii=(0.16, 0.11), overlap: float = 0.3,
              slope: float = 1.0, background: float = 1.0) -> np.ndarray:
    """Two conical heaps that touch, side by side along the second axis, on a flat layer
    (the paper's Fig. 2). radii: base radii as fractions of the lattice's shorter side;
    overlap: how far the bases overlap, as a fraction of the smaller radius; slope: the
    flank slope as a fraction of the critical slope tan(theta_c); background: the
    thickness of the flat layer (grains per site)."""
    N, M = shape
    side = min(N, M)
    r1, r2 = radii[0] * side, radii[1] * side
    distance = r1 + r2 - overlap * min(r1, r2)
    ci = (N - 1) / 2
    c1 = (M - 1) / 2 - distance / 2
    ii, jj = np.indices((N, M), dtype=np.float64)
    s = slope * model.critical_slope
    cones = [s * np.maximum(r - np.hypot(ii - ci, jj - cj), 0.0) for r, cj in ((r1, c1), (r2, c1 + distance))]
    return background + np.maximum(*cones)


def _radii(name: str, value: Any) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ValueError(f"{name} = {value!r} is not allowed; give two fractions of the lattice side, "
                         "e.g. [0.16, 0.11]")
    return tuple(check_range(f"{name}[{i}]", v, lo=0, hi=0.5, lo_open=True) for i, v in enumerate(value))


INITIAL_STATES: dict[str, InitialState] = {
    "random": InitialState(_read_random, _random, "the paper's: n uniform in [0, 5] per site from the seed",
                           seeded=True),
    "file": InitialState(_read_file, _file, "heights from a .npy or .npz file"),
    "two_heaps": construction(
        two_heaps,
        {"radii": ((0.16, 0.11), _radii),
         "overlap": (0.3, lambda n, v: check_range(n, v, lo=0, hi=1)),
         "slope": (1.0, lambda n, v: check_range(n, v, lo=0, hi=1)),
         "background": (1.0, lambda n, v: check_range(n, v, lo=0))},
        "two touching conical heaps on a flat layer (the paper's Fig. 2)"),
}


# ---------------------------------------------------------------- reading and building
def read(options, base: Path | None = None, shape: tuple[int, int] | None = None, replicas: int | None = None,
         read_file: bool = True) -> tuple[dict[str, Any], tuple[int, int] | None]:
    """The checked spec of the initial state that ``options`` describes (an ``Options``,
    or a scene's [initial] table), every default filled in, and the lattice (``shape``,
    or the one a file gives). ``base``: the folder of relative paths (the working
    folder by default); ``read_file=False`` leaves a file unread when ``shape`` is given."""
    kind = options.get("kind", "random", lambda n, v: check_choice(n, v, tuple(INITIAL_STATES)))
    values, shape = INITIAL_STATES[kind].read(options, base or Path.cwd(), shape, replicas, read_file)
    spec = {"kind": kind, **values}
    allowed = tuple(dict.fromkeys((*spec, "relax")))       # every kind takes relax
    options.done(allowed, "" if "kind" in options.data else
                 f" (no kind is given, so it is 'random'; give kind, one of {', '.join(INITIAL_STATES)})")
    return spec, shape


def simulation_spec(initial: Any, shape: tuple[int, int], replicas: int | None) -> dict[str, Any] | None:
    """The checked spec of ``Simulation(initial=initial)``: None (the random state), the
    name of a state or a dict of its options; None where ``initial`` is anything else
    (an array of heights, taken as it is, not relaxed)."""
    if initial is not None and not isinstance(initial, (str, Mapping)):
        return None
    return read(Options(initial), shape=shape, replicas=replicas)[0]


def heights(spec: Mapping[str, Any], shape: tuple[int, int], model, seeds, dtype=np.float64) -> np.ndarray:
    """The field of the initial state ``spec`` (as ``read`` returns it) on the lattice
    ``shape`` under ``model``: (N, M), one field for every replica, or (R, N, M); a
    seeded state draws one field per seed of ``seeds`` in ``dtype``."""
    options = {k: v for k, v in spec.items() if k not in ("kind", "relax")}
    return INITIAL_STATES[spec["kind"]].build(shape, model, seeds, dtype, **options)
