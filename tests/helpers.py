"""Shared test helpers: random lattices, min-image distances, running one avalanche step,
Python code in a fresh interpreter."""
from __future__ import annotations

import signal
import subprocess
import sys
import warnings

import numpy as np

import taichi_heaplets as th

SHAPES = [(1, 1), (2, 3), (7, 5), (16, 16), (12, 20)]
#: the explicit scheme, for the tests of its kernels and the states they relax (the default
#: is rkl1: SolverParams.scheme)
EXPLICIT = th.SolverParams(scheme="explicit")


def random_field(rng, shape, kind="smooth", dtype=np.float32, scale=5.0):
    """Random heights: "uniform" noise, "smooth" heaps (relaxes slowly), or "plateaus"
    (integer heights, so many ties between neighbours)."""
    if kind == "uniform":
        a = rng.uniform(0, scale, shape)
    elif kind == "plateaus":
        a = rng.integers(0, 4, shape).astype(float)
    else:
        a = rng.uniform(0, scale, shape)
        for _ in range(2):
            a = 0.25 * (np.roll(a, 1, 0) + np.roll(a, -1, 0) + np.roll(a, 1, 1) + np.roll(a, -1, 1))
        a = np.maximum(a + rng.normal(0, 1.0, shape), 0) * 2
    return a.astype(dtype)


def one_iteration(sim: th.Simulation) -> bool:
    """Run exactly one avalanche iteration of ``sim`` on the device (its step from the
    field's own steepest face). Returns whether the field was relaxed already."""
    sc = sim.model.critical_slope
    sim.relaxation.start()
    active = sim.relaxation.launch(1, (sc + sim.solver.slope_tolerance) ** 2)
    sim.relaxation.finish()
    return active == 0


def min_image(d, size):
    d = np.mod(d, size)
    return np.where(d > size / 2, d - size, d)


def python_child(code: str, *, env=None, timeout: float = 300, returncode: int = 0) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter (with faulthandler, so a crash prints where it
    happened); fails unless it exits with ``returncode``, showing the child's output.

    A child killed by a signal nobody sent it is run once more, with a warning that holds
    its output: Taichi 1.7.4 has, rarely, died with SIGSEGV in a child that only started
    the CPU backend and printed one line (seen once in a full test run; 150 runs of the
    same code did not repeat it). A second death fails the test."""
    cmd = [sys.executable, "-X", "faulthandler", "-c", code]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    if out.returncode < 0 and returncode >= 0:
        try:
            name = signal.Signals(-out.returncode).name
        except ValueError:
            name = f"signal {-out.returncode}"
        warnings.warn(f"a Python child died of {name}; run once more. "
                      f"Its stderr: {out.stderr[-3000:]}")
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    assert out.returncode == returncode, (f"the child exited with {out.returncode}, not {returncode}\n"
                                          f"stdout: {out.stdout[-2000:]}\nstderr: {out.stderr[-4000:]}")
    return out


def heaplets(*args) -> int:
    """Run the heaplets command in this process; returns its exit code."""
    from taichi_heaplets import cli
    return cli.main([str(a) for a in args])


def tiny_scene(size: int, taps: int, snapshots_every: int, extra: str = "") -> str:
    """The text of a small CPU scene (A = 12, seed 4) that records metrics every tap."""
    return f"""
name = "tiny"
[lattice]
size = {size}
[model]
tapping_intensity = 12.0
[backend]
arch = "cpu"
[run]
seed = 4
taps = {taps}
progress = false
[record.metrics]
every = 1
[record.snapshots]
every = {snapshots_every}
""" + extra


def write_scene(folder, text: str, name: str = "tiny.toml"):
    """Write a scene file (dedented) into ``folder``; returns its path."""
    import textwrap
    path = folder / name
    path.write_text(textwrap.dedent(text))
    return path


def diagonal_over_axis_radius(h, c: int) -> float:
    """A heap centred at (c, c): its half-height radius along the diagonals over that along
    the axes (1 for a round heap, about 0.7 for a diamond)."""
    import math
    half = h.max() / 2

    def radius(profile):
        """Distance from the centre where the profile falls through half height."""
        k = int(np.argmax(profile < half))
        return k - 1 + (profile[k - 1] - half) / (profile[k - 1] - profile[k])

    axis = np.mean([radius(h[c, c:]), radius(h[c, c::-1]), radius(h[c:, c]), radius(h[c::-1, c])])
    d = np.arange(h.shape[0] - c)
    diag = math.sqrt(2) * np.mean([radius(h[c + d, c + d]), radius(h[c - d, c - d]),
                                   radius(h[c + d, c - d]), radius(h[c - d, c + d])])
    return float(diag / axis)


class SignalAt:
    """A recorder that sends this process a signal at tap k, as Ctrl-C, `kill` or `kill -9` would."""

    def __init__(self, k: int, signum=None):
        import signal
        self.k, self.signum = k, signal.SIGINT if signum is None else signum

    def initialize(self, sim):
        pass

    def due(self, k):
        return k == self.k

    def handle(self, sim, record):
        import os
        os.kill(os.getpid(), self.signum)

    def finalize(self, sim):
        pass
