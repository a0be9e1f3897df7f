"""The no-pattern threshold A_c(N) by bisection, seed by seed, to large lattices, and
how it moves with the run length.

    python demos/threshold.py --sizes 80 320 --taps 40 100 300        # the run-length study
    python demos/threshold.py --sizes 1280 2560 --taps 40 --trust-bracket \
        --bracket 0.85 1.1 --rounds 4                                  # the large lattices
    python demos/threshold.py --redraw                                 # the figure and table again
    python demos/threshold.py --quick                                  # N = 20, 24 (seconds)

Each seed's threshold is bracketed: a pattern forms at the low end, none at the high end
(run first unless --trust-bracket; --bracket gives the ends as multiples of the
hop-range estimate sqrt(0.85 N/xi), docs/MODEL.md). Every round runs one batched
Simulation through the run loop, one replica per seed at the midpoint of that seed's
bracket, for --taps taps, and halves each bracket by the verdict of
``analysis.detect_pattern`` (V late in the run at least twice the flat layer's nbar^3,
as demos/finite_size.py decides). A seed's A_c is the midpoint of its last bracket; the
error bar is the standard error over seeds and the bracket's width / sqrt(12) added in
quadrature (a seed's threshold lies anywhere in its bracket).

Every run is kept in OUT/data/threshold/ac_<N>_<taps>.json as it ends, and a run asked
again is read from there, so an interrupted study goes on where it stopped. Writes
OUT/threshold.png (A_c against N with the power-law fit; A_c against the run length)
and adds the rows of method "bisection" to OUT/data/finite_size_Ac.csv (its rows of
demos/finite_size.py's grid method are kept).
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402
from finite_size import XI, predicted  # noqa: E402

COLUMNS = ("N", "A_c", "A_c_err", "seeds", "predicted", "taps", "method")


def verdict(V: np.ndarray, k: np.ndarray, nbar: float) -> bool:
    from taichi_heaplets.analysis import detect_pattern
    return bool(detect_pattern(V, k, reference=nbar ** 3))


class Study:
    """The runs of one (N, taps): read from and written to its JSON file."""

    def __init__(self, path: Path, N: int, taps: int, fresh: bool):
        self.path, self.N, self.taps = path, N, taps
        self.data = {"N": N, "taps": taps, "runs": []}
        if path.is_file() and not fresh:
            self.data = json.loads(path.read_text())

    def find(self, A: float, seed: int) -> dict | None:
        for r in self.data["runs"]:
            if abs(r["A"] - A) < 1e-9 and r["seed"] == seed and r["taps"] >= self.taps:
                return r
        return None

    def run(self, ctx, pairs: list[tuple[float, int]]) -> None:
        """Run the (A, seed) pairs not yet kept, as one batch."""
        import time

        import taichi_heaplets as th
        todo = [(A, s) for A, s in pairs if self.find(A, s) is None]
        if not todo:
            return
        t0 = time.perf_counter()
        sim = th.Simulation(self.N, [th.ModelParams(tapping_intensity=A) for A, _ in todo], seed=[s for _, s in todo],
                            replicas=len(todo))
        nbar = sim.mean_thickness.copy()
        h = sim.run(self.taps)
        seconds = time.perf_counter() - t0
        k = h["k"][:, 0].astype(float)
        for r, (A, s) in enumerate(todo):
            V = h["V"][:, r]
            self.data["runs"].append({"A": A, "seed": s, "taps": self.taps, "formed": verdict(V, k, float(nbar[r])),
                                      "V_last": float(V[-1]), "nbar": float(nbar[r]), "V": V.tolist(),
                                      "batch_seconds": seconds, "batch": len(todo)})
        from taichi_heaplets.recorders.files import write_text
        write_text(self.path, json.dumps(self.data))
        ctx.log(f"N = {self.N}, {self.taps} taps: {', '.join(f'A = {A:g} seed {s}' for A, s in todo)} "
                f"in {seconds:.0f} s")


def decimals(width: float) -> int:
    """Decimals of a bracket's midpoint: two, or enough to resolve a tenth of its width."""
    return max(2, math.ceil(-math.log10(width / 10)))


def midpoint(lo: float, hi: float) -> float:
    """The bracket's midpoint, rounded to ``decimals`` of its width (so a run asked again
    has the A it was saved with)."""
    return float(np.round(0.5 * (lo + hi), decimals(hi - lo)))


