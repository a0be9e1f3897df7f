"""Figures: metrics.png of a run that writes movies or stills, and `heaplets plot` on a run
folder and on a sweep folder."""
from __future__ import annotations

import json
import os
import textwrap

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import plots
from taichi_heaplets.recorders import read_metrics
from taichi_heaplets.runner import start_run
from taichi_heaplets.scene import load_scene

from helpers import heaplets, tiny_scene, write_scene

STILLS = """
[record.stills]
at = [3, 6]
panel = true
"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run with metrics and stills (6 taps of 16 x 16)."""
    tmp = tmp_path_factory.mktemp("plotrun")
    scene = write_scene(tmp, tiny_scene(size=16, taps=6, snapshots_every=3, extra=STILLS))
    start_run(load_scene(scene), tmp / "run", progress=False)
    return tmp / "run"


def read_png(path):
    from taichi_heaplets.render import read_png
    return read_png(path)


def test_a_run_with_stills_writes_metrics_png(run_dir):
    png = run_dir / "metrics.png"
    assert png.is_file() and read_png(png).shape[1] > 1000
    status = json.loads((run_dir / "run.json").read_text())
    assert str(png) in status["outputs"]
    assert not list(run_dir.rglob(".*tmp*"))


def test_metrics_figure_has_log_axes_and_the_fit(tmp_path):
    """V(k) and l(k) on log-log axes, iterations per tap; the fit of V is analysis's."""
    from taichi_heaplets import analysis
    k = np.arange(0, 201)
    V = 10 * np.where(k < 10, 10.0, np.minimum(k, 120)) ** 0.8 + 0.01 * np.sin(k)     # a rise with plateaus
    V[0] = V[1]
    rows = ["k,mass,l,V,max_slope,unstable_fraction,peaks,iterations,seconds"]
    rows += [f"{kk},100.0,{float(v) ** (1 / 3)!r},{float(v)!r},0.5,0.0,3,{100 + kk},0.01" for kk, v in zip(k, V)]
    table = tmp_path / "metrics.csv"
    table.write_text("\n".join(rows) + "\n")
    fig = plots.draw_metrics(table, title="synthetic")
    ax_v, ax_l, ax_i = fig.axes[:3]
    assert (ax_v.get_xscale(), ax_v.get_yscale()) == ("log", "log")
    assert (ax_l.get_xscale(), ax_l.get_yscale()) == ("log", "log")
    assert ax_i.get_ylabel() == "iterations" and ax_i.get_title() == "relaxation iterations per tap"
    np.testing.assert_array_equal(ax_i.lines[0].get_ydata(), 100 + k[1:])      # k = 0 is off a log axis
    fit = analysis.fit_power_law(V[1:], k[1:])
    assert fit.ok
    labels = [line.get_label() for line in ax_v.lines]
    assert any(lab.startswith(f"fit: z = {fit.z:.3f} ± {fit.z_err:.2g}") for lab in labels), labels
    assert any("(± one run's regression error: a lower bound)" in lab for lab in labels), labels
    assert any(f", {fit.n_bins} bins, the 20-80 % rise" in lab for lab in labels) and fit.n_bins >= plots.FEW_BINS
    import dataclasses
    rough = plots._fit_label(dataclasses.replace(fit, n_bins=plots.FEW_BINS - 1))
    assert f", {plots.FEW_BINS - 1} bins: few, z is rough, the 20-80 % rise" in rough


def test_metrics_figure_says_why_it_has_no_fit(tmp_path):
    """A layer whose V does not rise (no pattern) gets no fit line, and the panel says why,
    in the fit's own words."""
    from taichi_heaplets import analysis
    k = np.arange(0, 101)
    V = 50.0 + 0.01 * np.sin(k)
    rows = ["k,mass,l,V,max_slope,unstable_fraction,peaks,iterations,seconds"]
    rows += [f"{kk},100.0,{float(v) ** (1 / 3)!r},{float(v)!r},0.5,0.0,3,{100 + kk},0.01" for kk, v in zip(k, V)]
    table = tmp_path / "metrics.csv"
    table.write_text("\n".join(rows) + "\n")
    ax_v = plots.draw_metrics(table).axes[0]
    fit = analysis.fit_power_law(V[1:], k[1:])
    assert not fit.ok and fit.status == "no_takeoff"
    assert not any(line.get_label().startswith("fit:") for line in ax_v.lines)
    assert [t.get_text() for t in ax_v.texts] == [f"no fit of z: {fit.note}"]


