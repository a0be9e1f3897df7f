"""Shared pieces of the figure demos: command line, output folders, batched ensembles
that save as they go (and continue where a killed run stopped), and the analysis of
ensembles (z with its error bar, the no-pattern test, the structure-factor length).

Every demo takes ``--quick`` (tiny lattices, few taps: seconds) and writes its figure
to ``<out>/figN.png`` and its data to ``<out>/data/`` (``<out>`` is ``assets/`` unless
``--out`` says otherwise).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Sequence

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ASSETS = ROOT / "assets"


# ---------------------------------------------------------------- command line
def parser(doc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=doc)
    p.add_argument("--quick", action="store_true", help="tiny lattices and few taps (seconds)")
    p.add_argument("--out", type=Path, default=ASSETS, help="folder of the PNGs; data go to OUT/data (assets)")
    p.add_argument("--arch", default="cpu", help="Taichi arch (cpu; cuda where a GPU is present)")
    p.add_argument("--threads", type=int, default=2, help="CPU threads (2)")
    p.add_argument("--log", type=Path, default=None, help="progress log file (default: stderr)")
    p.add_argument("--fresh", action="store_true", help="ignore saved ensembles and run them again")
    return p


class Context:
    """What a demo needs from its arguments: folders, a log, the backend."""

    def __init__(self, args):
        import taichi_heaplets as th
        self.args = args
        self.quick = bool(args.quick)
        self.out = Path(args.out)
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
def _meta(N, As, seeds, taps, model_kw, solver_kw) -> str:
    return json.dumps({"N": int(N), "A": [float(a) for a in As], "seeds": [int(s) for s in seeds],
                       "taps": int(taps), "model": model_kw, "solver": solver_kw}, sort_keys=True)


def run_ensemble(ctx: Context, path: Path, N: int, As: Sequence[float], seeds: Sequence[int], taps: int,
                 *, model_kw: dict | None = None, solver_kw: dict | None = None, chunk: int = 5,
                 snap_at: Sequence[int] = ()) -> dict:
    """Replica r is A = As[r], seed = seeds[r], all on one N x N batched Simulation.

    Saves ``path`` (npz) after every ``chunk`` taps: k (taps,), A, seed (R,), nbar (R,),
    V, l, LS (structure-factor length), iterations, unstable (taps, R), seconds
    (taps,), and the state to continue from; a complete file with the same settings
    is loaded instead of run (``--fresh`` runs it again); a shorter one is continued
    and a longer one cut to ``taps`` (the runs are deterministic, so both are exact).
    ``snap_at``: taps whose fields are kept (``field_k<k>``, (R, N, N))."""
    import taichi_heaplets as th
    from taichi_heaplets.analysis import structure_factor_length
    model_kw = dict(model_kw or {})
    solver_kw = dict(solver_kw or {})
    meta = _meta(N, As, seeds, taps, model_kw, solver_kw)
    path = Path(path)
    rows: dict[str, list] = {key: [] for key in ("V", "l", "LS", "iterations", "unstable", "seconds")}
    snaps: dict[str, np.ndarray] = {}
    models = [th.ModelParams(tapping_intensity=float(a), **model_kw) for a in As]
    solver = th.SolverParams(**solver_kw)
    sim = None
    saved = None
    lock = path.with_name(path.stem + ".lock")
    other = _running(lock)
    if other and path.is_file():
        # another process is running this ensemble: take what it has saved, run nothing
        have = saved_taps(path)
        ctx.log(f"{path.name}: being run by process {other}; using the {min(have, taps)} taps saved so far")
        taps = min(have, taps)
    elif other:
        raise SystemExit(f"{path} is being run by process {other} and holds no taps yet")
    if path.is_file() and not ctx.fresh:
        with np.load(path, allow_pickle=False) as z:
            old = json.loads(str(z["meta"]))
            same = {**old, "taps": 0} == {**json.loads(meta), "taps": 0}
            saved = {key: z[key] for key in z.files} if same else None
        if saved is None:
            # other settings under the same name: keep that file, never overwrite it
            keep = path.with_name(f"{path.stem}.previous.npz")
            path.replace(keep)
            ctx.log(f"{path.name}: holds other settings; moved to {keep.name}")
        if saved is not None:
            k0 = int(saved["state_k"])
            if k0 >= taps:
                # the runs are deterministic: the first ``taps`` of a longer run are this run
                for key in ("V", "l", "LS", "iterations", "unstable", "seconds", "k"):
                    saved[key] = saved[key][:taps]
                saved["truncated_from"] = np.array(k0)
                ctx.log(f"{path.name}: loaded ({k0} taps saved, {taps} used, {len(As)} replicas)")
                return saved
            for key in rows:
                rows[key] = list(saved[key][:k0])
            snaps = {key: saved[key] for key in saved if key.startswith("field_k")}
            sim = th.Simulation((N, N), models, solver, seed=list(seeds), initial=saved["state_heights"])
            sim.set_heights(saved["state_heights"], mean_thickness=saved["nbar"])
            sim.k = k0
            ctx.log(f"{path.name}: continuing from k = {k0}")
    if sim is None:
        t = time.perf_counter()
        sim = th.Simulation((N, N), models, solver, seed=list(seeds))
        ctx.log(f"{path.name}: {len(As)} replicas of {N}x{N}, {taps} taps (start relaxed in "
                f"{time.perf_counter() - t:.1f}s)")
    nbar = sim.mean_thickness.copy()

    def save(done: bool):
        out = {key: np.asarray(v, dtype=np.float64) for key, v in rows.items()}
        out.update(snaps)
        out.update(meta=np.array(meta), done=np.array(int(done)), N=np.array(N), A=np.asarray(As, dtype=np.float64),
                   seed=np.asarray(seeds, dtype=np.int64), nbar=nbar, k=np.arange(1, len(rows["V"]) + 1),
                   state_k=np.array(sim.k), state_heights=sim.heights() if sim.batched else sim.heights()[None])
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez_compressed(tmp, **out)
        tmp.replace(path)
        return out

    snap_at = set(int(s) for s in snap_at)
    lock.write_text(str(os.getpid()))
    try:
        return _advance(ctx, path, sim, taps, chunk, snap_at, rows, snaps, save, N)
    finally:
        lock.unlink(missing_ok=True)


def being_run(path: Path) -> int | None:
    """The pid of another live process that is running the ensemble ``path``, or None."""
    path = Path(path)
    return _running(path.with_name(path.stem + ".lock"))


def _running(lock: Path) -> int | None:
    """The pid in a lock file when that process is alive and not this one."""
    try:
        pid = int(lock.read_text().strip())
    except (OSError, ValueError):
        return None
    if pid == os.getpid():
        return None
    try:
        os.kill(pid, 0)
    except OSError:
        return None
    return pid


def _advance(ctx, path, sim, taps, chunk, snap_at, rows, snaps, save, N):
    from taichi_heaplets.analysis import structure_factor_length
    t_start = time.perf_counter()
    k_start = sim.k
    while sim.k < taps:
        n = min(chunk, taps - sim.k)
        for _ in range(n):
            t = time.perf_counter()
            sim.step()
            m = sim.measure()
            h = sim.heights()
            rows["V"].append(m["V"])
            rows["l"].append(m["l"])
            rows["LS"].append(structure_factor_length(h))
            rows["iterations"].append(sim.last_iterations.copy())
            rows["unstable"].append(sim._unstable.to_numpy() / (N * N))
            rows["seconds"].append(time.perf_counter() - t)
            if sim.k in snap_at:
                snaps[f"field_k{sim.k}"] = h.astype(np.float32)
        save(False)
        el = time.perf_counter() - t_start
        left = el / (sim.k - k_start) * (taps - sim.k)
        ctx.log(f"{path.name}: k = {sim.k}/{taps}, {el:.0f}s, {el / (sim.k - k_start):.2f}s/tap, about "
                f"{left:.0f}s left; iterations {np.mean(rows['iterations'][-1]):.0f}")
    ctx.log(f"{path.name}: done in {time.perf_counter() - t_start:.0f}s")
    return save(True)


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


def ensemble_spec(quick: bool, full: bool = False, part: str = "all") -> dict:
    """The 80 x 80 ensemble shared by Figs. 3 and 4: every A of FIG4_A, with 10 seeds for
    the A of Fig. 3 and 3 for the rest, all in one batched Simulation. ``full`` (the
    paper's ensemble): 10 seeds for every A, and the A of FIG4_FILL_A too, so that the
    steps in A are at most 1. It is run in parts, each its own batch: "base" (the
    ensemble without ``full``), "extra" (seeds 4-10 of the A with 3 in "base") and
    "fill" (FIG4_FILL_A, 10 seeds); ``part="all"`` is their union."""
    if quick:
        N, taps = 16, 12
        base = [(a, s) for a in (5.0, 8.0, 12.0) for s in (1, 2)]
        extra, fill = [], []
    else:
        N, taps = 80, 60
        base = [(a, s) for a in FIG4_A for s in range(1, 11 if a in FIG3_A else 4)]
        extra = [(a, s) for a in FIG4_A if a not in FIG3_A for s in range(4, 11)]
        fill = [(a, s) for a in FIG4_FILL_A for s in range(1, 11)]
    parts = {"base": base, "extra": extra if full else [], "fill": fill if full else []}
    runs = sorted(base + parts["extra"] + parts["fill"]) if part == "all" else parts[part]
    return dict(N=N, As=[a for a, _ in runs], seeds=[s for _, s in runs], taps=taps)


PER_REPLICA = ("V", "l", "LS", "iterations", "unstable")


def merge_ensembles(a: dict, b: dict) -> dict:
    """Two ensembles of the same N and taps as one: each replica of a batched
    Simulation runs as it would alone (bit for bit), so a + b is the ensemble run in
    one batch."""
    if int(a["N"]) != int(b["N"]) or not np.array_equal(a["k"], b["k"]):
        raise ValueError("ensembles of different lattices or lengths cannot be merged")
    out = dict(a)
    for key in PER_REPLICA:
        out[key] = np.concatenate([a[key], b[key]], axis=1)
    for key in ("A", "seed", "nbar"):
        out[key] = np.concatenate([a[key], b[key]])
    for key in [k for k in a if k.startswith("field_k") and k in b] + ["state_heights"]:
        out[key] = np.concatenate([a[key], b[key]], axis=0)
    out["seconds"] = np.asarray(a["seconds"]) + np.asarray(b["seconds"])
    return out


def ensemble(ctx: Context, full: bool = False, saved_only: bool = False) -> dict:
    """The shared ensemble (run, continued or loaded). ``saved_only``: never run it,
    use the taps saved so far (another process may be running it). ``full`` runs the
    runs it adds as two more ensembles (``ensemble_80_extra.npz``, ``ensemble_80_fill.npz``)
    and merges the three."""
    parts = [("base", "ensemble_80.npz")]
    if full and not ctx.quick:
        parts += [("extra", "ensemble_80_extra.npz"), ("fill", "ensemble_80_fill.npz")]
    data = None
    for part, name in parts:
        spec = ensemble_spec(ctx.quick, full, part)
        taps = spec["taps"]
        if saved_only:
            have = saved_taps(ctx.data / name)
            if have == 0:
                raise SystemExit(f"{ctx.data / name} holds no taps yet; run demos/fig4.py first")
            taps = min(taps, have)
        got = run_ensemble(ctx, ctx.data / name, spec["N"], spec["As"], spec["seeds"], taps,
                           snap_at=(10, 30, spec["taps"]) if not ctx.quick else ())
        data = got if data is None else merge_ensembles(data, got)
    return data


def saved_taps(path: Path) -> int:
    """Taps saved in an ensemble file (0 when there is none)."""
    path = Path(path)
    if not path.is_file():
        return 0
    try:
        with np.load(path, allow_pickle=False) as z:
            return int(z["state_k"])
    except Exception:
        return 0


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
