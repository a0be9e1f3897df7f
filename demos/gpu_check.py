"""The measurements of demos/gpu_check.sh that ``heaplets bench`` does not make.

    python demos/gpu_check.py copy --arch cuda --mib 1024 --json copy.json
    python demos/gpu_check.py same-seed --arch cuda --size 128 --taps 10 --json same_seed.json
    python demos/gpu_check.py fits --arch cuda --size 32768
    python demos/gpu_check.py summary --bench bench.json --copy copy.json [--big bench_32768.json]

copy       the device's copy bandwidth: a Taichi kernel copying one float32 ndarray
           into another (1-D, and 2-D of the lattice's layout), read + write counted,
           best of several rounds. ``heaplets bench`` reports a NumPy copy on the host,
           which is the limit on a CPU only; this is the limit of the relaxation on the
           device (it reads and writes its field once per iteration).
same-seed  the same seed on the CPU (one thread) and on ``--arch``: the fields after
           every tap, up to ``--taps``, compared in float32 and in float64. The random
           numbers are counter-based (the same for a site, a tap and a seed on any
           device) and the scatter adds its grains in fixed point (integers, exact in
           any order), so the two can differ only through the float arithmetic of the
           relaxation, the take-off velocity and a hop's direction (a compiler that fuses
           a*b + c into one rounding, another square root; the direction is a polynomial,
           no library cos or sin). Such a difference is of the order of the
           rounding error: the tolerances are 1e-3 grains in float32 and 1e-9 in float64
           (a field of up to a few tens of grains; the relaxation smooths differences, it
           does not grow them). A site whose grain count sits within that of an integer
           can send one grain more on one device; then the fields differ by whole grains
           from that tap on, and the check fails, naming the tap.
fits       exit 0 when a Simulation of --size fits the free memory of the device (and the
           host, which builds the field), else 3; the bytes per site are measured on a
           smaller lattice of the same arch.
summary    the figures of a GPU run: site updates per second, their share of the measured
           device copy bandwidth, taps per second, and the CPU against the GPU (the CPU's
           figures from ``--cpu``, assets/data/bench_cpu.json by default).
"""

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from taichi_heaplets.runloop import Callback

ROOT = Path(__file__).resolve().parent.parent
TOLERANCE = {"f32": 1e-3, "f64": 1e-9}


def _write(path, data) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=2, default=float))


