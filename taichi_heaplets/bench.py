"""``heaplets bench``: the kernels against the peers a user would pick instead.

For each lattice size N, on the chosen arch and on the same input:

avalanche   iterations of the relaxation: site updates per second, and an effective
            bandwidth counting 8 bytes per site per iteration in float32 (one read,
            one write; 16 in float64); peers: the NumPy reference and, when numba is
            installed, a plain single-threaded ``numba.njit`` loop of the same face-flux
            iteration; and the machine's copy bandwidth (a NumPy copy of a large array).
            The layout column names the relaxation's loop layout and its lanes
            (kernels.lattice, kernels.avalanche). A float32 relaxation moves 16 bytes per
            site, its rounding remainders included: twice the effective figure.
scatter     grains per second of one tap's hops (peer: the NumPy reference).
peaks       sites per second of the n_T search (no peer: the NumPy reference's is in its tap).
tap         whole taps (scatter + relaxation) per second (peer: the NumPy reference,
            run for the same number of relaxation iterations).
schemes     whole taps under each relaxation scheme (``--schemes``), side by side from
            one coarsening layer (``--scheme-state A,TAPS``; default A = 12 after 15
            taps of the explicit scheme; the best of ``--scheme-rounds`` interleaved
            rounds), with the stencil passes per tap and each
            scheme's speed-up on the first; then where the time goes: the
            relaxation and the rest of the tap (n_T, the scatter), seconds per pass,
            and the passes' ratio, the speed-up that fewer passes alone would give.
runs        whole runs under each scheme (``--run-sizes``, ``--run-case A,TAPS``):
            ``Simulation.run`` of TAPS taps at A from the paper's initial state, seed 1,
            side by side (the best of ``--scheme-rounds``), with the mean passes per tap
            over the run: the figure that a run's many states average, where ``schemes``
            takes one state.
launches    at N = 80 (one lattice): an iteration with as many iterations per launch as
            a run uses (``check_interval``, or up to 4096 where a replica's iterations run
            on one thread), against two per launch, and the share of time spent in
            launches; then at N = 8, where a tap, a relaxation and the measures are
            nothing but their launches, each with prepared launches (kernels.prepared)
            and with Taichi's own calls.
batch       10 replicas of 80 x 80 in one Simulation against 10 separate ones: time per
            replica, and whether each replica's field is identical to its separate run.

Ratios are printed beside the figures, with the machine named (CPU model, threads, arch).
The results also go to a JSON file. Ours and the numba loop are timed in alternation
(five rounds, each keeping its best: ``side_by_side``); the rest are medians over
repeats after a warm-up.
"""
from __future__ import annotations

import json
import math
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .recorders.files import timestamp, write_text

DEFAULT_SIZES = (64, 128, 256, 512, 1024, 2048, 4096)
#: the layer of the scheme comparison: taps at this intensity from the paper's initial state
SCHEME_A, SCHEME_AFTER = 12.0, 15
#: interleaved rounds of the scheme comparison (``--scheme-rounds``), the best of which counts
SCHEME_ROUNDS = 2
#: the whole runs' case (``--run-case``): this intensity for this many taps from the paper's initial state
RUN_A, RUN_TAPS = 14.4, 100


# ---------------------------------------------------------------- timing helpers
def _per_call(fn: Callable[[], Any], sync: Callable[[], None], min_time: float) -> float:
    """Seconds per call of ``fn`` over as many calls as fill ``min_time``."""
    calls = 0
    t0 = time.perf_counter()
    while True:
        fn()
        calls += 1
        sync()
        dt = time.perf_counter() - t0
        if dt >= min_time:
            return dt / calls


def timeit(fn: Callable[[], Any], *, min_time: float = 0.3, repeats: int = 3, sync: Callable[[], None] = lambda: None
           ) -> float:
    """Median seconds per call of ``fn`` (after one warm-up call)."""
    fn()
    sync()
    return statistics.median(_per_call(fn, sync, min_time / repeats) for _ in range(repeats))


def quickest(fn: Callable[[], Any], *, rounds: int = 3, budget: float = 2.0) -> float:
    """The least seconds of up to ``rounds`` calls of ``fn``, stopping once they have taken
    ``budget`` seconds in all (a slow peer, such as a NumPy tap of a large lattice, is
    timed once)."""
    best, spent = math.inf, 0.0
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        best, spent = min(best, dt), spent + dt
        if spent >= budget:
            break
    return best


