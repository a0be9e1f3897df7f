"""Fig. 4 of Goh & Jacobs: the coarsening exponent z (V ~ k^z) against the tapping
intensity A, with error bars from the spread over runs, and where no pattern forms.

    python demos/fig4.py            # 80 x 80, 22 values of A in [2, 20], 60 taps
    python demos/fig4.py --full     # the paper's ensemble: 10 runs for every A
    python demos/fig4.py --quick    # 48 x 48, three A, 40 taps (seconds)
    python demos/fig4.py --from-sweep sweeps/fig4    # the figure and table of a finished
                                    # `heaplets sweep assets/sweeps/fig4.toml -o sweeps/fig4`

All A and seeds run as one sweep in one batched Simulation (``common.shared_ensemble``,
kept in OUT/data/ensemble_80/; the same ensemble gives Fig. 3). z is ``analysis.fit_ensemble`` (the 20-80 % rise window,
jackknife over runs); a run forms no pattern when V at its end is below twice the
flat layer's nbar^3 (``analysis.detect_pattern``). The exponent of the
structure-factor length L_S is fitted the same way to L_S^3, so it compares with z.
Writes OUT/fig4.png and OUT/data/fig4_z.csv; from a sweep folder OUT/fig4_<taps>.png and
OUT/data/fig4_z_<taps>.csv (the same columns and a ``taps`` column; the sweep records no
structure factor, so z_LS is empty there).
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

COLUMNS = ("A", "runs", "z", "z_err", "z_sys", "status", "k_lo", "k_hi", "pattern_fraction",
           "z_LS", "z_LS_err", "V_end")


def analyse(data: dict) -> list[list]:
    k = np.asarray(data["k"], dtype=np.float64)
    rows = []
    for a, idx in common.groups(data):
        V = data["V"][:, idx]
        fit = common.fit_z(V, k)
        formed = common.pattern(V, k, data["nbar"][idx])
        LS = data["LS"][:, idx]
        zs, zs_err = math.nan, math.nan
        if np.isfinite(LS).all() and (LS > 0).all():
            fs = common.fit_z(LS ** 3, k)
            zs, zs_err = (fs.z, fs.z_err) if fs.ok else (math.nan, math.nan)
        lo, hi = fit.k_range if fit.ok else (math.nan, math.nan)
        rows.append([a, idx.size, fit.z, fit.z_err, fit.z_sys, fit.status, lo, hi, float(formed.mean()),
                     zs, zs_err, float(V[-1].mean())])
    return rows


def from_sweep(folder: Path) -> tuple[list[list], int, int, str]:
    """The rows of ``analyse`` from a sweep folder: its summary.csv (z, its error and fit
    window per A, from ``heaplets sweep``) and results.csv (V(k) of every run, for the
    share of runs that formed a pattern). Returns (rows, N, taps, the relaxation scheme)."""
    runs, summary, scheme = common.read_sweep(folder)

    def num(x):
        return float(x) if x not in ("", None) else math.nan

    rows = []
    N = taps = 0
    for point in summary:
        a = float(point["A"])
        formed = [bool(common.pattern(r["V"][:, None], r["k"], np.array([r["nbar"]]))[0])
                  for r in runs.values() if r["A"] == a]
        N, taps = int(point["N"]), int(point["taps"])
        rows.append([a, int(point["runs"]), num(point["z"]), num(point["z_err"]), num(point["z_sys"]),
                     point["fit_status"], num(point["fit_k_lo"]), num(point["fit_k_hi"]),
                     float(np.mean(formed)) if formed else math.nan, math.nan, math.nan,
                     num(point["V_final_mean"]), taps])
    return rows, N, taps, scheme


def plot(rows: list[list], path: Path, title: str) -> None:
    plt = common.pyplot()
    A = np.array([r[0] for r in rows])
    z = np.array([r[2] for r in rows], dtype=float)
    ze = np.array([r[3] for r in rows], dtype=float)
    zs = np.array([r[9] for r in rows], dtype=float)
    zse = np.array([r[10] for r in rows], dtype=float)
    frac = np.array([r[8] for r in rows], dtype=float)
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(6.4, 6.4), sharex=True, gridspec_kw=dict(height_ratios=(3, 1)))
    ok = np.isfinite(z)
    ax.errorbar(A[ok], z[ok], yerr=np.nan_to_num(ze[ok]), fmt="o", color="C0", capsize=3,
                label="z of V = l$^3$ (jackknife over runs)")
    oks = np.isfinite(zs)
    ax.errorbar(A[oks] + 0.12, zs[oks], yerr=np.nan_to_num(zse[oks]), fmt="s", ms=4, mfc="none", color="C1",
                capsize=2, label="exponent of $L_S^3$ (structure factor)")
    ax.axhline(1.0, color="0.6", lw=0.8, ls=":")
    ymax = np.nanmax(np.r_[z[ok] + np.nan_to_num(ze[ok]), 1.5]) if ok.any() else 2
    for a in A[~ok]:
        ax.plot([a], [0.05 * ymax], "x", color="C3")
    ax.plot([], [], "x", color="C3", label="no fit (no take-off / rise too sudden)")
    ax.set_ylabel("z")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_ylim(0, None)
    bx.plot(A, frac, "o-", color="C2")
    bx.set_ylabel("runs with\na pattern")
    bx.set_xlabel("tapping intensity A")
    bx.set_ylim(-0.05, 1.05)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--full", action="store_true", help="10 runs for every A (the paper's ensemble)")
    p.add_argument("--from-sweep", type=Path, metavar="DIR",
                   help="a finished sweep folder of assets/sweeps/fig4.toml: its z(A) instead of a run here")
    args = p.parse_args(argv)
    ctx = common.Context(args)
    if args.from_sweep is not None:
        rows, N, T, scheme = from_sweep(args.from_sweep)
        common.write_csv(ctx.data / f"fig4_z_{T}.csv", COLUMNS + ("taps",), rows)
        plot(rows, ctx.out / f"fig4_{T}.png",
             f"z against A, {N}x{N}, {T} taps, xi = 0.2207, peak rule 'nearest', relaxation {scheme}")
        for r in rows:
            ctx.log(f"A = {r[0]:5.2f}: z = {r[2]:.3f} +- {r[3]:.3f} ({r[5]}), pattern in {r[8]:.0%} of {r[1]} runs")
        print(f"wrote {ctx.out / f'fig4_{T}.png'} and {ctx.data / f'fig4_z_{T}.csv'}")
        return 0
    parts = common.SHARED_PARTS if args.full and not args.quick else ("base",)
    data = common.ensemble(ctx, common.shared_ensemble(ctx.quick, parts))
    rows = analyse(data)
    common.write_csv(ctx.data / "fig4_z.csv", COLUMNS, rows)
    N, T = int(data["N"]), len(data["k"])
    plot(rows, ctx.out / "fig4.png", f"z against A, {N}x{N}, {T} taps, xi = 0.2207, peak rule 'nearest'")
    for r in rows:
        ctx.log(f"A = {r[0]:5.2f}: z = {r[2]:.3f} +- {r[3]:.3f} ({r[5]}), pattern in {r[8]:.0%} of {r[1]} runs")
    print(f"wrote {ctx.out / 'fig4.png'} and {ctx.data / 'fig4_z.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
