"""Shared pieces of the figure demos: command line, output folders, ensembles (sweeps
run in this process, each saved run used again), and the analysis of ensembles (z with
its error bar, the no-pattern test, the structure-factor length).

Every demo takes ``--quick`` (tiny lattices, few taps: seconds) and writes its figure
to ``<out>/figN.png`` and its data to ``<out>/data/``; ``<out>`` is ``--out``, else
``assets/`` (the figures of docs/RESULTS.md), or ``runs/quick/`` with ``--quick``, so
that a quick look never overwrites them. An ensemble's runs are kept in its sweep
folder ``<out>/data/<name>/``.
"""
from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from taichi_heaplets.runloop import Callback
from taichi_heaplets.schema import REALISATION

ROOT = Path(__file__).resolve().parent.parent
ASSETS = ROOT / "assets"
QUICK_OUT = ROOT / "runs" / "quick"
#: the lattice and the taps of --quick's ensembles (the shared one, peak_rules, finite_size): the
#: smallest at which a quick run's V(k) takes off and fits a z at each of its intensities
QUICK_N, QUICK_TAPS = 48, 40
OUT_HELP = "folder of the PNGs; data go to OUT/data (default: assets; with --quick: runs/quick)"


def out_folder(out, quick: bool) -> Path:
    """--out, else assets/, or runs/quick/ for a --quick run (the committed figures stay)."""
    return Path(out) if out is not None else (QUICK_OUT if quick else ASSETS)


# ---------------------------------------------------------------- command line
def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=doc)
    p.add_argument("--quick", action="store_true", help="tiny lattices and few taps (seconds)")
    p.add_argument("--out", type=Path, default=None, help=OUT_HELP)
    p.add_argument("--arch", default="cpu", help="Taichi arch (cpu; cuda where a GPU is present)")
    p.add_argument("--threads", type=int, default=2, help="CPU threads (2)")
    p.add_argument("--log", type=Path, default=None, help="progress log file (default: stderr)")
    p.add_argument("--fresh", action="store_true", help="run the saved ensembles' runs again")
    return p


class Context:
    """What a demo needs from its arguments: folders, a log, the backend."""

    def __init__(self, args):
        import taichi_heaplets as th
        self.args = args
        self.quick = bool(args.quick)
        self.out = out_folder(args.out, self.quick)
        self.data = self.out / "data"
        self.data.mkdir(parents=True, exist_ok=True)
        self.fresh = bool(getattr(args, "fresh", False))
        self._log = open(args.log, "a", buffering=1) if args.log else sys.stderr
        self.t0 = time.perf_counter()
        th.init(arch=args.arch, precision="f32", threads=args.threads)

    def log(self, msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')} +{time.perf_counter() - self.t0:7.1f}s] {msg}", file=self._log,
              flush=True)


# ---------------------------------------------------------------- ensembles
PER_TAP = ("V", "l", "LS", "iterations", "unstable")      # (taps, runs) arrays of an ensemble


@dataclass(frozen=True)
class Ensemble:
    """Runs on one N x N lattice for ``taps`` taps that differ only in A and seed:
    ``runs`` holds their (A, seed); ``model`` sets further ModelParams fields of every
    run (e.g. ``{"peak_rule": "window"}``). ``ensemble`` runs it as the sweep of
    ``sweep_text`` into OUT/data/<name>/."""

    name: str
    N: int
    taps: int
    runs: tuple[tuple[float, int], ...]
    model: dict = field(default_factory=dict)

    def sweep_text(self) -> str:
        """The sweep file (TOML) of the runs: one [[grid]] per set of seeds that some A share."""
        seeds: dict[float, list[int]] = {}
        for a, s in self.runs:
            seeds.setdefault(float(a), []).append(int(s))
        grids: dict[tuple[int, ...], list[float]] = {}
        for a, ss in seeds.items():
            grids.setdefault(tuple(ss), []).append(a)
        lines = [f'name = "{self.name}"', "", "[base]", f"lattice.size = {int(self.N)}", f"run.taps = {int(self.taps)}"]
        lines += [f"model.{key} = {json.dumps(value)}" for key, value in self.model.items()]
        for ss, As in grids.items():
            lines += ["", "[[grid]]", f"A = [{', '.join(map(repr, As))}]", f"seeds = [{', '.join(map(str, ss))}]"]
        return "\n".join(lines) + "\n"