def bisect(ctx, study: Study, seeds: list[int], lo: float, hi: float, rounds: int, trust: bool) -> dict:
    """Each seed's bracket halved ``rounds`` times; returns the study's summary."""
    lo_, hi_ = np.full(len(seeds), lo), np.full(len(seeds), hi)
    if not trust:
        study.run(ctx, [(lo, s) for s in seeds] + [(hi, s) for s in seeds])
        for s in seeds:
            if not study.find(lo, s)["formed"] or study.find(hi, s)["formed"]:
                raise SystemExit(f"N = {study.N}, seed {s}: the bracket [{lo}, {hi}] does not hold (a pattern "
                                 f"at {lo}: {study.find(lo, s)['formed']}, at {hi}: {study.find(hi, s)['formed']}); "
                                 "widen --bracket")
    for _ in range(rounds):
        mids = np.array([midpoint(a, b) for a, b in zip(lo_, hi_)])
        study.run(ctx, [(float(m), s) for m, s in zip(mids, seeds)])
        for i, s in enumerate(seeds):
            if study.find(float(mids[i]), s)["formed"]:
                lo_[i] = mids[i]
            else:
                hi_[i] = mids[i]
    per = 0.5 * (lo_ + hi_)
    width = float(np.mean(hi_ - lo_))
    se = float(per.std(ddof=1) / math.sqrt(per.size)) if per.size > 1 else 0.0
    summary = {"A_c_per_seed": per.tolist(), "bracket": [lo_.tolist(), hi_.tolist()], "A_c": float(per.mean()),
               "A_c_err": math.hypot(se, width / math.sqrt(12)), "bracket_width": width,
               "bracket_ends_run": not trust or bool(np.all((lo_ != lo) & (hi_ != hi)))}
    study.data.update(summary)
    from taichi_heaplets.recorders.files import write_text
    write_text(study.path, json.dumps(study.data))
    ctx.log(f"N = {study.N}, {study.taps} taps: A_c = {summary['A_c']:.2f} +- {summary['A_c_err']:.2f} (per seed "
            f"{np.round(per, 2).tolist()}); sqrt(0.85 N/xi) = {predicted(study.N):.2f}")
    return summary


def power_law(N, A, err) -> tuple[float, float, float]:
    """(exponent, its error, prefactor) of A = c N^a by weighted least squares in logs; the
    error scaled up by sqrt(chi^2/dof) where the points scatter more than their bars."""
    x, y = np.log(np.asarray(N, float)), np.log(np.asarray(A, float))
    w = (np.asarray(A, float) / np.maximum(np.asarray(err, float), 1e-12)) ** 2
    X = np.stack([np.ones_like(x), x], axis=1)
    cov = np.linalg.inv(X.T @ (X * w[:, None]))
    beta = cov @ (X.T @ (w * y))
    dof = max(1, len(x) - 2)
    chi2 = float(np.sum(w * (y - X @ beta) ** 2))
    return float(beta[1]), float(math.sqrt(cov[1, 1] * max(1.0, chi2 / dof))), float(math.exp(beta[0]))


