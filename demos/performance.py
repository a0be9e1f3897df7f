"""How the cost of a tap grows: with the lattice size N, and with the tap count k.

    python demos/performance.py                 # N = 64 ... 4096, k up to 200 at N = 128
    python demos/performance.py --quick         # seconds: tiny sizes, few taps
    python demos/performance.py --arch cuda --sizes 64,256,1024,4096,16384

Writes assets/perf_tap_vs_N.png, assets/perf_iterations_vs_k.png and their data in
assets/data/performance.json. Each size starts from the paper's initial state
(uniform [0, 5], relaxed) at A = 16.8 and is timed over its first taps (the run loop's
wall time per tap, which ends the run after ``--budget`` seconds); the k sweep follows
one 128 x 128 run as its heaplets coarsen.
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


def time_per_tap(th, sizes, taps: int, budget: float) -> list[dict]:
    from taichi_heaplets.runloop import WallTime
    out = []
    for N in sizes:
        # compile this size's loop layouts outside the timing: a tap of an empty layer
        th.Simulation((N, N), th.ModelParams(tapping_intensity=16.8), initial=np.zeros((N, N))).step()
        t0 = time.perf_counter()
        sim = th.Simulation((N, N), th.ModelParams(tapping_intensity=16.8), seed=1)
        t_init = time.perf_counter() - t0
        h = sim.run(taps, [WallTime(budget)])
        sec, its = h["seconds"], h["iterations"]
        out.append({"N": N, "taps": len(sec), "seconds_per_tap": float(sec.mean()),
                    "iterations_per_tap": float(its.mean()),
                    "seconds_per_iteration": float(sec.sum() / max(its.sum(), 1)),
                    "initial_seconds": t_init})
        print(f"N = {N:5d}: {sec.mean():8.3f} s per tap, {its.mean():6.0f} iterations per tap "
              f"({len(sec)} taps), {1e6 * sec.sum() / max(its.sum(), 1) / (N * N) * 1e3:.2f} ns per site-iteration")
    return out


def cost_over_a_run(th, N: int, taps: int) -> dict:
    sim = th.Simulation((N, N), th.ModelParams(tapping_intensity=16.8), seed=2)
    h = sim.run(taps)
    print(f"N = {N}, {taps} taps: iterations per tap from {h['iterations'][:5].mean():.0f} (first 5) "
          f"to {h['iterations'][-5:].mean():.0f} (last 5); V from {h['V'][0]:.1f} to {h['V'][-1]:.1f}")
    return {key: h[key].tolist() for key in ("k", "iterations", "seconds", "V")}


def plot(per_n: list[dict], run: dict, machine: str, out_dir: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    N = np.array([r["N"] for r in per_n], float)
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.loglog(N, [r["seconds_per_tap"] for r in per_n], "o-", label="seconds per tap")
    ax.loglog(N, [r["seconds_per_iteration"] * 100 for r in per_n], "s--", label="100 x seconds per iteration")
    ref = N ** 2 * per_n[-1]["seconds_per_tap"] / N[-1] ** 2
    ax.loglog(N, ref, ":", color="grey", label=r"$\propto N^2$")
    ax.set_xlabel("lattice size N (N x N)")
    ax.set_ylabel("seconds")
    ax.set_title(f"A = 16.8, first taps from the initial state\n{machine}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "perf_tap_vs_N.png", dpi=120)
    plt.close(fig)
    fig, ax1 = plt.subplots(figsize=(5.5, 4))
    k = np.array(run["k"])
    ax1.semilogx(k, run["iterations"], ".", ms=3, label="relaxation iterations")
    ax1.set_xlabel("tap k")
    ax1.set_ylabel("iterations per tap")
    ax2 = ax1.twinx()
    ax2.loglog(k, run["V"], "-", color="C3", label="V")
    ax2.set_ylabel("V = l^3", color="C3")
    ax1.set_title(f"one 128 x 128 run at A = 16.8\n{machine}", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "perf_iterations_vs_k.png", dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", default="auto")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--sizes", type=lambda s: [int(x) for x in s.split(",")],
                   default=[64, 128, 256, 512, 1024, 2048, 4096])
    p.add_argument("--taps", type=int, default=5, help="taps timed per size (default 5)")
    p.add_argument("--budget", type=float, default=120.0, help="seconds per size at most (default 120)")
    p.add_argument("--run-taps", type=int, default=200, help="taps of the 128 x 128 run (default 200)")
    p.add_argument("--quick", action="store_true", help="tiny sizes and few taps (seconds)")
    p.add_argument("--out", type=Path, default=None, help=common.OUT_HELP)
    args = p.parse_args(argv)
    if args.quick:
        args.sizes, args.taps, args.run_taps = [16, 32], 2, 10
    import taichi_heaplets as th
    from taichi_heaplets.bench import machine
    b = th.init(arch=args.arch, threads=args.threads)
    m = machine()
    label = f"{m['cpu']}, {args.threads or m['cores']} threads, arch {b.arch}"
    per_n = time_per_tap(th, args.sizes, args.taps, args.budget)
    run = cost_over_a_run(th, 128 if not args.quick else 24, args.run_taps)
    out = common.out_folder(args.out, args.quick)
    (out / "data").mkdir(parents=True, exist_ok=True)
    (out / "data" / "performance.json").write_text(json.dumps({"machine": label, "per_N": per_n, "run": run},
                                                              indent=1))
    plot(per_n, run, label, out)
    print(f"wrote {out / 'perf_tap_vs_N.png'}, {out / 'perf_iterations_vs_k.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