def ensemble(ctx: Context, ens: Ensemble, *, saved_only: bool = False) -> dict:
    """The runs of ``ens``: run as a sweep in this process (``sweep.run_sweep``, every run
    not yet saved in one batched Simulation, through ``Simulation.run``) into the sweep
    folder OUT/data/<name>/ (sweep.json, runs/, results.csv, mean_curves.csv, summary.csv),
    whose saved runs are used and not run again (``--fresh`` runs them again); files
    of the earlier format (``earlier_files``) are read instead when they hold every run.
    ``saved_only``: run nothing, use the runs saved so far.

    Returns {"N", "k" (taps,), "A", "seed", "nbar" (runs,), "V", "l", "LS" (the
    structure-factor length), "iterations", "unstable" (the share of sites with dv > 0),
    each (taps, runs)}, the runs in order of (A, seed)."""
    from taichi_heaplets import sweep
    folder = ctx.data / ens.name
    spec = _sweep(ctx, ens)
    results = {run.id: sweep.read_result(folder, run) for run in spec.runs}
    if not ctx.fresh and all(results.values()):
        ctx.log(f"{ens.name}: loaded ({len(spec.runs)} runs of {ens.taps} taps from {folder})")
        return _arrays(ens, spec, results)
    earlier = None if ctx.fresh else earlier_files(ctx.data, ens)
    if earlier is not None:
        ctx.log(f"{ens.name}: loaded ({len(spec.runs)} runs of {ens.taps} taps from {ctx.data / ens.name}*.npz)")
        return earlier
    if saved_only:
        if not any(results.values()):
            raise SystemExit(f"{folder} holds no runs of {ens.name} yet; run demos/fig4.py first")
        ctx.log(f"{ens.name}: using the {sum(map(bool, results.values()))} of {len(spec.runs)} runs saved so far")
        return _arrays(ens, spec, results)
    done = sweep.run_sweep(spec, folder, serial=True, force=ctx.fresh, progress=False,
                           task_function=functools.partial(_task, say=ctx.log, label=ens.name))
    if done.failed:
        raise SystemExit(f"{ens.name}: {len(done.failed)} runs failed: {done.failed[0]}")
    ctx.log(f"{ens.name}: {len(done.computed)} runs computed, {done.skipped} were saved ({folder})")
    return _arrays(ens, spec, {run.id: sweep.read_result(folder, run) for run in spec.runs})


def saved(ctx: Context, ens: Ensemble) -> bool:
    """Whether every run of ``ens`` is saved (in its sweep folder or in files of the earlier format)."""
    from taichi_heaplets.sweep import read_result
    return all(read_result(ctx.data / ens.name, run) for run in _sweep(ctx, ens).runs) or \
        earlier_files(ctx.data, ens) is not None


def _sweep(ctx: Context, ens: Ensemble):
    """The checked sweep of ``ens`` on the demo's arch, in f32, on its threads, all runs in one batch."""
    from taichi_heaplets.sweep import loads_sweep
    return loads_sweep(ens.sweep_text(), ens.name, threads=ctx.args.threads, batch=max(1, len(ens.runs)),
                       overrides={"backend.arch": ctx.args.arch, "backend.precision": "f32"})


def first_taps(data: dict, taps: int) -> dict:
    """An ensemble cut to its first ``taps`` taps (the runs are deterministic: the first
    taps of a longer run are the shorter run)."""
    return {**data, "k": data["k"][:taps], **{key: data[key][:taps] for key in PER_TAP}}