def read_rows(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [{**r, "method": r.get("method") or "grid"} for r in common.read_csv(path)]


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--sizes", type=int, nargs="+", default=[80, 320])
    p.add_argument("--taps", type=int, nargs="+", default=[40])
    p.add_argument("--seeds", type=int, default=3, help="seeds 1 ... S (3)")
    p.add_argument("--rounds", type=int, default=5, help="halvings of each bracket (5)")
    p.add_argument("--bracket", type=float, nargs=2, default=[0.8, 1.2],
                   help="the bracket's ends as multiples of sqrt(0.85 N/xi) (0.8 1.2)")
    p.add_argument("--trust-bracket", action="store_true", help="do not run the bracket's ends first")
    p.add_argument("--redraw", action="store_true", help="only the figure and the table, from the saved runs")
    args = p.parse_args(argv)
    ctx = common.Context(args)
    folder = ctx.data / "threshold"
    folder.mkdir(parents=True, exist_ok=True)
    sizes, taps, rounds = ([20, 24], [24], 3) if ctx.quick else (args.sizes, args.taps, args.rounds)
    bracket = (0.65, 1.25) if ctx.quick else args.bracket
    seeds = list(range(1, args.seeds + 1))
    if not args.redraw:
        for N in sizes:
            lo, hi = (round(f * predicted(N), 1) for f in bracket)
            for T in taps:
                bisect(ctx, Study(folder / f"ac_{N}_{T}.json", N, T, ctx.fresh), seeds, lo, hi, rounds,
                       args.trust_bracket)
    studies = [json.loads(f.read_text()) for f in sorted(folder.glob("ac_*_*.json"))]
    studies = [s for s in studies if "A_c" in s]
    table = ctx.data / "finite_size_Ac.csv"
    rows = [r for r in read_rows(table) if r["method"] != "bisection"]
    rows += [{"N": s["N"], "A_c": round(s["A_c"], 4), "A_c_err": round(s["A_c_err"], 4),
              "seeds": len(s["A_c_per_seed"]), "predicted": round(predicted(s["N"]), 4), "taps": s["taps"],
              "method": "bisection"} for s in sorted(studies, key=lambda s: (s["N"], s["taps"]))]
    common.write_csv(table, COLUMNS, [[r[c] for c in COLUMNS] for r in rows])
    fit = draw(ctx, rows)
    if fit:
        ctx.log(f"A_c ~ N^a over N = {fit[3]}-{fit[4]}: a = {fit[0]:.3f} +- {fit[1]:.3f}")
    print(f"wrote {ctx.out / 'threshold.png'} and {table}")
    return 0


def _at_40(rows: list[dict]) -> dict[int, dict]:
    """Per N the row of 40 taps (the shortest runs where none has 40: --quick), by
    bisection where there is one, else the grid's; rows without a threshold left out."""
    best: dict[int, dict] = {}
    rows = [r for r in rows if math.isfinite(float(r["A_c"]))]      # not those that found no threshold
    if not rows:
        return best
    taps = 40 if any(int(r["taps"]) == 40 for r in rows) else min(int(r["taps"]) for r in rows)
    for r in rows:
        if int(r["taps"]) != taps:
            continue
        N = int(r["N"])
        if N not in best or r["method"] == "bisection":
            best[N] = r
    return dict(sorted(best.items()))


def _plain_ticks(axis, values) -> None:
    """Ticks of a log axis at ``values``, written as plain numbers."""
    from matplotlib.ticker import FixedLocator, NullLocator, ScalarFormatter
    axis.set_major_locator(FixedLocator(list(values)))
    axis.set_major_formatter(ScalarFormatter())
    axis.set_minor_locator(NullLocator())


def draw(ctx, rows: list[dict]):
    plt = common.pyplot()
    best = _at_40(rows)
    if len(best) < 2:
        return None
    N = np.array(list(best), float)
    A = np.array([float(r["A_c"]) for r in best.values()])
    err = np.array([max(float(r["A_c_err"]), 1e-3) for r in best.values()])
    a, da, c = power_law(N, A, err)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.2))
    for method, marker in (("grid", "s"), ("bisection", "o")):
        m = [r["method"] == method for r in best.values()]
        if any(m):
            left.errorbar(N[m], A[m], yerr=err[m], fmt=marker, capsize=3, label=f"A_c ({method})")
    NN = np.geomspace(N.min() * 0.8, N.max() * 1.25, 50)
    left.plot(NN, c * NN ** a, "k-", lw=1, label=f"fit: N^{a:.3f} ± {da:.3f}")
    left.plot(NN, np.sqrt(0.85 * NN / XI), "k:", lw=1, label="√(0.85 N/ξ)")
    left.set(xscale="log", yscale="log", xlabel="N (lattice side)", ylabel="A_c", title="no-pattern threshold")
    _plain_ticks(left.xaxis, N)
    _plain_ticks(left.yaxis, np.unique(np.round(np.geomspace(A.min(), A.max(), 5))))
    left.legend(fontsize=8)
    for n in sorted({int(r["N"]) for r in rows if r["method"] == "bisection"}):
        rs = sorted((int(r["taps"]), float(r["A_c"]), float(r["A_c_err"])) for r in rows
                    if r["method"] == "bisection" and int(r["N"]) == n)
        if len(rs) > 1:
            T, Ac, e = map(np.array, zip(*rs))
            right.errorbar(T, Ac / predicted(n), yerr=e / predicted(n), fmt="o-", capsize=3, label=f"N = {n}")
    right.set(xscale="log", xlabel="taps of each run", ylabel="A_c / √(0.85 N/ξ)", title="A_c against the run length")
    _plain_ticks(right.xaxis, sorted({int(r["taps"]) for r in rows if r["method"] == "bisection"}))
    if right.get_legend_handles_labels()[0]:
        right.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(ctx.out / "threshold.png", dpi=110)
    plt.close(fig)
    return a, da, c, int(N.min()), int(N.max())


if __name__ == "__main__":
    sys.exit(main())
