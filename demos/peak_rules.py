"""How the results depend on the reading of n_T, "the altitude of the nearest peak"
(``ModelParams.peak_rule``): z and the pattern verdict at a low and a high A under
"nearest" (the default), "window" (r = 1) and "ascent".

    python demos/peak_rules.py                  # 80 x 80, A = 6.0 and 16.8, 3 seeds, 40 taps
    python demos/peak_rules.py --taps 60 --seeds 10
    python demos/peak_rules.py --quick          # 48 x 48, 40 taps (seconds)

The "nearest" runs are the first taps of the shared 80 x 80 ensemble (same A, same
seeds: ``common.shared_ensemble``, the full one when it is saved) when it holds them,
so they are not run twice. Each other rule is one sweep in one batched Simulation
(OUT/data/peak_rule_<rule>_<N>/; the rule is a model parameter, and replicas of one
Simulation differ only in A and seed). Writes OUT/peak_rules.png and OUT/data/peak_rules.csv.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

RULES = ("nearest", "window", "ascent")


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--taps", type=int, default=40)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("-A", "--intensities", type=float, nargs="+", default=[6.0, 16.8])
    args = p.parse_args(argv)
    ctx = common.Context(args)
    N = common.QUICK_N if ctx.quick else 80
    taps = common.QUICK_TAPS if ctx.quick else args.taps
    As = [5.0, 8.0] if ctx.quick else args.intensities
    seeds = list(range(1, 1 + (2 if ctx.quick else args.seeds)))
    # the full ensemble (10 seeds of every A) when all its runs are saved, else the base one
    full = common.shared_ensemble(False, common.SHARED_PARTS)
    shared = full if not ctx.quick and common.saved(ctx, full) else common.shared_ensemble(ctx.quick)
    curves = {}
    for rule in RULES:
        if rule == "nearest" and shared.N == N and taps <= shared.taps and \
                all((A, s) in shared.runs for A in As for s in seeds) and common.saved(ctx, shared):
            ens = common.first_taps(common.ensemble(ctx, shared), taps)
            pick = [i for i, (a, s) in enumerate(zip(ens["A"], ens["seed"])) if a in As and s in seeds]
            data = {key: (ens[key][:, pick] if np.ndim(ens[key]) == 2 else ens[key]) for key in ("V", "LS", "k")}
            data.update(A=ens["A"][pick], nbar=ens["nbar"][pick])
        else:
            data = common.ensemble(ctx, common.Ensemble(f"peak_rule_{rule}_{N}", N, taps,
                                                        tuple((a, s) for a in As for s in seeds),
                                                        {"peak_rule": rule}))
        curves[rule] = data
    rows = []
    plt = common.pyplot()
    fig, axes = plt.subplots(1, len(As), figsize=(5.0 * len(As), 4.0), squeeze=False)
    for rule, data in curves.items():
        k = np.asarray(data["k"], dtype=float)
        for j, (a, idx) in enumerate(common.groups(data)):
            V = data["V"][:, idx]
            fit = common.fit_z(V, k)
            formed = common.pattern(V, k, data["nbar"][idx])
            rows.append([rule, a, idx.size, fit.z, fit.z_err, fit.status, float(formed.mean()), float(V[-1].mean())])
            ax = axes[0, j]
            lab = f"{rule}: z = {fit.z:.2f} $\\pm$ {fit.z_err:.2f}" if fit.ok else f"{rule}: {fit.status}"
            ax.plot(k, V.mean(axis=1), label=lab)
            ax.fill_between(k, V.min(axis=1), V.max(axis=1), alpha=0.12, lw=0)
            ax.set_title(f"A = {a:g}, {N}x{N}, {idx.size} runs each", fontsize=10)
    for ax in axes[0]:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("taps k")
        ax.set_ylabel("V (mean; band: min-max of runs)")
        ax.legend(fontsize=8, title="peak_rule", title_fontsize=8)
    fig.tight_layout()
    fig.savefig(ctx.out / "peak_rules.png", dpi=110)
    plt.close(fig)
    common.write_csv(ctx.data / "peak_rules.csv",
                     ("peak_rule", "A", "runs", "z", "z_err", "status", "pattern_fraction", "V_end"), rows)
    for r in rows:
        ctx.log(f"{r[0]:8s} A = {r[1]:5.2f}: z = {r[3]:.3f} +- {r[4]:.3f} ({r[5]}), V_end = {r[7]:.1f}")
    print(f"wrote {ctx.out / 'peak_rules.png'} and {ctx.data / 'peak_rules.csv'}")
    return 0 if all(math.isfinite(r[7]) for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