def _arrays(ens: Ensemble, spec, results: dict) -> dict:
    """The ensemble's arrays from the sweep's run results (those that are there)."""
    got = sorted((((run.params["A"], run.seed), results[run.id]) for run in spec.runs if results[run.id]),
                 key=lambda x: x[0])
    hist = [r["history"] for _, r in got]
    return {"N": ens.N, "k": np.asarray(hist[0]["k"], dtype=np.float64),
            "A": np.array([a for (a, _), _ in got]), "seed": np.array([s for (_, s), _ in got]),
            "nbar": np.array([r["nbar"] for _, r in got]),
            **{key: np.array([h[name] for h in hist], dtype=np.float64).T
               for key, name in zip(PER_TAP, ("V", "l", "LS", "iterations", "unstable_fraction"))}}


class StructureFactorLength(Callback):
    """A run-loop callback: the structure-factor length L_S of every replica at every tap
    (``analysis.structure_factor_length``); ``values`` is (taps, R)."""

    def __init__(self):
        self.rows: list[np.ndarray] = []

    def handle(self, sim, record) -> None:
        from taichi_heaplets.analysis import structure_factor_length
        self.rows.append(np.atleast_1d(structure_factor_length(sim.heights())))

    @property
    def values(self) -> np.ndarray:
        return np.asarray(self.rows, dtype=np.float64)


class TapLog(Callback):
    """A run-loop callback: a line every ``every`` taps with the time per tap, the time
    left and the relaxation's mean iterations."""

    def __init__(self, say, label: str, taps: int, every: int = 5):
        self.say, self.label, self.taps, self.every = say, label, taps, every

    def initialize(self, sim) -> None:
        self.t0, self.k0 = time.perf_counter(), sim.k

    def handle(self, sim, record) -> None:
        if sim.k % self.every and sim.k != self.taps:
            return
        el = time.perf_counter() - self.t0
        per = el / (sim.k - self.k0)
        self.say(f"{self.label}: k = {sim.k}/{self.taps}, {el:.0f}s, {per:.2f}s/tap, about "
                 f"{per * (self.taps - sim.k):.0f}s left; iterations {np.mean(record['iterations']):.0f}")


def _task(spec: dict, *, say, label: str) -> list[dict]:
    """One task of an ensemble's sweep (the arguments and results of ``sweep.run_task``):
    its runs, which differ only in A and seed, as one batched Simulation from the random
    initial state, through ``Simulation.run`` with the scene's guard; each run's history
    gains "LS" (``StructureFactorLength``) and its result "nbar" (the flat layer's mean
    thickness). An error is raised, not returned: the demo stops."""
    import taichi_heaplets as th
    from taichi_heaplets.scene import loads_scene
    scenes = [loads_scene(r["scene"], r["id"]) for r in spec["runs"]]
    s0 = scenes[0]
    th.init(arch=s0.arch, precision=s0.precision, threads=spec["threads"])
    t0 = time.perf_counter()
    sim = th.Simulation(s0.shape, [s.models[0] for s in scenes], s0.solver, seed=[s.seed for s in scenes])
    say(f"{label}: {len(scenes)} replicas of {s0.shape[0]}x{s0.shape[1]}, {s0.taps} taps (start relaxed in "
        f"{time.perf_counter() - t0:.1f}s)")
    ls = StructureFactorLength()
    history = sim.run(s0.taps, [ls, TapLog(say, label, s0.taps)], guard=th.Guard(enabled=s0.guard))
    seconds = time.perf_counter() - t0
    say(f"{label}: done in {seconds:.0f}s")
    return [{"id": run["id"], "status": "ok", "seconds": seconds, "replicas": len(scenes),
             "nbar": float(sim.mean_thickness[r]), "realisation": REALISATION,
             "history": {**{key: v[:, r].tolist() for key, v in history.items()}, "LS": ls.values[:, r].tolist()}}
            for r, run in enumerate(spec["runs"])]


