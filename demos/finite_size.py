"""Past the paper: how the no-pattern threshold A_c, the power-law range of V(k) and
the structure-factor length depend on the lattice.

    python demos/finite_size.py                       # N = 40, 80, 160; A_c and V(k) at A = 14.4
    python demos/finite_size.py --sizes 40 80 160 320 640 --seeds 4 10 4 4 2 \
        --curve-sizes 160 320 640                     # the runs in docs/RESULTS.md
    python demos/finite_size.py --quick               # N = 20, 32, 40 taps (seconds)

A_c: for each N, a grid of A with several seeds (the sweep OUT/data/finite_size_N/, in
one batched Simulation; asking for more seeds than it holds runs only the added ones); a
run forms no pattern when V at its last tap is below twice the flat layer's nbar^3
(``analysis.detect_pattern``), so A_c is "no pattern within --taps taps". Each
seed's A_c is the midpoint between the largest A of the grid that formed a pattern
and the next one; the error bar is the standard error over seeds (with the grid's
step). The N = 80 runs are the first --taps taps of the shared ensemble of Figs. 3
and 4 (OUT/data/ensemble_80/, with the seeds 4-10 of its "extra" part when those are
saved or more than 3 seeds are asked for N = 80), run here when it is not saved. The hop-range
argument (a flat layer of thickness nbar has dv = A and hops up to xi A^2; the
threshold is where that reaches about 0.85 N) predicts A_c = sqrt(0.85 N / xi).

V(k) against L: the same A (--same-A, 14.4) on each lattice of --curve-sizes
(OUT/data/same_A_<A>_<N>/). Lengths: l = sum n^2 / sum n beside the structure-factor length L_S (``analysis.
structure_factor_length``) through the 80 x 80 ensemble.

Writes OUT/finite_size.png and OUT/data/finite_size_Ac.csv (its rows of method "grid";
the rows of demos/threshold.py, method "bisection", are kept), finite_size_runs.csv,
finite_size_curves.csv.
"""
from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

XI = 0.2207


def predicted(N: float) -> float:
    return math.sqrt(0.85 * N / XI)


def grid(N: int) -> list[float]:
    """A grid from 18 (an N-independent threshold) or below, to past sqrt(0.85 N/xi);
    N = 320: four points at 0.7 ... 1.2 sqrt(0.85 N/xi) (already far above 18); from
    N = 640 on, three at 0.9, 1.0, 1.1 of it (N = 160 and 320 put A_c within 3 % of it,
    and each replica of 640 x 640 costs 16 of 160 x 160)."""
    if N <= 20:
        return [4.0, 6.0, 8.0, 10.0, 12.0]
    if N <= 40:
        return [9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0, 16.0, 17.0]
    if N <= 80:
        return [16.0, 16.8, 17.6, 18.4, 19.2, 20.0]
    c = predicted(N)
    if N >= 640:
        return [round(f * c, 1) for f in (0.9, 1.0, 1.1)]
    if N >= 320:
        return [round(f * c, 1) for f in (0.7, 0.9, 1.05, 1.2)]
    return [round(float(x), 1) for x in np.linspace(min(18.0, 0.75 * c), 1.2 * c, 5)]


def threshold_runs(ctx, N: int, As: list[float], nseeds: int, taps: int) -> dict:
    """Seeds 1 ... nseeds at every A of the grid, as the ensemble finite_size_N: when its
    sweep folder holds seeds 1 ... s of the same grid and taps (s < nseeds), those are
    kept and only seeds s+1 ... nseeds are run (a replica runs in a batch as it would alone)."""
    return common.ensemble(ctx, common.Ensemble(f"finite_size_{N}", N, taps,
                                                tuple((a, s) for a in As for s in range(1, nseeds + 1))))


