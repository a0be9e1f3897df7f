"""Error against cost of the relaxation's solver settings, and what the slope tolerance
does to heaps over a whole run.

    python demos/accuracy.py              # the study of `heaplets accuracy` on 64 x 64, A = 12,
                                          # and an ensemble of 8 runs x 40 taps per setting
    python demos/accuracy.py --quick      # seconds: tiny lattice, small grid, tiny ensemble

Writes, into OUT (assets/ by default):
  accuracy.png                 log-log error against wall time, one panel per case and error
                               measure, Pareto fronts marked (see taichi_heaplets.accuracy)
  data/accuracy.csv            every setting and case: seconds, CPU seconds, iterations, L1,
                               Linf, relative error of V, mass drift, front membership
  data/accuracy.txt            the table as printed
  accuracy_ensemble.png        V(k) of an ensemble for a few solver settings, and each
                               setting's V over that of the tightest, with error bars
  data/accuracy_ensemble.json  the same numbers

One relaxation compared pointwise with a reference says little about the slope
tolerance: it barely changes L1, but every heap ends up to ``slope_tolerance`` steeper
than s_c, and the saturated V of a long run (one big heap) inherits that as V ~ s^3. The
ensemble shows it against the spread of the runs (the same seeds for every setting).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402


#: (label, SolverParams keywords); the last is the tight one, the explicit scheme as the
#: accuracy study's reference is
ENSEMBLE_SETTINGS = [
    ("defaults (rkl1, c=1, tol=1e-3)", {}),
    ("explicit, c=1, tol=1e-3", {"scheme": "explicit"}),
    ("explicit, c=1, tol=1e-2", {"scheme": "explicit", "slope_tolerance": 1e-2}),
    ("explicit, c=0.5, tol=1e-2", {"scheme": "explicit", "dt_safety": 0.5, "slope_tolerance": 1e-2}),
    ("explicit, c=0.5, tol=1e-3", {"scheme": "explicit", "dt_safety": 0.5}),
    ("tight (explicit, c=0.25, tol=1e-4)", {"scheme": "explicit", "dt_safety": 0.25, "slope_tolerance": 1e-4}),
]
#: the schemes whose grids the study runs: the reference's and the default
SCHEMES = ("explicit", "rkl1")


def ensemble(th, size: int, replicas: int, taps: int, A: float, seed: int, say) -> dict:
    """V(k) of ``replicas`` batched runs per setting, all from the same seeds."""
    out = {"size": size, "replicas": replicas, "taps": taps, "A": A, "seed": seed, "settings": []}
    th.Simulation((8, 8), th.ModelParams(A), seed=seed).step()          # compile outside the timing
    for label, kw in ENSEMBLE_SETTINGS:
        solver = th.SolverParams(**kw)
        sim = th.Simulation((size, size), th.ModelParams(A), solver, seed=list(range(seed, seed + replicas)))
        t0 = time.perf_counter()
        h = sim.run(taps)
        seconds = time.perf_counter() - t0
        out["settings"].append({"label": label, "solver": solver.to_dict(), "seconds": seconds,
                                "iterations_per_tap": float(h["iterations"].mean()),
                                "V": h["V"].tolist()})
        say(f"ensemble {label:<36} {seconds:7.1f} s, {h['iterations'].mean():7.1f} iterations per tap, "
            f"V at k = {taps}: {h['V'][-1].mean():.4g}")
    tight = np.asarray(out["settings"][-1]["V"])
    for s in out["settings"]:
        ratio = np.asarray(s["V"]) / tight                              # (taps, replicas), paired by seed
        s["ratio_mean"] = ratio.mean(axis=1).tolist()
        s["ratio_stderr"] = (ratio.std(axis=1, ddof=1) / np.sqrt(ratio.shape[1])).tolist() \
            if ratio.shape[1] > 1 else [0.0] * ratio.shape[0]
        last = ratio[-max(1, taps // 8):].mean(axis=0)                  # the last eighth of the run, per replica
        s["late_ratio"] = float(last.mean())
        s["late_ratio_stderr"] = float(last.std(ddof=1) / np.sqrt(last.size)) if last.size > 1 else 0.0
    return out


def plot_ensemble(data: dict, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(10, 4), layout="constrained")
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    k = np.arange(1, data["taps"] + 1)
    for s in data["settings"]:
        V = np.asarray(s["V"])
        ax1.loglog(k, V.mean(axis=1), label=f"{s['label']} ({s['seconds']:.0f} s)")
        r, e = np.asarray(s["ratio_mean"]), np.asarray(s["ratio_stderr"])
        ax2.plot(k, r, label=s["label"])
        ax2.fill_between(k, r - e, r + e, alpha=0.2)
    ax1.set_xlabel("tap k")
    ax1.set_ylabel(f"V, mean of {data['replicas']} runs")
    ax1.legend(fontsize=7)
    ax2.axhline(1, color="grey", lw=0.8)
    ax2.set_xscale("log")
    ax2.set_xlabel("tap k")
    ax2.set_ylabel("V / V of the tight setting (same seed), mean +- s.e.")
    fig.suptitle(f"{data['size']} x {data['size']}, A = {data['A']:g}, seeds {data['seed']}.."
                 f"{data['seed'] + data['replicas'] - 1}", fontsize=10)
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--quick", action="store_true", help="tiny lattice, small grid, tiny ensemble (seconds)")
    p.add_argument("--out", type=Path, default=None, help=common.OUT_HELP)
    p.add_argument("--arch", default="cpu", help="Taichi arch (cpu; cuda where a GPU is present)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: all)")
    p.add_argument("--size", type=int, default=64, help="lattice of the study (64)")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per setting (3)")
    p.add_argument("--ensemble-size", type=int, default=64, help="lattice of the ensemble (64)")
    p.add_argument("--replicas", type=int, default=8, help="runs of the ensemble per setting (8)")
    p.add_argument("--ensemble-taps", type=int, default=40, help="taps of the ensemble (40)")
    p.add_argument("--no-ensemble", action="store_true", help="the study only")
    args = p.parse_args(argv)

    import taichi_heaplets as th
    from taichi_heaplets import accuracy as acc

    def say(line):
        print(line, flush=True)

    out = common.out_folder(args.out, args.quick)
    (out / "data").mkdir(parents=True, exist_ok=True)
    if args.quick:
        problem = acc.default_problem((12, 12), taps=2, start_tap=2)
        settings = acc.grid((0.5, 1.0), (1e-2, 1e-3), (16,), ("f64", "f32"), schemes=SCHEMES)
        repeats = 1
    else:
        problem = acc.default_problem((args.size, args.size))
        settings = acc.grid(schemes=SCHEMES)
        repeats = args.repeats
    report = acc.run_accuracy(problem, settings, repeats=repeats, arch=args.arch, threads=args.threads,
                              progress=say)
    table = report.table()
    print(table)
    (out / "data" / "accuracy.txt").write_text(table + "\n")
    report.write_csv(out / "data" / "accuracy.csv")
    report.plot(out / "accuracy.png")
    written = [out / "accuracy.png", out / "data" / "accuracy.csv", out / "data" / "accuracy.txt"]
    if not args.no_ensemble:
        th.init(arch=args.arch, precision="f32", threads=args.threads)
        if args.quick:
            data = ensemble(th, 12, 2, 4, acc.DEFAULT_MODEL.tapping_intensity, 100, say)
        else:
            data = ensemble(th, args.ensemble_size, args.replicas, args.ensemble_taps,
                            acc.DEFAULT_MODEL.tapping_intensity, 100, say)
        for s in data["settings"]:
            say(f"{s['label']:<36} V / V_tight over the last taps: {s['late_ratio']:.4f} "
                f"+- {s['late_ratio_stderr']:.4f}")
        (out / "data" / "accuracy_ensemble.json").write_text(json.dumps(data, indent=1))
        plot_ensemble(data, out / "accuracy_ensemble.png")
        written += [out / "accuracy_ensemble.png", out / "data" / "accuracy_ensemble.json"]
    print("wrote " + ", ".join(map(str, written)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