def earlier_files(data: Path, ens: Ensemble) -> dict | None:
    """The runs of ``ens`` from the ensemble files of the demos' earlier format, when they
    hold every run (else None): DATA/<name>.npz and DATA/<name>_*.npz (such as
    ensemble_80_extra.npz or finite_size_160_seeds3-4.npz), each one batch with its
    settings in ``meta`` (N, A, seeds, model, solver), its saved taps in ``state_k``
    and (taps, runs) arrays of the names in PER_TAP; cut to ``ens.taps``."""
    paths = [data / f"{ens.name}.npz", *sorted(data.glob(f"{ens.name}_*.npz"))]
    columns: dict[tuple[float, int], dict] = {}
    for path in paths:
        if not path.is_file() or path.name.endswith((".tmp.npz", ".previous.npz")):
            continue
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta["N"] != ens.N or meta["model"] != ens.model or meta["solver"] or int(z["state_k"]) < ens.taps:
                continue
            for r, run in enumerate(zip(meta["A"], meta["seeds"])):
                columns.setdefault((float(run[0]), int(run[1])),
                                   {"nbar": float(z["nbar"][r]), **{key: z[key][:ens.taps, r] for key in PER_TAP}})
    runs = sorted(set((float(a), int(s)) for a, s in ens.runs))
    if not runs or not all(run in columns for run in runs):
        return None
    return {"N": ens.N, "k": np.arange(1, ens.taps + 1, dtype=np.float64), "A": np.array([a for a, _ in runs]),
            "seed": np.array([s for _, s in runs]), "nbar": np.array([columns[r]["nbar"] for r in runs]),
            **{key: np.stack([columns[r][key] for r in runs], axis=1).astype(np.float64) for key in PER_TAP}}


# ---------------------------------------------------------------- analysis
def groups(data: dict) -> list[tuple[float, np.ndarray]]:
    """(A, replica indices) for each distinct A of an ensemble, in order of A."""
    A = np.asarray(data["A"])
    return [(float(a), np.flatnonzero(A == a)) for a in sorted(set(A.tolist()))]


def fit_z(V: np.ndarray, k: np.ndarray):
    """fit_ensemble of V (taps, runs) or fit_power_law of one run."""
    from taichi_heaplets.analysis import fit_ensemble, fit_power_law
    V = np.asarray(V, dtype=np.float64)
    if V.ndim == 2 and V.shape[1] >= 2:
        return fit_ensemble(V.T, k)
    return fit_power_law(V.reshape(len(k), -1)[:, 0], k)


def pattern(V: np.ndarray, k: np.ndarray, nbar: np.ndarray):
    """detect_pattern per run with the flat-layer reference nbar**3 (V >= 2 nbar^3 at the
    end of the run: a pattern). Returns a bool array over runs."""
    from taichi_heaplets.analysis import detect_pattern
    V = np.asarray(V, dtype=np.float64)
    return np.array([bool(detect_pattern(V[:, r], k, reference=float(nbar[r]) ** 3)) for r in range(V.shape[1])])


