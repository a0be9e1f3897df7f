"""The late-time coarsening exponent: V(k) and the local exponent d ln V / d ln k against k,
from a finished sweep of assets/sweeps/late_1280.toml (A = 14.4 on 1280 x 1280 up to
k = 300, 3 seeds), beside the 1.5 of curvature-driven coarsening (l ~ k^1/2, V = l^3).

    heaplets sweep assets/sweeps/late_1280.toml -o sweeps/late_1280 --workers 1 --threads 2
    python demos/late_exponent.py --from-sweep sweeps/late_1280

The local exponent is ``analysis.local_slope`` (log-binned, 10 bins per decade, a running
mean over 3) of the mean curve and of each run. Writes OUT/late_exponent.png and
OUT/data/late_exponent.csv (per log-bin: k, the local exponent of the mean curve, its
spread over runs; and V_mean).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

CURVATURE = 1.5      # V = l^3 with l ~ k^(1/2)


def exponents(runs: list[dict], bins_per_decade: float = 10.0, smooth: int = 3):
    """(k, the local exponent of the mean curve, its min and max over the runs, the log-bin
    mean V) of runs sharing one k."""
    from taichi_heaplets.analysis import local_slope, log_bin
    k = runs[0]["k"]
    V = np.stack([r["V"] for r in runs])                 # (runs, taps)
    kk, z = local_slope(V, k, bins_per_decade=bins_per_decade, smooth=smooth)
    each = np.array([local_slope(v, k, bins_per_decade=bins_per_decade, smooth=smooth)[1] for v in V])
    kb, Vb, _ = log_bin(V, k, bins_per_decade=bins_per_decade)
    Vm = np.exp(np.interp(np.log(kk), np.log(kb), np.log(Vb)))
    return kk, z, each.min(axis=0), each.max(axis=0), Vm


def plot(runs: list[dict], kk, z, lo, hi, path: Path, title: str) -> None:
    plt = common.pyplot()
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(6.4, 6.4), sharex=True)
    for r in runs:
        ax.plot(r["k"], r["V"], lw=0.8, alpha=0.6)
    ax.plot(runs[0]["k"], np.mean([r["V"] for r in runs], axis=0), "k-", lw=1.6, label="mean over runs")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylabel("V = l$^3$")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    bx.fill_between(kk, lo, hi, color="C0", alpha=0.2, lw=0, label="range over runs")
    bx.plot(kk, z, "C0-", lw=1.6, label="local exponent of the mean curve")
    bx.axhline(CURVATURE, color="C3", ls="--", lw=1, label="1.5: l ~ k$^{1/2}$")
    bx.set_xscale("log")
    bx.set_xlabel("taps k")
    bx.set_ylabel("d ln V / d ln k")
    bx.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--from-sweep", type=Path, required=True, metavar="DIR",
                   help="a finished sweep folder of assets/sweeps/late_1280.toml")
    args = p.parse_args(argv)
    ctx = common.Context(args)
    runs, _summary, scheme = common.read_sweep(args.from_sweep)
    runs = sorted(runs.values(), key=lambda r: r["k"].size)
    N, A, T = runs[0]["N"], runs[0]["A"], int(runs[0]["k"][-1])
    kk, z, lo, hi, Vm = exponents(list(runs))
    common.write_csv(ctx.data / "late_exponent.csv", ("k", "z_local", "z_local_min", "z_local_max", "V_mean"),
                     [[a, b, c, d, e] for a, b, c, d, e in zip(kk, z, lo, hi, Vm)])
    plot(runs, kk, z, lo, hi, ctx.out / "late_exponent.png",
         f"A = {A:g}, {N}x{N}, {len(runs)} runs to k = {T}, relaxation {scheme}")
    late = kk >= kk[-1] / 3
    ctx.log(f"local exponent over the last half decade (k >= {kk[-1] / 3:.0f}): "
            f"{z[late].min():.2f} to {z[late].max():.2f} (mean curve), runs {lo[late].min():.2f} to "
            f"{hi[late].max():.2f}")
    print(f"wrote {ctx.out / 'late_exponent.png'} and {ctx.data / 'late_exponent.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