def side_by_side(fns: dict[str, tuple[Callable[[], Any], Callable[[], None]]], *, rounds: int = 5,
                 min_time: float = 0.1) -> dict[str, float]:
    """Seconds per call of each (fn, sync), timed in alternation for ``rounds`` rounds
    of at least ``min_time`` each; each keeps its best round. Other work on a shared
    machine only ever adds time, and alternating exposes every peer to the same
    slowdowns, so the ratios hold where single timings drift by tens of per cent."""
    for fn, sync in fns.values():
        fn()
        sync()
    best = {name: math.inf for name in fns}
    for _ in range(rounds):
        for name, (fn, sync) in fns.items():
            best[name] = min(best[name], _per_call(fn, sync, min_time))
    return best


def machine() -> dict[str, Any]:
    """CPU model, cores, platform; the Taichi arch is added by the caller."""
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform()}


def copy_bandwidth(nbytes: int = 256 * 2 ** 20) -> float:
    """GB/s of a NumPy copy of a large float32 array (read + write counted)."""
    a = np.ones(nbytes // 4, np.float32)
    b = np.empty_like(a)
    dt = timeit(lambda: np.copyto(b, a), min_time=0.5)
    return 2 * a.nbytes / dt / 1e9


# ---------------------------------------------------------------- numba peer
def numba_iteration():
    """A plain single-threaded numba loop of the same face-flux iteration (the kernel's
    arithmetic, four faces per site), or None when numba is not installed."""
    try:
        import numba
    except ImportError:
        return None

    @numba.njit(cache=False, fastmath=False)
    def face(gn, ta, tb, beta, sc2, c):
        gt = 0.25 * (ta + tb)
        g2 = gn * gn + gt * gt
        f = 0.0
        if g2 > sc2:
            w = beta * g2 - 1.0
            f = min(c * w, 0.25) * gn
        return f, g2

    @numba.njit(cache=False, fastmath=False)
    def iterate(n, out, beta, sc2, c):
        N, M = n.shape
        s2max = 0.0
        for i in range(N):
            ip = i + 1 if i + 1 < N else 0
            im = i - 1 if i > 0 else N - 1
            for j in range(M):
                jp = j + 1 if j + 1 < M else 0
                jm = j - 1 if j > 0 else M - 1
                h = n[i, j]
                fe, ge = face(n[ip, j] - h, n[i, jp] - n[i, jm], n[ip, jp] - n[ip, jm], beta, sc2, c)
                fw, _ = face(h - n[im, j], n[im, jp] - n[im, jm], n[i, jp] - n[i, jm], beta, sc2, c)
                fn, gn = face(n[i, jp] - h, n[ip, j] - n[im, j], n[ip, jp] - n[im, jp], beta, sc2, c)
                fs, _ = face(h - n[i, jm], n[ip, jm] - n[im, jm], n[ip, j] - n[im, j], beta, sc2, c)
                out[i, j] = h + ((fe - fw) + (fn - fs))
                s2max = max(s2max, max(ge, gn))
        return s2max

    return iterate


# ---------------------------------------------------------------- the benchmarks
def _field(N: int, rng, dtype) -> np.ndarray:
    """A rough field far from relaxed (slopes everywhere above s_c)."""
    return rng.uniform(0, 5, (N, N)).astype(dtype)


NEVER = -1.0    # a relaxation threshold g^2 < 0: the field never counts as relaxed


def _relax_args(sim) -> tuple:
    s, m = sim.solver, sim.model
    sc = m.critical_slope
    return (m.beta, sc * sc, NEVER, s.dt_safety)


def bench_avalanche(th, N: int, rng, K: int, numba_iter, reference: bool) -> dict[str, Any]:
    """Iterations of the relaxation on a field that never relaxes (threshold < 0), as
    many per launch as a run uses (``check_interval`` = K, or more where a replica's
    iterations run on one thread)."""
    import taichi as ti
    from .kernels import avalanche as av
    sim = th.Simulation((N, N), th.ModelParams(tapping_intensity=1.0), initial=_field(N, rng, sim_dtype(th)),
                        solver=th.SolverParams(check_interval=K))
    beta, sc2, _thr2, safety = _relax_args(sim)
    sim.relaxation.start()
    K = sim.plan.iterations_per_launch(sim.solver.check_interval, 2 ** 30)
    fns = {"ours": (lambda: sim.relaxation.launch(K, NEVER), ti.sync)}
    n0 = _field(N, rng, sim_dtype(th))
    c = n0.dtype.type(0.01)
    if numba_iter is not None:
        a, b = n0.copy(), np.empty_like(n0)
        fns["numba"] = (lambda: numba_iter(a, b, n0.dtype.type(beta), n0.dtype.type(sc2), c), lambda: None)
    best = side_by_side(fns)
    t = best["ours"] / K
    out = {"N": N, "seconds_per_iteration": t, "site_updates_per_s": N * N / t,
           "layout": av.LAYOUT_NAMES[sim.plan.relax_layout], "lanes": sim.plan.lanes, "iterations_per_launch": K}
    out["effective_GB_per_s"] = N * N * 2 * np.dtype(sim_dtype(th)).itemsize / t / 1e9
    if numba_iter is not None:
        out["numba_site_updates_per_s"] = N * N / best["numba"]
        out["ratio_vs_numba"] = best["numba"] / t
    if reference:
        from . import reference as ref
        tr = timeit(lambda: ref.avalanche_iteration(n0, beta, sc2, NEVER, safety), min_time=0.2, repeats=1)
        out["numpy_site_updates_per_s"] = N * N / tr
        out["ratio_vs_numpy"] = tr / t
    return out


def sim_dtype(th):
    return np.float64 if th.backend.current().precision == "f64" else np.float32


def _developed(th, N: int, seed: int = 1, taps: int = 3):
    """A layer after a few taps at A = 16.8: heaplets on a thin background."""
    sim = th.Simulation((N, N), th.ModelParams(tapping_intensity=16.8), seed=seed)
    for _ in range(taps):
        sim.step()
    return sim


def bench_tap(th, N: int, reference: bool, ref_max_sites: int) -> dict[str, Any]:
    """The scatter alone, the peak search alone, and whole taps, on a developed layer."""
    import taichi as ti
    from . import reference as ref
    sim = _developed(th, N)
    state = sim.state()
    n0 = sim.heights()
    grains = float(np.floor(n0).sum() + np.count_nonzero(n0 % 1))

    t_peaks = timeit(sim.compute_peaks, sync=ti.sync, min_time=0.3) if sim.screened else 0.0
    t_scatter = timeit(sim.scatter, sync=ti.sync, min_time=0.3)
    sim = th.Simulation.from_state(state)
    t0 = time.perf_counter()
    taps, iters = 0, 0
    while taps < 3 or time.perf_counter() - t0 < 0.5:
        iters += sim.step()
        taps += 1
    t_tap = (time.perf_counter() - t0) / taps
    out = {"N": N, "grains": grains, "scatter_seconds": t_scatter, "grains_per_s": grains / t_scatter,
           "peaks_seconds": t_peaks, "peak_sites_per_s": N * N / t_peaks, "tap_seconds": t_tap,
           "taps_per_s": 1.0 / t_tap, "iterations_per_tap": iters / taps}
    if reference and N * N <= ref_max_sites:
        model = sim.model
        mean = float(state["mean_thickness"][0])
        got = {}

        def ref_tap():
            got["n1"], _ = ref.tap(n0, model, seed=1, tap_index=state["k"] + 1, mean=mean)
        t_ref_tap_scatter = quickest(ref_tap)
        n1 = got["n1"]
        out["numpy_grains_per_s"] = grains / t_ref_tap_scatter
        out["scatter_ratio_vs_numpy"] = t_ref_tap_scatter / (t_scatter + t_peaks)
        # the reference relaxation timed per iteration (it may converge sooner than the
        # cap of as many iterations as ours took per tap) and counted for as many as ours
        its = max(1, int(round(iters / taps)))
        solver = sim.solver.replace(max_iterations=its)
        def ref_relax():
            got["its"] = ref.relax(n1, model, solver)[1]
        per_iteration_ref = quickest(ref_relax) / max(got["its"], 1)
        per_iteration_ours = max(t_tap - t_scatter - t_peaks, 1e-12) / max(iters / taps, 1)
        out["numpy_relax_seconds"] = per_iteration_ref * its
        out["numpy_tap_seconds"] = t_ref_tap_scatter + out["numpy_relax_seconds"]
        out["relax_ratio_vs_numpy"] = per_iteration_ref / per_iteration_ours
        out["tap_ratio_vs_numpy"] = out["numpy_tap_seconds"] / t_tap
    return out


def bench_schemes(th, N: int, schemes=("explicit", "rkl2", "rkl1"), taps: int = 3, rounds: int = SCHEME_ROUNDS,
                  A: float = SCHEME_A, after: int = SCHEME_AFTER) -> dict[str, Any]:
    """Whole taps (tap + relaxation) under each relaxation scheme (SolverParams.scheme),
    side by side, from one coarsening layer (by default A = 12 after 15 taps: heaps, whose
    relaxations are the long ones a run spends its time on; made by the explicit scheme, so
    that it does not move with the default): the same taps, rounds interleaved, the best
    round counts; stencil passes per tap beside the wall time.

    Each tap is timed in two parts, the tap itself (n_T and the scatter) and the relaxation
    (from its start to its field back, its launches included), with a sync between them
    (on a CPU a launch returns when its work is done, so the sync costs nothing there).
    From them: the relaxation's own speed-up, its seconds per pass, and ``pass_ratio``, the
    baseline's passes over each scheme's, which is the whole tap's speed-up if a pass of
    each scheme cost the same and the rest of the tap took no time: the most that per-pass
    work and the rest of the tap can give. A Simulation allocates a scheme's buffers at its
    first relaxation, which a run does once: each round allocates them before the clock
    starts (``Relaxation.allocate``)."""
    import taichi as ti
    sim = th.Simulation((N, N), th.ModelParams(tapping_intensity=A), th.SolverParams(scheme="explicit"), seed=1)
    for _ in range(after):
        sim.step()
    state = sim.state()
    plan = sim.plan
    for scheme in schemes:      # compile each scheme's kernels before timing: those of N's plan, on a small lattice
        warm = th.Simulation((max(16, plan.lanes), 16), th.ModelParams(tapping_intensity=16.8),
                             th.SolverParams(scheme=scheme), seed=1)
        warm.set_layout(plan.layout, plan.relax_layout, plan.lanes)
        warm.step()
    best: dict[str, float] = {}
    relax: dict[str, float] = {}
    passes: dict[str, float] = {}
    for _ in range(rounds):
        for scheme in schemes:
            sim = th.Simulation.from_state(state)
            sim.solver = sim.solver.replace(scheme=scheme)
            sim.relaxation.allocate()       # as a run does at its first relaxation, once
            its = 0
            in_relaxation = 0.0
            t0 = time.perf_counter()
            for _ in range(taps):
                sim.tap()
                ti.sync()
                t1 = time.perf_counter()
                its += int(np.sum(sim.relax()))
                ti.sync()
                in_relaxation += time.perf_counter() - t1
            seconds = (time.perf_counter() - t0) / taps
            if seconds < best.get(scheme, math.inf):
                best[scheme], relax[scheme] = seconds, in_relaxation / taps
            passes[scheme] = its / taps
    base = schemes[0]
    return {"N": N, "taps": taps, "schemes": list(schemes),
            "A": A, "after": after, "tap_seconds": best, "passes_per_tap": passes,
            "relax_seconds": relax, "rest_seconds": {k: best[k] - relax[k] for k in schemes},
            "seconds_per_pass": {k: relax[k] / passes[k] for k in schemes},
            "speedup_vs_" + base: _against(base, best), "relax_speedup_vs_" + base: _against(base, relax),
            "pass_ratio_vs_" + base: _against(base, passes)}


def bench_runs(th, N: int, schemes=("explicit", "rkl1"), taps: int = RUN_TAPS, A: float = RUN_A,
               rounds: int = SCHEME_ROUNDS) -> dict[str, Any]:
    """Whole runs under each relaxation scheme, side by side: ``Simulation.run(taps)`` at
    intensity A from the paper's initial state (seed 1), rounds interleaved, the best round
    counts. Each round's Simulation has its kernels compiled (a run of 2 taps of the same
    size under its scheme, once) and its buffers allocated before the clock starts, as a
    long run has after its first tap. Also the mean passes per tap over the run, and
    against the first scheme the speed-up and the passes' ratio."""
    model = th.ModelParams(tapping_intensity=A)
    for scheme in schemes:
        th.Simulation((N, N), model, th.SolverParams(scheme=scheme), seed=1).run(2)
    best: dict[str, float] = {}
    passes: dict[str, float] = {}
    for _ in range(rounds):
        for scheme in schemes:
            sim = th.Simulation((N, N), model, th.SolverParams(scheme=scheme), seed=1)
            sim.relaxation.allocate()
            t0 = time.perf_counter()
            history = sim.run(taps)
            seconds = (time.perf_counter() - t0) / taps
            best[scheme] = min(seconds, best.get(scheme, math.inf))
            passes[scheme] = float(np.mean(history["iterations"]))
    base = schemes[0]
    return {"N": N, "A": A, "taps": taps, "rounds": rounds, "schemes": list(schemes), "seconds_per_tap": best,
            "passes_per_tap": passes, "speedup_vs_" + base: _against(base, best),
            "pass_ratio_vs_" + base: _against(base, passes)}


def _against(base: str, figures: dict[str, float]) -> dict[str, float]:
    """Each scheme's figure over the baseline's, as a speed-up: figures[base] / figures[scheme]."""
    return {k: figures[base] / v for k, v in figures.items()}


def bench_launches(th, K: int, numba_iter=None) -> dict[str, Any]:
    """N = 80, one lattice: as many iterations per launch as a run uses (``K`` =
    check_interval, or more where the iterations run on one thread) against two."""
    import taichi as ti
    from .kernels import avalanche as av
    rng = np.random.default_rng(0)
    sim = th.Simulation((80, 80), th.ModelParams(tapping_intensity=1.0), initial=_field(80, rng, sim_dtype(th)),
                        solver=th.SolverParams(check_interval=K))
    beta, sc2, _thr2, _safety = _relax_args(sim)
    sim.relaxation.start()
    K = sim.plan.iterations_per_launch(sim.solver.check_interval, 2 ** 30)
    fns = {"fused": (lambda: sim.relaxation.launch(K, NEVER), ti.sync), "two": (lambda: sim.relaxation.launch(2, NEVER), ti.sync)}
    if numba_iter is not None:
        n0 = _field(80, rng, sim_dtype(th))
        a, b = n0.copy(), np.empty_like(n0)
        dt = n0.dtype.type
        fns["numba"] = (lambda: numba_iter(a, b, dt(beta), dt(sc2), dt(0.01)), lambda: None)
    best = side_by_side(fns)
    fused, single = best["fused"] / K, best["two"] / 2
    # the cost of one launch and host sync: an iteration's work subtracted
    launch = max(single - fused, 0.0) * 2
    out = {"N": 80, "fused_iterations": K, "seconds_per_iteration_fused": fused,
           "seconds_per_iteration_two_per_launch": single, "launch_seconds": launch,
           "launch_share_fused": launch / K / fused if fused > 0 else math.nan,
           "site_updates_per_s_fused": 6400 / fused,
           "layout": av.LAYOUT_NAMES[sim.plan.relax_layout], "lanes": sim.plan.lanes}
    if numba_iter is not None:
        out["numba_seconds_per_iteration"] = best["numba"]
        out["ratio_vs_numba"] = best["numba"] / fused
    return out


def bench_prepared(th, N: int = 8) -> dict[str, Any]:
    """A lattice so small that its tap, its relaxation and its measures are nothing but their
    launches: each timed with prepared launches (kernels.prepared) and with Taichi's own
    calls, side by side. The relaxation relaxes a relaxed layer (its launches and one pass);
    the taps are taken one after another without it (n_T and the scatter)."""
    from .kernels import prepared
    sim = th.Simulation((N, N), th.ModelParams(tapping_intensity=12.0), seed=1)
    sim.relax()
    parts = {"tap": sim.tap, "relaxation": sim.relax, "measures": sim.measure}
    was = prepared.ENABLED

    def under(enabled: bool, fn: Callable[[], Any]) -> Callable[[], Any]:
        def call():
            prepared.ENABLED = enabled
            fn()
        return call

    try:
        fns = {f"{part} {way}": (under(way == "prepared", fn), lambda: None)
               for part, fn in parts.items() for way in ("prepared", "taichi")}
        best = side_by_side(fns)
    finally:
        prepared.ENABLED = was
    out: dict[str, Any] = {"N": N, "used": bool(prepared.ENABLED and prepared.available(sim.backend))}
    for part in parts:
        out[part] = {"prepared_seconds": best[f"{part} prepared"], "taichi_seconds": best[f"{part} taichi"],
                     "speedup": best[f"{part} taichi"] / best[f"{part} prepared"]}
    return out


def bench_batch(th, replicas: int = 10, taps: int = 5) -> dict[str, Any]:
    """Replicas of 80 x 80 in one Simulation against as many separate Simulations (each
    built, relaxed from its initial state and run for ``taps``), timed in alternation
    after a warm-up that compiles both."""
    models = [th.ModelParams(tapping_intensity=a) for a in np.linspace(14.0, 17.6, replicas)]
    seeds = list(range(1, replicas + 1))
    fields: dict[str, list[np.ndarray]] = {}

    def batch(k=taps):
        sim = th.Simulation((80, 80), models, seed=seeds)
        sim.run(k)
        fields["batch"] = [sim.heights(r) for r in range(replicas)]

    def separate(k=taps):
        fields["separate"] = []
        for m, s in zip(models, seeds):
            sim = th.Simulation((80, 80), m, seed=s)
            sim.run(k)
            fields["separate"].append(sim.heights())

    batch(1), separate(1)
    best = side_by_side({"batch": (batch, lambda: None), "separate": (separate, lambda: None)}, rounds=3,
                        min_time=0.0)
    identical = all(np.array_equal(a, b) for a, b in zip(fields["batch"], fields["separate"]))
    return {"replicas": replicas, "taps": taps, "batch_seconds_per_replica": best["batch"] / replicas,
            "separate_seconds_per_replica": best["separate"] / replicas,
            "speedup": best["separate"] / best["batch"], "identical": identical,
            "layout": _layout_name(th, replicas)}


def _layout_name(th, replicas: int, N: int = 80) -> str:
    """The layout of the relaxation of ``replicas`` lattices of N x N."""
    from .kernels import avalanche as av
    from .kernels.launch import lanes_for, loop_layout
    backend = th.backend.current()
    return av.LAYOUT_NAMES[loop_layout(backend, replicas, N * N, lanes_for(backend, N))]


# ---------------------------------------------------------------- all of them, as the command runs them
def run_bench(sizes=DEFAULT_SIZES, *, arch: str = "auto", precision: str = "f32", threads: int | None = None,
              check_interval: int = 16, reference_max: int = 512, numba: bool = True, batch: bool = True,
              tap_sizes=None, schemes=("explicit", "rkl2", "rkl1"), scheme_sizes=None,
              scheme_state: tuple[float, int] = (SCHEME_A, SCHEME_AFTER), scheme_rounds: int = SCHEME_ROUNDS,
              run_sizes=(), run_case: tuple[float, int] = (RUN_A, RUN_TAPS), run_rounds: int | None = None,
              out: str | Path | None = "bench.json", echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Every benchmark of the module docstring on ``arch``; ``echo`` gets the tables line by
    line. Returns the results, which also go to the JSON file ``out`` as they come in.
    ``run_rounds``: the rounds of the whole runs (default: ``scheme_rounds``), which take
    minutes each where a tap of the scheme comparison takes a second."""
    options = {"sizes": list(sizes), "arch": arch, "precision": precision, "threads": threads,
               "check_interval": check_interval, "reference_max": reference_max, "numba": numba, "batch": batch,
               "tap_sizes": None if tap_sizes is None else list(tap_sizes), "schemes": list(schemes),
               "scheme_sizes": None if scheme_sizes is None else list(scheme_sizes),
               "scheme_state": list(scheme_state), "scheme_rounds": scheme_rounds, "run_sizes": list(run_sizes),
               "run_case": list(run_case), "run_rounds": run_rounds}
    import taichi_heaplets as th
    from .params import SCHEMES, check_choice
    for scheme in schemes:
        check_choice("--schemes", scheme, SCHEMES)
    b = th.init(arch=arch, precision=precision, threads=threads)
    info = machine()
    info.update({"arch": b.arch, "precision": precision, "threads": threads or info["cores"]})
    echo(f"machine: {info['cpu']}, {info['cores']} cores, taichi arch={b.arch}, threads={info['threads']}, "
         f"{precision}")
    results: dict[str, Any] = {"complete": False, "date": timestamp(), "versions": th.backend.versions(),
                               "options": options, "machine": info, "avalanche": [], "tap": []}

    def save() -> None:
        """Write what is measured so far (atomically), so an interrupted run keeps it; its
        "complete" says whether every part is in."""
        if out is not None:
            write_text(out, json.dumps(results, indent=2, default=float))

    save()              # at once: an earlier file is never left looking whole while this one runs

    results["copy_GB_per_s"] = bw = copy_bandwidth()
    echo(f"numpy copy bandwidth: {bw:.1f} GB/s")
    numba_iter = numba_iteration() if numba else None
    if numba and numba_iter is None:
        echo("numba is not installed: pip install 'taichi_heaplets[bench]' for the numba peer")
    rng = np.random.default_rng(0)
    echo("\navalanche iteration (site updates/s)")
    echo(f"{'N':>6} {'layout':>10} {'ours':>10} {'GB/s':>7} {'of copy':>8} {'numba':>10} {'ours/numba':>10} "
         f"{'numpy':>10} {'ours/numpy':>10}")
    for N in sizes:
        r = bench_avalanche(th, N, rng, check_interval, numba_iter, reference=N <= reference_max * 2)
        r["share_of_copy_bandwidth"] = r["effective_GB_per_s"] / bw
        results["avalanche"].append(r)
        save()
        layout = f"{r['layout']}/{r['lanes']}" if r["lanes"] else r["layout"]
        echo(f"{N:>6} {layout:>10} {r['site_updates_per_s'] / 1e6:>9.1f}M {r['effective_GB_per_s']:>7.2f} "
             f"{100 * r['share_of_copy_bandwidth']:>7.1f}% "
             f"{_m(r.get('numba_site_updates_per_s'))} {_x(r.get('ratio_vs_numba'))} "
             f"{_m(r.get('numpy_site_updates_per_s'))} {_x(r.get('ratio_vs_numpy'))}")
    echo("\ntaps on a developed layer (A = 16.8, after 3 taps)")
    echo(f"{'N':>6} {'grains/s':>10} {'peaks/s':>10} {'taps/s':>8} {'iter/tap':>8} {'numpy tap s':>11} "
         f"{'speed-up':>10}")
    for N in (sizes if tap_sizes is None else tap_sizes):
        r = bench_tap(th, N, reference=True, ref_max_sites=reference_max ** 2)
        results["tap"].append(r)
        save()
        echo(f"{N:>6} {r['grains_per_s'] / 1e6:>9.1f}M {r['peak_sites_per_s'] / 1e6:>9.1f}M "
             f"{r['taps_per_s']:>8.2f} {r['iterations_per_tap']:>8.0f} "
             f"{_s(r.get('numpy_tap_seconds'))} {_x(r.get('tap_ratio_vs_numpy'))}")
    if len(schemes) > 1:
        results["schemes"] = []
        A, after = scheme_state
        echo(f"\nwhole taps by relaxation scheme (A = {A:g}, after {after} taps; {_best_of(scheme_rounds)} of 3 taps)")
        echo(_scheme_header(schemes))
        for N in (scheme_sizes or [n for n in (sizes if tap_sizes is None else tap_sizes) if n <= 1024]):
            r = bench_schemes(th, N, schemes, rounds=scheme_rounds, A=A, after=after)
            results["schemes"].append(r)
            save()
            speed = r["speedup_vs_" + schemes[0]]
            echo(_scheme_row(N, r["tap_seconds"], r["passes_per_tap"], schemes,
                             [f"{speed[s]:>15.2f}x" for s in schemes[1:]]))
        echo(f"\nwhere those taps' time goes: the relaxation, the rest (n_T, the scatter), and against "
             f"{schemes[0]}: the relaxation's speed-up and the passes' ratio (the tap's speed-up if a pass cost "
             f"the same and the rest took no time)")
        echo(f"{'N':>6} {'scheme':>9} {'relax s':>9} {'rest s':>9} {'us/pass':>8} {'relax x':>8} {'passes x':>9}")
        for r in results["schemes"]:
            for s in schemes:
                echo(f"{r['N']:>6} {s:>9} {r['relax_seconds'][s]:>9.4g} {r['rest_seconds'][s]:>9.4g} "
                     f"{1e6 * r['seconds_per_pass'][s]:>8.2f} {r['relax_speedup_vs_' + schemes[0]][s]:>7.2f}x "
                     f"{r['pass_ratio_vs_' + schemes[0]][s]:>8.2f}x")
    if run_sizes and len(schemes) > 1:
        results["runs"] = []
        A, taps = run_case
        rounds = scheme_rounds if run_rounds is None else run_rounds
        echo(f"\nwhole runs by relaxation scheme (A = {A:g}, {taps} taps from the initial state; "
             f"{_best_of(rounds)})")
        echo(_scheme_header(schemes, f" {'passes x':>9}"))
        for N in run_sizes:
            r = bench_runs(th, N, schemes, taps=taps, A=A, rounds=rounds)
            results["runs"].append(r)
            save()
            echo(_scheme_row(N, r["seconds_per_tap"], r["passes_per_tap"], schemes,
                             [f"{r['speedup_vs_' + schemes[0]][s]:>15.2f}x {r['pass_ratio_vs_' + schemes[0]][s]:>8.2f}x"
                              for s in schemes[1:]]))
    r = results["launches"] = bench_launches(th, check_interval, numba_iter)
    echo(f"\nlaunches at N = 80: {r['seconds_per_iteration_fused'] * 1e6:.1f} us per iteration with "
         f"{r['fused_iterations']} per launch ({r['layout']} layout), "
         f"{r['seconds_per_iteration_two_per_launch'] * 1e6:.1f} us with 2 per launch; "
         f"a launch costs {r['launch_seconds'] * 1e6:.1f} us = {100 * r['launch_share_fused']:.1f} % of the fused time")
    if numba_iter is not None:
        echo(f"numba at N = 80: {r['numba_seconds_per_iteration'] * 1e6:.1f} us per iteration; "
             f"ours/numba = {r['ratio_vs_numba']:.2f}")
    r = results["prepared"] = bench_prepared(th)
    echo(f"launches at N = {r['N']}, prepared (kernels.prepared{'' if r['used'] else ', not used on this backend'}) "
         "against Taichi's own calls: "
         + ", ".join(f"{part} {1e6 * r[part]['prepared_seconds']:.0f} against {1e6 * r[part]['taichi_seconds']:.0f} us "
                     f"({r[part]['speedup']:.2f}x)" for part in ("tap", "relaxation", "measures")))
    if batch:
        r = results["batch"] = bench_batch(th)
        echo(f"\n10 replicas of 80 x 80, 5 taps: {r['batch_seconds_per_replica']:.3f} s per replica batched, "
             f"{r['separate_seconds_per_replica']:.3f} s separate: {r['speedup']:.1f}x; "
             f"fields identical: {r['identical']}")
    results["complete"] = True
    if out is not None:
        save()
        echo(f"\nwrote {out}")
    return results


def _best_of(rounds: int) -> str:
    return f"best of {rounds} round{'s' if rounds > 1 else ''}"


def _scheme_header(schemes, ratio_extra: str = "") -> str:
    """The columns of a table by scheme: each one's seconds a tap and passes, then each
    one's ratio to the first (and ``ratio_extra`` after each)."""
    return (f"{'N':>6} " + " ".join(f"{s + ' s/tap':>14} {'passes':>7}" for s in schemes) + " "
            + " ".join(f"{'speed-up ' + s:>16}{ratio_extra}" for s in schemes[1:]))


def _scheme_row(N: int, seconds: dict, passes: dict, schemes, ratios) -> str:
    return f"{N:>6} " + " ".join(f"{seconds[s]:>14.4g} {passes[s]:>7.0f}" for s in schemes) + " " + " ".join(ratios)


def _m(x) -> str:
    return f"{x / 1e6:>9.1f}M" if x is not None else f"{'-':>10}"


def _s(x) -> str:
    return f"{x:>11.4g}" if x is not None else f"{'-':>11}"


def _x(x) -> str:
    return f"{x:>9.2f}x" if x is not None else f"{'-':>10}"