# ---------------------------------------------------------------- copy bandwidth
def copy_bandwidth(arch: str, mib: int, rounds: int = 5, min_time: float = 0.2) -> dict:
    import taichi as ti
    import taichi_heaplets as th
    b = th.init(arch=arch, precision="f32")

    @ti.kernel
    def copy1(a: ti.types.ndarray(dtype=ti.f32, ndim=1), c: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        for i in a:
            c[i] = a[i]

    @ti.kernel
    def copy2(a: ti.types.ndarray(dtype=ti.f32, ndim=2), c: ti.types.ndarray(dtype=ti.f32, ndim=2)):
        for i, j in a:
            c[i, j] = a[i, j]

    n = mib * 2 ** 20 // 4
    side = int(math.isqrt(n))
    out = {"arch": b.arch, "mib_per_array": mib}
    for name, kernel, shape in (("1d", copy1, (n,)), ("2d", copy2, (side, side))):
        a = th.backend.ndarray(ti.f32, shape)
        c = th.backend.ndarray(ti.f32, shape)
        a.fill(1.5)
        c.fill(0.0)
        kernel(a, c)
        ti.sync()
        best = math.inf
        for _ in range(rounds):
            calls, t0 = 0, time.perf_counter()
            while True:
                kernel(a, c)
                calls += 1
                ti.sync()
                dt = time.perf_counter() - t0
                if dt >= min_time:
                    break
            best = min(best, dt / calls)
        moved = 2 * 4 * int(np.prod(shape))
        # the copy was made: a sample of the target holds the source's value
        sample = c.to_numpy().ravel()[:: max(1, int(np.prod(shape)) // 1000)]
        if not np.all(sample == 1.5):
            raise SystemExit(f"copy kernel {name}: the target does not hold the source")
        out[f"copy_{name}_GB_per_s"] = moved / best / 1e9
        out[f"copy_{name}_shape"] = list(shape)
        del a, c
    out["copy_GB_per_s"] = max(out["copy_1d_GB_per_s"], out["copy_2d_GB_per_s"])
    return out


# ---------------------------------------------------------------- the same seed on two archs
class Fields(Callback):
    """A run-loop callback: the field (float64) of the starting state and after every tap."""

    def initialize(self, sim) -> None:
        self.fields = [sim.heights().astype(np.float64)]

    def handle(self, sim, record) -> None:
        self.fields.append(sim.heights().astype(np.float64))


def _fields(arch: str, precision: str, threads, N: int, taps: int, A: float, seed: int):
    import taichi_heaplets as th
    b = th.init(arch=arch, precision=precision, threads=threads)
    sim = th.Simulation((N, N), th.ModelParams(tapping_intensity=A), seed=seed)
    fields = Fields()
    h = sim.run(taps, [fields], guard=th.Guard(enabled=False))     # a difference is reported, not raised
    return b.arch, fields.fields, [int(i) for i in h["iterations"]]


def same_seed(arch: str, N: int, taps: int, A: float, seed: int) -> dict:
    if "TI_ARCH" in os.environ:
        raise SystemExit("same-seed: unset TI_ARCH (it would move both runs to one arch)")
    out = {"size": N, "taps": taps, "A": A, "seed": seed, "tolerance": TOLERANCE, "precisions": {}}
    ok = True
    for precision in ("f32", "f64"):
        ref_arch, ref, ref_its = _fields("cpu", precision, 1, N, taps, A, seed)
        got_arch, got, got_its = _fields(arch, precision, None, N, taps, A, seed)
        tol = TOLERANCE[precision]
        per_tap = []
        for k, (a, b) in enumerate(zip(ref, got)):
            d = np.abs(a - b)
            per_tap.append({"k": k, "max_abs_diff": float(d.max()), "sites_differing": int((d > 0).sum()),
                            "sites_over_tolerance": int((d > tol).sum()),
                            "mass_rel_diff": float(abs(a.sum() - b.sum()) / max(a.sum(), 1e-300))})
        first = next((t["k"] for t in per_tap if t["sites_differing"]), None)
        over = next((t["k"] for t in per_tap if t["sites_over_tolerance"]), None)
        verdict = "equal" if first is None else ("within tolerance" if over is None else "differs")
        ok &= verdict != "differs"
        out["precisions"][precision] = {
            "reference": f"{ref_arch}, 1 thread", "device": got_arch, "verdict": verdict,
            "first_tap_differing": first, "first_tap_over_tolerance": over,
            "iterations_cpu": ref_its, "iterations_device": got_its, "per_tap": per_tap}
        last = per_tap[-1]
        print(f"{precision}: {ref_arch} (1 thread) against {got_arch}, {N}x{N}, A = {A:g}, seed {seed}, "
              f"{taps} taps: {verdict}; after tap {taps}: max |dn| = {last['max_abs_diff']:.3g} "
              f"(tolerance {tol:g}), {last['sites_differing']} of {N * N} sites differ, "
              f"mass differs by {last['mass_rel_diff']:.2g} (relative); first tap that differs: {first}; "
              f"iterations equal on every tap: {ref_its == got_its}")
    out["ok"] = bool(ok)
    return out


# ---------------------------------------------------------------- memory
def _free_device_bytes(arch: str) -> int | None:
    if arch in ("cpu", "x64", "arm64"):
        return _available_host_bytes()
    try:
        q = subprocess.run(["nvidia-smi", "--query-gpu=memory.free", "--format=csv,noheader,nounits"],
                           capture_output=True, text=True, timeout=20)
        return int(q.stdout.split()[0]) * 2 ** 20
    except (OSError, ValueError, IndexError, subprocess.SubprocessError):
        return None


def _available_host_bytes() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def bytes_per_site(arch: str, N: int) -> float:
    """Bytes of the package's device arrays per site of one N x N Simulation after a
    tap (every lazily made buffer made), as the benchmark builds it."""
    import taichi_heaplets as th
    th.init(arch=arch, precision="f32")
    sim = th.Simulation((N, N), th.ModelParams(tapping_intensity=16.8), seed=1)
    sim.step()
    return th.backend.device_bytes() / (N * N)


def fits(arch: str, size: int, probe: int) -> tuple[bool, str]:
    per_site = bytes_per_site(arch, min(probe, size))
    need = per_site * size * size * 1.15 + 2 ** 30            # a margin, and Taichi's own
    host_need = 32.0 * size * size                             # the benchmark's fields on the host
    free = _free_device_bytes(arch)
    host = _available_host_bytes()
    if free is None:
        return False, f"N = {size}: the free device memory is unknown (nvidia-smi); not tried"
    msg = (f"N = {size}: needs about {need / 2 ** 30:.1f} GiB on the device ({per_site:.1f} bytes per site, "
           f"measured at N = {min(probe, size)}), {free / 2 ** 30:.1f} GiB free; host: {host_need / 2 ** 30:.1f} GiB "
           f"of {(host or 0) / 2 ** 30:.1f} GiB available")
    return need <= free and (host is None or host_need <= host), msg


# ---------------------------------------------------------------- summary
def summary(bench: Path, copy: Path | None, big: Path | None, cpu: Path | None) -> dict:
    b = json.loads(Path(bench).read_text())
    rows = list(b["avalanche"])
    if big and Path(big).is_file():
        rows += json.loads(Path(big).read_text())["avalanche"]
    dev_bw = json.loads(Path(copy).read_text())["copy_GB_per_s"] if copy and Path(copy).is_file() else None
    c = json.loads(Path(cpu).read_text()) if cpu and Path(cpu).is_file() else None
    cpu_av = {r["N"]: r for r in c["avalanche"]} if c else {}
    cpu_tap = {r["N"]: r for r in c["tap"]} if c else {}
    m = b["machine"]
    lines = [f"arch {m['arch']}, {m['precision']}; host {m['cpu']}, {m['cores']} cores",
             f"device copy bandwidth: {dev_bw:.1f} GB/s" if dev_bw else "device copy bandwidth: not measured",
             "relaxation: GB/s counts 8 bytes per site and iteration in float32 (a read and a write of n); "
             "'moved' counts the 16 it moves with its rounding remainders",
             f"{'N':>6} {'site updates/s':>15} {'GB/s':>8} {'of copy':>8} {'moved':>8} {'CPU updates/s':>14} "
             f"{'GPU/CPU':>8}"]
    out = {"arch": m["arch"], "device_copy_GB_per_s": dev_bw, "avalanche": [], "tap": []}
    for r in rows:
        share = r["effective_GB_per_s"] / dev_bw if dev_bw else None
        moved = 2 * share if share is not None and m["precision"] == "f32" else share
        cr = cpu_av.get(r["N"])
        ratio = r["site_updates_per_s"] / cr["site_updates_per_s"] if cr else None
        out["avalanche"].append({"N": r["N"], "site_updates_per_s": r["site_updates_per_s"],
                                 "effective_GB_per_s": r["effective_GB_per_s"], "share_of_device_copy": share,
                                 "moved_share_of_device_copy": moved,
                                 "cpu_site_updates_per_s": cr["site_updates_per_s"] if cr else None,
                                 "gpu_over_cpu": ratio})
        lines.append(f"{r['N']:>6} {r['site_updates_per_s'] / 1e9:>14.2f}G {r['effective_GB_per_s']:>8.1f} "
                     + (f"{100 * share:>7.1f}% {100 * moved:>7.1f}%" if share is not None else f"{'-':>8} {'-':>8}")
                     + (f" {cr['site_updates_per_s'] / 1e9:>13.2f}G {ratio:>7.1f}x" if cr else f" {'-':>14} {'-':>8}"))
    lines.append(f"{'N':>6} {'taps/s':>10} {'iter/tap':>9} {'CPU taps/s':>11} {'GPU/CPU':>8}")
    for r in b["tap"]:
        cr = cpu_tap.get(r["N"])
        ratio = r["taps_per_s"] / cr["taps_per_s"] if cr else None
        out["tap"].append({"N": r["N"], "taps_per_s": r["taps_per_s"], "iterations_per_tap": r["iterations_per_tap"],
                           "cpu_taps_per_s": cr["taps_per_s"] if cr else None, "gpu_over_cpu": ratio})
        lines.append(f"{r['N']:>6} {r['taps_per_s']:>10.3g} {r['iterations_per_tap']:>9.0f}"
                     + (f" {cr['taps_per_s']:>11.3g} {ratio:>7.1f}x" if cr else f" {'-':>11} {'-':>8}"))
    goal = [a for a in out["avalanche"] if a["N"] >= 8192 and a["share_of_device_copy"] is not None]
    if goal:
        worst = min(a["share_of_device_copy"] for a in goal)
        worst_moved = min(a["moved_share_of_device_copy"] for a in goal)
        out["lowest_share_at_8192_and_up"] = {"effective": worst, "moved": worst_moved}
        lines.append(f"share of the device copy bandwidth at N >= 8192: at least {100 * worst:.1f} % "
                     f"(8 bytes per site), {100 * worst_moved:.1f} % (bytes moved); goal 70 %")
    out["text"] = "\n".join(lines)
    return out


# ---------------------------------------------------------------- command line
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("copy")
    c.add_argument("--arch", default="cuda")
    c.add_argument("--mib", type=int, default=1024, help="MiB per array (1024)")
    c.add_argument("--json")
    s = sub.add_parser("same-seed")
    s.add_argument("--arch", default="cuda")
    s.add_argument("--size", type=int, default=128)
    s.add_argument("--taps", type=int, default=10)
    s.add_argument("-A", type=float, default=12.0)
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--json")
    f = sub.add_parser("fits")
    f.add_argument("--arch", default="cuda")
    f.add_argument("--size", type=int, required=True)
    f.add_argument("--probe", type=int, default=2048, help="lattice on which the bytes per site are measured")
    m = sub.add_parser("summary")
    m.add_argument("--bench", type=Path, required=True)
    m.add_argument("--copy", type=Path)
    m.add_argument("--big", type=Path)
    m.add_argument("--cpu", type=Path, default=ROOT / "assets" / "data" / "bench_cpu.json")
    m.add_argument("--json")
    a = p.parse_args(argv)
    if a.cmd == "copy":
        r = copy_bandwidth(a.arch, a.mib)
        print(f"copy bandwidth on {r['arch']}: {r['copy_1d_GB_per_s']:.1f} GB/s (1-D, {a.mib} MiB), "
              f"{r['copy_2d_GB_per_s']:.1f} GB/s (2-D {r['copy_2d_shape'][0]}^2), read + write counted")
        _write(a.json, r)
        return 0
    if a.cmd == "same-seed":
        r = same_seed(a.arch, a.size, a.taps, a.A, a.seed)
        _write(a.json, r)
        return 0 if r["ok"] else 1
    if a.cmd == "fits":
        ok, msg = fits(a.arch, a.size, a.probe)
        print(msg + ("" if ok else ": left out"))
        return 0 if ok else 3
    r = summary(a.bench, a.copy, a.big, a.cpu)
    print(r["text"])
    _write(a.json, r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