def thresholds(ctx, sizes, taps, nseeds) -> tuple[list[list], list[list]]:
    rows, runs = [], []
    for N in sizes:
        if N == common.shared_ensemble(ctx.quick).N and not ctx.quick:
            # the shared ensemble's first ``taps`` taps (run here when it is not saved), with
            # seeds 4-10 of its "extra" part when those are saved or more than 3 seeds are asked
            extra = nseeds[N] > 3 or common.saved(ctx, common.shared_ensemble(ctx.quick, ("extra",)))
            shared = common.shared_ensemble(ctx.quick, ("base", "extra") if extra else ("base",))
            data = common.first_taps(common.ensemble(ctx, replace(shared, taps=max(shared.taps, taps))), taps)
            keep = np.flatnonzero(np.asarray(data["A"]) >= 16.0)
        else:
            data = threshold_runs(ctx, N, grid(N), nseeds[N], taps)
            keep = np.arange(len(data["A"]))
        A = np.asarray(data["A"])[keep]
        seeds = np.asarray(data["seed"])[keep]
        k = np.asarray(data["k"], dtype=float)
        formed = common.pattern(data["V"][:, keep], k, np.asarray(data["nbar"])[keep])
        per, mean, err = common.threshold(A, seeds, formed)
        rows.append([N, mean, err, int(np.isfinite(per).sum()), predicted(N), taps])
        for a, s, f, v in zip(A, seeds, formed, data["V"][-1, keep]):
            runs.append([N, a, int(s), int(f), float(v)])
        ctx.log(f"N = {N}: A_c = {mean:.2f} +- {err:.2f} from {np.isfinite(per).sum()} seeds "
                f"(per seed {np.round(per, 2).tolist()}); sqrt(0.85 N/xi) = {predicted(N):.2f}")
    return rows, runs


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--sizes", type=int, nargs="+", default=[40, 80, 160])
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="seeds per A for the threshold: one number, or one per size (2); of more seeds than "
                        "are saved only the added ones run")
    p.add_argument("--taps", type=int, default=40, help="taps of the threshold runs (40)")
    p.add_argument("--same-A", type=float, default=14.4)
    p.add_argument("--curve-sizes", type=int, nargs="*", default=[160])
    p.add_argument("--curve-seeds", type=int, default=2)
    p.add_argument("--curve-taps", type=int, default=60)
    p.add_argument("--skip-thresholds", action="store_true")
    args = p.parse_args(argv)
    ctx = common.Context(args)
    sizes = [20, 32] if ctx.quick else args.sizes
    taps = common.QUICK_TAPS if ctx.quick else args.taps
    nseeds = args.seeds or [2]
    if len(nseeds) not in (1, len(sizes)):
        raise SystemExit(f"--seeds: give one number or one per size ({len(sizes)})")
    nseeds = dict(zip(sizes, nseeds * len(sizes) if len(nseeds) == 1 else nseeds))
    if args.skip_thresholds:
        rows, runs = [], []
        if (ctx.data / "finite_size_Ac.csv").is_file():
            rows = [[int(r["N"]), float(r["A_c"]), float(r["A_c_err"]), int(r["seeds"]), float(r["predicted"]),
                     int(r["taps"])] for r in common.read_csv(ctx.data / "finite_size_Ac.csv")
                    if r.get("method", "grid") == "grid"]
    else:
        rows, runs = thresholds(ctx, sizes, taps, nseeds)
        table = ctx.data / "finite_size_Ac.csv"
        kept = [r for r in common.read_csv(table) if r.get("method") == "bisection"] if table.is_file() else []
        common.write_csv(table, ("N", "A_c", "A_c_err", "seeds", "predicted", "taps", "method"),
                         [[*r, "grid"] for r in rows] + [[r[c] for c in ("N", "A_c", "A_c_err", "seeds", "predicted",
                                                                         "taps", "method")] for r in kept])
        common.write_csv(ctx.data / "finite_size_runs.csv", ("N", "A", "seed", "pattern", "V_end"), runs)

    # V(k) at one A against the lattice size
    curves = []
    shared = common.shared_ensemble(ctx.quick)
    ens = common.ensemble(ctx, shared)
    sameA = 8.0 if ctx.quick else args.same_A
    idx = np.flatnonzero(np.asarray(ens["A"]) == sameA)
    if idx.size:
        curves.append((shared.N, ens["k"], ens["V"][:, idx], ens["l"][:, idx], ens["LS"][:, idx]))
    for N in ([3 * common.QUICK_N // 2] if ctx.quick else args.curve_sizes):
        d = common.ensemble(ctx, common.Ensemble(f"same_A_{sameA:g}_{N}", N,
                                                 common.QUICK_TAPS if ctx.quick else args.curve_taps,
                                                 tuple((sameA, 201 + i) for i in range(args.curve_seeds))))
        curves.append((N, d["k"], d["V"], d["l"], d["LS"]))
    crow = []
    for N, k, V, l, LS in curves:
        fit = common.fit_z(V, np.asarray(k, dtype=float))
        ctx.log(f"A = {sameA:g}, N = {N}: z = {fit.z:.3f} +- {fit.z_err:.3f} over k = {fit.k_range} ({fit.status})")
        for i, kk in enumerate(k):
            crow.append([sameA, N, int(kk), float(V[i].mean()), float(l[i].mean()), float(np.nanmean(LS[i]))])
    common.write_csv(ctx.data / "finite_size_curves.csv", ("A", "N", "k", "V_mean", "l_mean", "LS_mean"), crow)

    plt = common.pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    ax = axes[0]
    if rows:
        Ns = np.array([r[0] for r in rows], dtype=float)
        Ac = np.array([r[1] for r in rows])
        Ae = np.array([r[2] for r in rows])
        ax.errorbar(Ns, Ac, yerr=np.nan_to_num(Ae), fmt="o", capsize=3, label=f"measured ({rows[0][5]} taps)")
        x = np.geomspace(Ns.min() * 0.8, Ns.max() * 1.25, 50)
        ax.plot(x, np.sqrt(0.85 * x / XI), "--", color="0.4", label=r"$\sqrt{0.85\,N/\xi}$ (hop range)")
        good = np.isfinite(Ac) & (Ac > 0)
        if good.sum() >= 2:
            b, a = np.polyfit(np.log(Ns[good]), np.log(Ac[good]), 1)
            ax.plot(x, np.exp(a) * x ** b, ":", color="C3", label=f"fit: A_c ~ N^{b:.2f}")
        ax.axhline(18, color="C2", lw=0.8, label="the paper's 18 (N = 80)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(Ns)
        ax.set_xticklabels([f"{int(n)}" for n in Ns])
        ax.minorticks_off()
        ax.set_yticks([10, 14, 18, 25, 35, 50])
        ax.set_yticklabels(["10", "14", "18", "25", "35", "50"])
        ax.set_xlabel("lattice side N")
        ax.set_ylabel("no-pattern threshold A_c")
        ax.legend(fontsize=8)
    ax.set_title("A_c against lattice size", fontsize=10)
    ax = axes[1]
    for N, k, V, l, LS in curves:
        ax.plot(k, V.mean(axis=1), label=f"{N}x{N}, {V.shape[1]} runs")
        ax.plot(k, V.mean(axis=1) / N ** 2 * 80 ** 2, ":", lw=0.8, color=ax.lines[-1].get_color())
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("taps k")
    ax.set_ylabel("V (solid); V (80/N)$^2$ (dotted)")
    ax.set_title(f"V(k) at A = {sameA:g} on several lattices", fontsize=10)
    ax.legend(fontsize=8)
    ax = axes[2]
    for j, a in enumerate((5.0, 8.0, 12.0) if ctx.quick else (12.0, 14.4, 16.0, 17.6)):
        idx = np.flatnonzero(np.asarray(ens["A"]) == a)
        if not idx.size:
            continue
        c = f"C{j}"
        ax.plot(ens["k"], ens["l"][:, idx].mean(axis=1), color=c, label=f"A = {a:g}: l")
        ax.plot(ens["k"], np.nanmean(ens["LS"][:, idx], axis=1) / 10, "--", color=c, label=f"A = {a:g}: L_S / 10")
    ax.set_xscale("log")
    ax.set_yscale("log")
    if ax.lines:
        ax.legend(fontsize=7, ncol=2)
    ax.set_xlabel("taps k")
    ax.set_ylabel("length")
    ax.set_title(f"l and the structure-factor length L_S ({shared.N}x{shared.N})", fontsize=10)
    fig.tight_layout()
    fig.savefig(ctx.out / "finite_size.png", dpi=110)
    plt.close(fig)
    print(f"wrote {ctx.out / 'finite_size.png'} and {ctx.data / 'finite_size_Ac.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
