"""Fig. 3 of Goh & Jacobs: log-log V against k for A = 14.4, 16.0, 17.6, 18.0 on
80 x 80 (the mean of 10 runs each, with their spread), and A = 17.6 on 120 x 120
(5 runs), with the saturation shift Delta log10 V between the two lattices (the
paper: 0.360 measured, 2 log10(120/80) = 0.352 expected).

    python demos/fig3.py              # 80 x 80 from the shared ensemble, 120 x 120 for 100 taps
    python demos/fig3.py --taps2 200  # a longer 120 x 120 run
    python demos/fig3.py --quick      # 48 and 72 sites a side, 40 taps (seconds)
    python demos/fig3.py --from-sweep sweeps/fig3    # the curves of a finished
                                      # `heaplets sweep assets/sweeps/fig3.toml -o sweeps/fig3`

The 80 x 80 curves are those of the ensemble of Fig. 4 (``common.shared_ensemble``: all
A and seeds as one sweep in one batched Simulation, kept in OUT/data/ensemble_80/ and
reused; the 120 x 120 runs in OUT/data/fig3_120/).
The saturation level of a curve is the mean of its ensemble mean <V> over the last
``--late`` taps; the curve is called saturated when ``analysis.find_crossovers``
says so (the late slope is below a quarter of z). Writes OUT/fig3.png,
OUT/data/fig3_curves.csv (k, mean V and its 16/84 % spread per curve) and
OUT/data/fig3_shift.csv; from a sweep folder the same with the run length in their names
(fig3_<taps>.png, fig3_curves_<taps>.csv, fig3_shift_<taps>.csv).
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

STYLE = {14.4: dict(ls=":", color="C0"), 16.0: dict(ls="-.", color="C1"), 17.6: dict(ls="--", color="C2"),
         18.0: dict(ls="-", color="k")}


def curves(ctx, args) -> tuple[list[dict], dict]:
    N2 = 3 * common.QUICK_N // 2 if ctx.quick else 120
    taps2 = common.QUICK_TAPS if ctx.quick else args.taps2
    A2 = 12.0 if ctx.quick else 17.6
    big = common.ensemble(ctx, common.Ensemble(f"fig3_{N2}", N2, taps2, tuple((A2, 101 + i) for i in range(5))))
    data = common.ensemble(ctx, common.shared_ensemble(ctx.quick), saved_only=args.saved_only)
    out = []
    for d, label_N in ((data, int(data["N"])), (big, N2)):
        k = np.asarray(d["k"], dtype=float)
        for a, idx in common.groups(d):
            if label_N == int(data["N"]) and not ctx.quick and a not in common.FIG3_A:
                continue
            if ctx.quick and label_N == int(data["N"]) and a == 5.0:
                continue
            out.append(curve(a, label_N, k, d["V"][:, idx], args.late))
    return out, big


def curve(a: float, N: int, k: np.ndarray, V: np.ndarray, late: int) -> dict:
    """The mean curve of V (taps, runs), its 16-84 % spread, its saturation level (the mean
    of the last ``late`` taps) and where ``analysis.find_crossovers`` puts onset and
    saturation."""
    from taichi_heaplets.analysis import find_crossovers
    cr = find_crossovers(V.T, k)
    late = min(late, len(k))
    return dict(A=a, N=N, runs=V.shape[1], k=k, mean=V.mean(axis=1), lo=np.percentile(V, 16, axis=1),
                hi=np.percentile(V, 84, axis=1), sat=float(V.mean(axis=1)[-late:].mean()), saturated=cr.saturated,
                k_sat=cr.k_saturation, k_on=cr.k_onset)


def curves_from_sweep(folder: Path, late: int) -> list[dict]:
    """The curves of a sweep folder, one per (N, A), the largest lattice last."""
    runs, _summary, _scheme = common.read_sweep(folder)
    groups: dict[tuple[int, float], list[dict]] = {}
    for r in runs.values():
        groups.setdefault((r["N"], r["A"]), []).append(r)
    return [curve(a, N, rs[0]["k"], np.stack([r["V"] for r in rs], axis=1), late)
            for (N, a), rs in sorted(groups.items())]


def plot(cs: list[dict], shift: float, path: Path, quick: bool) -> None:
    plt = common.pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    for c in cs:
        st = dict(STYLE.get(c["A"], dict(ls="-", color="C4")))
        lab = f"A = {c['A']:g}, {c['N']}x{c['N']}, {c['runs']} runs"
        if c["N"] != cs[0]["N"]:
            st.update(marker="o", ms=3, markevery=0.05)
        ax.plot(c["k"], c["mean"], label=lab, lw=1.4, **st)
        ax.fill_between(c["k"], c["lo"], c["hi"], color=st["color"], alpha=0.12, lw=0)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("taps k")
    ax.set_ylabel("V = l$^3$ (mean over runs; band: 16-84 % of runs)")
    ttl = "V against k, xi = 0.2207" + (f";  saturation shift $\\Delta\\log_{{10}}V$ = {shift:.3f}"
                                       if math.isfinite(shift) else "")
    ax.set_title(ttl, fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--taps2", type=int, default=100, help="taps of the 120 x 120 runs (100)")
    p.add_argument("--saved-only", action="store_true",
                   help="use the runs of the 80 x 80 ensemble that are saved; never run it")
    p.add_argument("--late", type=int, default=10, help="taps at the end that give the saturation level (10)")
    p.add_argument("--from-sweep", type=Path, metavar="DIR",
                   help="a finished sweep folder of assets/sweeps/fig3.toml: its curves instead of runs here")
    args = p.parse_args(argv)
    ctx = common.Context(args)
    if args.from_sweep is not None:
        cs = curves_from_sweep(args.from_sweep, args.late)
        suffix = f"_{len(cs[-1]['k'])}"
    else:
        cs, _ = curves(ctx, args)
        suffix = ""
    Aref = cs[-1]["A"]
    small = [c for c in cs if c["A"] == Aref and c["N"] != cs[-1]["N"]]
    shift = math.log10(cs[-1]["sat"] / small[0]["sat"]) if small else math.nan
    expected = 2 * math.log10(cs[-1]["N"] / small[0]["N"]) if small else math.nan
    rows = []
    for c in cs:
        for i, kk in enumerate(c["k"]):
            rows.append([c["A"], c["N"], int(kk), c["mean"][i], c["lo"][i], c["hi"][i]])
    common.write_csv(ctx.data / f"fig3_curves{suffix}.csv", ("A", "N", "k", "V_mean", "V_p16", "V_p84"), rows)
    common.write_csv(ctx.data / f"fig3_shift{suffix}.csv",
                     ("A", "N", "runs", "V_sat", "saturated", "k_onset", "k_saturation", "shift_vs_small",
                      "expected_2dlog10L"),
                     [[c["A"], c["N"], c["runs"], c["sat"], c["saturated"], c["k_on"] or math.nan,
                       c["k_sat"] or math.nan, shift if c is cs[-1] else math.nan,
                       expected if c is cs[-1] else math.nan] for c in cs])
    plot(cs, shift, ctx.out / f"fig3{suffix}.png", ctx.quick)
    ctx.log(f"saturation shift {shift:.3f} (expected {expected:.3f}); "
            + "; ".join(f"A={c['A']:g} N={c['N']}: V_sat={c['sat']:.1f} saturated={c['saturated']}" for c in cs))
    print(f"wrote {ctx.out / f'fig3{suffix}.png'}, {ctx.data / f'fig3_curves{suffix}.csv'} and "
          f"{ctx.data / f'fig3_shift{suffix}.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