def test_an_empty_layers_metrics_draw_on_linear_axes_without_a_warning(tmp_path):
    """V = l = 0 at every tap (an empty layer): no log axis, so matplotlib has nothing to
    warn of, and the axis says why it is linear."""
    import warnings
    rows = ["k,mass,l,V,max_slope,unstable_fraction,peaks,iterations,seconds"]
    rows += [f"{kk},0.0,0.0,0.0,0.0,0.0,0,0,0.01" for kk in range(21)]
    table = tmp_path / "metrics.csv"
    table.write_text("\n".join(rows) + "\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = plots.draw_metrics(table)
        plots._save(fig, tmp_path / "metrics.png")
    ax_v, ax_l = fig.axes[:2]
    assert (ax_v.get_yscale(), ax_l.get_yscale()) == ("linear", "linear")
    assert ax_v.get_ylabel() == "V = l³ (no positive value: linear)"


def test_a_run_of_a_tap_or_none_draws_its_points(tmp_path):
    """One tap: its point is marked (a line of one point draws nothing); the initial state
    alone: the axes say there is no tap yet."""
    rows = ["k,mass,l,V,max_slope,unstable_fraction,peaks,iterations,seconds",
            "0,100.0,2.0,8.0,0.5,0.0,3,100,0.01", "1,100.0,2.1,9.261,0.5,0.0,3,120,0.01"]
    table = tmp_path / "metrics.csv"
    table.write_text("\n".join(rows) + "\n")
    ax_v, ax_l, ax_i = plots.draw_metrics(table).axes[:3]
    assert [(line.get_marker(), list(line.get_xdata())) for line in (ax_v.lines[0], ax_i.lines[0])] == [("o", [1])] * 2
    table.write_text("\n".join(rows[:2]) + "\n")
    assert plots.draw_metrics(table).axes[0].get_ylabel() == "V = l³ (no tap yet)"


def test_a_metrics_only_run_writes_no_figure(tmp_path):
    scene = write_scene(tmp_path, tiny_scene(size=12, taps=2, snapshots_every=2))
    start_run(load_scene(scene), tmp_path / "run", progress=False)
    assert not (tmp_path / "run" / "metrics.png").exists()


def test_a_run_without_a_metrics_table_still_gets_its_figure(tmp_path):
    """Stills but no [record.metrics]: the figure's table is kept under frames/."""
    scene = write_scene(tmp_path, textwrap.dedent("""
        [lattice]
        size = 12
        [model]
        tapping_intensity = 12.0
        [backend]
        arch = "cpu"
        [run]
        taps = 4
        progress = false
        [record.stills]
        at = [4]
    """))
    start_run(load_scene(scene), tmp_path / "run", progress=False)
    run = tmp_path / "run"
    assert not (run / "metrics.csv").exists()
    assert (run / "metrics.png").is_file()
    assert list(read_metrics(run / "frames" / "metrics.csv")["k"]) == [0, 1, 2, 3, 4]


def test_plot_command_on_a_run_folder(run_dir, tmp_path, capsys):
    (run_dir / "metrics.png").unlink()
    assert heaplets("plot", run_dir) == 0
    assert (run_dir / "metrics.png").is_file()
    assert f"wrote {run_dir / 'metrics.png'}" in capsys.readouterr().out
    assert heaplets("plot", run_dir, "-o", tmp_path / "fig.svg") == 0
    assert (tmp_path / "fig.svg").read_text().lstrip().startswith("<?xml")


def test_the_title_of_a_killed_run_says_so_and_gives_the_table_s_last_tap(run_dir, tmp_path):
    """run.json of a killed run says running, at a k that may trail its table: the title
    gives the table's last tap and says that the run stopped without ending."""
    import shutil
    import subprocess
    import sys
    folder = tmp_path / "cut"
    shutil.copytree(run_dir, folder)
    table = plots.run_table(folder)
    last = int(read_metrics(table)["k"].max())
    status = json.loads((folder / "run.json").read_text())
    assert plots._run_title(folder, table) == f"{status['scene']}: k = {last} (completed)"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    status.update(status="running", pid=dead.pid, k=last - 1)
    (folder / "run.json").write_text(json.dumps(status))
    assert plots._run_title(folder, table) == f"{status['scene']}: k = {last} (stopped without ending)"
    status.update(pid=os.getpid())              # a live process: it runs
    (folder / "run.json").write_text(json.dumps(status))
    assert plots._run_title(folder, table) == f"{status['scene']}: k = {last} (running)"
    (folder / "run.json").write_text("[]")
    assert plots._run_title(folder, table) is None


@pytest.mark.parametrize("args, message", [
    (["{tmp}/nothing"], "{tmp}/nothing: no such folder; give a run folder (heaplets run) or a sweep folder "
                        "(heaplets sweep)"),
    (["{tmp}"], "{tmp} is neither a run folder (run.json, metrics.csv) nor a sweep folder (sweep.json)"),
    (["{tmp}", "-o", "{tmp}/fig.txt"], "figure file '{tmp}/fig.txt': the suffix '.txt' is not allowed; "
                                       "choose one of .png, .pdf, .svg"),
    (["{tmp}", "-o", "{tmp}"], "-o {tmp}: that is a folder; give the name of a file"),
    (["{tmp}/run.txt"], "{tmp}/run.txt: a file, not a folder; give a run folder (heaplets run) or a sweep folder "
                        "(heaplets sweep) (the file is in {tmp})"),
])
def test_plot_command_errors_are_one_line(tmp_path, capsys, args, message):
    (tmp_path / "run.txt").write_text("")
    code = 2 if "-o" in args else 1             # a bad option: exit 2, as argparse's own
    assert heaplets("plot", *[a.format(tmp=tmp_path) for a in args]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"heaplets: error: {message.format(tmp=tmp_path)}"]


SWEEP = """
name = "plotgrid"
[base]
lattice.size = 24
run.taps = 40
backend.arch = "cpu"
model.hop_scale = 0.2207
[axes]
A = [6.0, 8.0, 16.8]
runs = 2
"""


def test_plot_command_on_a_sweep_folder(tmp_path, capsys):
    th.init(arch="cpu", precision="f32", threads=1)       # the runs' settings: no restart per run
    try:
        path = tmp_path / "sweep.toml"
        path.write_text(textwrap.dedent(SWEEP))
        out = tmp_path / "out"
        assert heaplets("sweep", path, "-o", out, "--serial", "-q") == 0
        assert heaplets("plot", out) == 0
    finally:
        th.init(arch="cpu", precision="f32")
    assert (out / "sweep.png").is_file() and f"wrote {out / 'sweep.png'}" in capsys.readouterr().out
    from taichi_heaplets.sweep import read_table
    summary, curves = read_table(out / "summary.csv"), read_table(out / "mean_curves.csv")
    fig = plots.draw_sweep(out)
    ax_v, ax_z = fig.axes[:2]
    assert (ax_v.get_xscale(), ax_v.get_yscale()) == ("log", "log")
    assert len(ax_v.lines) == 3 and len(ax_v.collections) == 3                 # a mean and a band per point
    for line, p in zip(ax_v.lines, (0, 1, 2)):
        sel = (curves["point"] == p) & (curves["k"] > 0)
        np.testing.assert_allclose(line.get_ydata(), curves["V_mean"][sel])
    assert ax_z.get_xlabel() == "A"
    z = np.array([np.nan if v == "" else float(v) for v in summary["z"]])
    fitted = np.isfinite(z)
    assert fitted.any()
    pts = ax_z.lines[0]
    np.testing.assert_allclose(pts.get_xdata(), np.asarray(summary["A"], dtype=float)[fitted])
    np.testing.assert_allclose(pts.get_ydata(), z[fitted])
    # a point without a fit (A = 16.8 forms no pattern on 24 x 24) is on the axis too, marked, with its status
    A = np.asarray(summary["A"], dtype=float)
    assert not fitted.all() and ax_z.get_xlim()[0] < A.min() and A.max() < ax_z.get_xlim()[1]
    marks = [c for c in ax_z.collections if c.get_label() == "not fitted"]
    assert len(marks) == 1 and len(marks[0].get_offsets()) == int((~fitted).sum())
    assert {t.get_text() for t in ax_z.texts} == {str(v).replace("_", " ") for v in
                                                  np.asarray(summary["fit_status"])[~fitted]}
    assert ax_z.get_title().startswith("exponent z ± error over runs")       # two runs a point
    one = tmp_path / "one"                                                   # one run a point: the fit's own error
    th.init(arch="cpu", precision="f32", threads=1)
    try:
        assert heaplets("sweep", path, "-o", one, "--serial", "-q", "--runs", "1") == 0
    finally:
        th.init(arch="cpu", precision="f32")
    assert plots.draw_sweep(one).axes[1].get_title().startswith("exponent z ± its fit's error (one run a point)")


def test_plot_command_on_an_unfinished_sweep_folder(tmp_path, capsys):
    (tmp_path / "sweep.json").write_text("{}")
    assert heaplets("plot", tmp_path) == 1
    assert capsys.readouterr().err.strip() == (f"heaplets: error: {tmp_path}: no mean_curves.csv; run the sweep "
                                               f"first (heaplets sweep SWEEP -o {tmp_path})")