def threshold(As: np.ndarray, seeds: np.ndarray, formed: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The no-pattern threshold of each seed: the midpoint between the largest A that
    formed a pattern and the next A of the grid (which did not). Returns (per-seed A_c,
    mean, standard error of the mean, with the grid's half step added in quadrature
    when only one seed)."""
    per = []
    for s in sorted(set(seeds.tolist())):
        m = seeds == s
        a, f = As[m], formed[m]
        o = np.argsort(a)
        a, f = a[o], f[o]
        if f.all():
            per.append(np.nan)       # above the grid
            continue
        if not f.any():
            per.append(np.nan)       # below the grid
            continue
        i = int(np.flatnonzero(f).max())
        per.append(0.5 * (a[i] + a[i + 1]) if i + 1 < a.size else np.nan)
    per = np.asarray(per)
    good = per[np.isfinite(per)]
    if good.size == 0:
        return per, math.nan, math.nan
    step = float(np.median(np.diff(np.unique(As)))) if np.unique(As).size > 1 else 0.0
    err = good.std(ddof=1) / math.sqrt(good.size) if good.size > 1 else 0.0
    err = math.hypot(err, step / math.sqrt(12) / math.sqrt(good.size))
    return per, float(good.mean()), float(err)


def write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence]) -> None:
    path = Path(path)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([f"{x:.6g}" if isinstance(x, (float, np.floating)) else x for x in r])


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


# ---------------------------------------------------------------- the 80 x 80 ensemble of Figs. 3 and 4
FIG3_A = (14.4, 16.0, 17.6, 18.0)
FIG4_A = (2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 13.0, 14.0, 14.4, 14.8, 15.2, 15.6, 16.0, 16.4, 16.8, 17.2, 17.6,
          18.0, 18.4, 18.8, 19.2, 20.0)
FIG4_FILL_A = (3.0, 5.0, 7.0, 9.0, 11.0)      # the full ensemble's steps of 1 below A = 12


SHARED_PARTS = ("base", "extra", "fill")


def shared_ensemble(quick: bool, parts: Sequence[str] = ("base",)) -> Ensemble:
    """The 80 x 80 ensemble shared by Figs. 3 and 4 ("ensemble_80", 60 taps), made of
    parts: "base" (every A of FIG4_A, with 10 seeds for the A of Fig. 3 and 3 for the
    rest), "extra" (seeds 4-10 of the A with 3 in "base") and "fill" (FIG4_FILL_A, 10
    seeds); all of SHARED_PARTS is the paper's ensemble (10 seeds for every A, steps in A
    of at most 1). Every part runs in the one sweep folder, so a larger ensemble runs
    only the runs it adds. ``quick``: QUICK_N x QUICK_N, QUICK_TAPS taps, a small "base" and no other part."""
    if quick:
        N, taps = QUICK_N, QUICK_TAPS
        runs = {"base": [(a, s) for a in (5.0, 8.0, 12.0) for s in (1, 2)], "extra": [], "fill": []}
    else:
        N, taps = 80, 60
        runs = {"base": [(a, s) for a in FIG4_A for s in range(1, 11 if a in FIG3_A else 4)],
                "extra": [(a, s) for a in FIG4_A if a not in FIG3_A for s in range(4, 11)],
                "fill": [(a, s) for a in FIG4_FILL_A for s in range(1, 11)]}
    return Ensemble("ensemble_80", N, taps, tuple(sorted(r for part in parts for r in runs[part])))


def read_sweep(folder: Path) -> tuple[dict[str, dict], list[dict], str]:
    """A finished ``heaplets sweep`` folder: (its runs, each {A, N, k, V, nbar} with k
    sorted; the rows of summary.csv; the relaxation scheme(s) its runs used, as each run's
    recorded scene names them)."""
    folder = Path(folder)
    with open(folder / "summary.csv", newline="") as f:
        summary = list(csv.DictReader(f))
    runs: dict[str, dict] = {}
    with open(folder / "results.csv", newline="") as f:
        for r in csv.DictReader(f):
            run = runs.setdefault(r["run"], {"A": float(r["A"]), "N": int(r["N"]), "k": [], "V": [],
                                              "nbar": float(r["mass"]) / (int(r["N"]) * int(r["M"]))})
            run["k"].append(int(r["k"]))
            run["V"].append(float(r["V"]))
    for run in runs.values():
        order = np.argsort(run["k"])
        run["k"] = np.asarray(run["k"])[order].astype(np.float64)
        run["V"] = np.asarray(run["V"])[order]
    schemes = set()
    for record in (folder / "runs").glob("*.json"):
        for line in json.loads(record.read_text()).get("scene", "").splitlines():
            if line.startswith("scheme = "):
                schemes.add(line.split("=", 1)[1].strip().strip('"'))
    return runs, summary, ", ".join(sorted(schemes)) or "explicit"
