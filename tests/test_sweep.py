"""Sweeps: the sweep file, serial and Dask runs giving the same table, skipping what is
done, failures that stay alone, retries of a dead worker, and the example sweeps."""
import csv
import functools
import json
import math
import os
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import cli, schema
from taichi_heaplets import sweep as sw
from helpers import python_child

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "assets" / "sweeps"

GRID = """
name = "grid"
[base]
lattice.size = 16
run.taps = 5
backend.arch = "cpu"
[axes]
A = [12.0, 16.0]
runs = 2
"""


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Taichi here on the settings of the sweeps' runs (CPU, one thread), so that serial
    sweeps need not restart it; the session's settings come back afterwards."""
    yield th.init(arch="cpu", precision="f32", threads=1)
    th.init(arch="cpu", precision="f32")


def write(tmp_path, text, name="sweep.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def table_without_seconds(path):
    """The rows of a results table, less the wall-time column (the one thing that may differ)."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    drop = rows[0].index("seconds")
    return [r[:drop] + r[drop + 1:] for r in rows]


def result_files(out):
    return {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}


# ---------------------------------------------------------------- the sweep file (no Taichi run)
def test_axes_give_every_combination_with_its_seeds(tmp_path):
    s = sw.load_sweep(write(tmp_path, GRID))
    assert len(s.runs) == 4 and len(s.points) == 2
    assert [(r.params["A"], r.seed) for r in s.runs] == [(12.0, 0), (12.0, 1), (16.0, 0), (16.0, 1)]
    assert all(r.params["N"] == r.params["M"] == 16 for r in s.runs)
    assert len({r.id for r in s.runs}) == 4 and s.varied == ("A",)
    assert s.runs[0].id.startswith("A12_s0_")
    # the same file gives the same ids; another scene gives others
    assert [r.id for r in sw.load_sweep(write(tmp_path, GRID)).runs] == [r.id for r in s.runs]
    other = sw.load_sweep(write(tmp_path, GRID), overrides={"run.taps": 6})
    assert not {r.id for r in other.runs} & {r.id for r in s.runs}


def test_a_command_line_key_that_an_axis_sets_is_said_to_be_unused(tmp_path, caplog):
    path = write(tmp_path, GRID)
    with caplog.at_level("WARNING", logger="taichi_heaplets"):
        s = sw.load_sweep(path, overrides={"run.taps": 6})
    assert "is not used" not in caplog.text
    with caplog.at_level("WARNING", logger="taichi_heaplets"):
        s = sw.load_sweep(path, overrides={"model.tapping_intensity": 9.0, "run.taps": 6})
    assert [r.params["A"] for r in s.runs] == [12.0, 12.0, 16.0, 16.0]
    assert (f"{path}: model.tapping_intensity = 9.0 from the command line is not used: the sweep's axes "
            "set it, and the axes win") in caplog.text
    assert "run.taps" not in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="taichi_heaplets"):
        sw.load_sweep(path, overrides={"model": {"tapping_intensity": 9.0, "hop_scale": 0.2}})
    assert "model.tapping_intensity = 9.0 from the command line is not used" in caplog.text
    assert "hop_scale" not in caplog.text


def test_an_interrupted_sweep_says_what_it_kept_and_goes_on_when_run_again(tmp_path, monkeypatch, capsys):
    from taichi_heaplets.sweep import execute
    path, out = write(tmp_path, GRID), tmp_path / "out"
    real, calls = execute.run_task, []

    def interrupted_after_two(task):
        calls.append(task)
        if len(calls) > 2:
            raise KeyboardInterrupt
        return real(task)
    monkeypatch.setattr(execute, "run_task", interrupted_after_two)
    assert cli.main(["sweep", str(path), "-o", str(out), "--serial", "-q"]) == 130
    assert (f"heaplets: sweep interrupted: 2 of 4 runs have their result in {out} (kept); the same command goes "
            "on, skipping them, and writes the tables at the end") in capsys.readouterr().err
    assert cli.main(["plot", str(out)]) == 1
    assert (f"{out}: no mean_curves.csv: the sweep was not finished (2 run results so far); run it again to "
            "finish it") in capsys.readouterr().err
    monkeypatch.setattr(execute, "run_task", real)
    assert cli.main(["sweep", str(path), "-o", str(out), "--serial", "-q"]) == 0
    assert "4 of 4 runs done (2 computed now, 2 already done, 0 failed)" in capsys.readouterr().out


def test_a_grid_overrides_an_axis_given_by_another_name(tmp_path):
    s = sw.load_sweep(write(tmp_path, """
        [base]
        run.taps = 3
        [axes]
        A = 12.0
        N = [16, 24]
        [[grid]]
        size = 20
        [[grid]]
        A = 8.0
        """))
    assert sorted({(r.params["A"], r.params["N"]) for r in s.runs}) == [(8.0, 16), (8.0, 24), (12.0, 20)]
    with pytest.raises(sw.SweepError, match="axis 'size' gives lattice.size a second time"):
        sw.load_sweep(write(tmp_path, "[axes]\nA = 12.0\n[[grid]]\nN = 16\nsize = 20\n"))


def test_grids_take_the_axes_as_defaults(tmp_path):
    s = sw.load_sweep(write(tmp_path, f"""
        scene = "{ROOT / 'assets' / 'scenes' / 'fig1_heaplets_A16.8.toml'}"
        [base]
        run.taps = 3
        [axes]
        xi = 0.2
        runs = 2
        [[grid]]
        A = [14.4, 16.0]
        size = 20
        [[grid]]
        A = 17.6
        size = [[24, 32]]
        seeds = [7]
        """))
    got = [(r.params["A"], r.params["N"], r.params["M"], r.params["hop_scale"], r.seed) for r in s.runs]
    assert got == [(14.4, 20, 20, 0.2, 1), (14.4, 20, 20, 0.2, 2), (16.0, 20, 20, 0.2, 1), (16.0, 20, 20, 0.2, 2),
                   (17.6, 24, 32, 0.2, 7)]     # the scene's run.seed = 1 is the first seed
    assert s.columns == ("A", "N", "M", "hop_scale")
    assert all("[record." not in r.scene and "progress = false" in r.scene for r in s.runs)


@pytest.mark.parametrize("body, words", [
    ("[axes]\nhop_scal = [0.2]", ["unknown axis 'hop_scal'", "did you mean 'hop_scale'"]),
    ("[axes]\n\"run.seed\" = [1, 2]", ["runs = R or seeds"]),
    ("[axes]\nruns = 2\nseeds = [1]", ["not both"]),
    ("[axes]\nruns = 0", ["runs = 0 is not allowed"]),
    ("[axes]\nA = []", ["A = [] is not allowed"]),
    ("[tasks]\nthread = 2", ["unknown key 'thread'"]),
    ("[base]\nrecord.movie = {}", ["record only their metrics"]),
    ("scen = \"x.toml\"", ["unknown key 'scen'", "did you mean 'scene'"]),
])
def test_bad_sweep_files_say_what_is_wrong(tmp_path, body, words):
    base = "[base]\nlattice.size = 16\nrun.taps = 5\nmodel.tapping_intensity = 12.0\n"
    text = body if body.startswith("[base]") else (body + "\n" + base if not body.startswith("[") else base + body)
    with pytest.raises(sw.SweepError) as e:
        sw.load_sweep(write(tmp_path, text))
    for w in words:
        assert w in str(e.value)


def test_example_sweeps_hold_the_paper_ensembles():
    files = sorted(SWEEPS.glob("*.toml"))
    assert {"small.toml", "fig3.toml", "fig4.toml"} <= {f.name for f in files}
    for f in files:
        s = sw.load_sweep(f)
        assert all(r.scene is not None for r in s.runs), f
    fig3 = sw.load_sweep(SWEEPS / "fig3.toml")
    runs = {}
    for r in fig3.runs:
        runs.setdefault((r.params["A"], r.params["N"], r.params["M"]), set()).add(r.seed)
    assert {k: len(v) for k, v in runs.items()} == {(14.4, 80, 80): 10, (16.0, 80, 80): 10, (17.6, 80, 80): 10,
                                                    (18.0, 80, 80): 10, (17.6, 120, 120): 5}
    assert all(r.params["hop_scale"] == 0.2207 for r in fig3.runs) if "hop_scale" in fig3.columns else True
    fig4 = sw.load_sweep(SWEEPS / "fig4.toml")
    A = sorted({r.params["A"] for r in fig4.runs})
    steps = np.diff(A)
    assert A[0] == 2.0 and A[-1] == 20.0 and steps.max() <= 1.0 + 1e-12
    inside = [d for a, d in zip(A, steps) if 14 <= a < 19]
    outside = [d for a, d in zip(A, steps) if not 14 <= a < 19]
    assert max(inside) < min(outside)                       # finer between 14 and 19
    counts = {a: sum(r.params["A"] == a for r in fig4.runs) for a in A}
    assert set(counts.values()) == {10} and {(r.params["N"], r.params["M"]) for r in fig4.runs} == {(80, 80)}


# ---------------------------------------------------------------- serial
def test_serial_sweep_writes_each_result_at_once_and_reruns_only_what_is_missing(tmp_path, capsys):
    path, out = write(tmp_path, GRID), tmp_path / "out"
    seen = []

    def watching(task):         # what is on disk when each task starts
        seen.append(len(list((out / "runs").glob("*.json"))))
        return sw.run_task(task)

    s = sw.load_sweep(path)
    r = sw.run_sweep(s, out, serial=True, progress=False, task_function=watching)
    assert seen == [0, 1, 2, 3] and r.exit_code == 0
    assert (r.done, len(r.computed), r.skipped, r.failed) == (4, 4, 0, [])

    table = sw.read_table(out / "results.csv")
    assert list(table)[:6] == ["point", "A", "N", "M", "seed", "k"]
    assert {"V", "l", "mass", "iterations", "seconds", "run"} <= set(table)
    # every measure of the record, once, between k and run
    assert sorted(list(table)[6:-1]) == sorted(set(schema.MEASURES) - {"k"}) and list(table)[-1] == "run"
    assert len(table["k"]) == 4 * 5 and list(table["k"][:5]) == [1, 2, 3, 4, 5]
    np.testing.assert_allclose(table["V"], table["l"] ** 3, rtol=1e-12)

    # a sweep run is the run of its scene on its own
    sim = th.Simulation((16, 16), th.ModelParams(tapping_intensity=16.0), seed=1)
    h = sim.run(5)
    mine = (table["A"] == 16.0) & (table["seed"] == 1)
    for c in ("V", "l", "mass", "iterations", "peaks", "max_slope"):
        np.testing.assert_array_equal(table[c][mine], h[c])

    # the command: skips what is done, runs the deleted one, draws a bar only when asked
    before = result_files(out)
    gone = sorted(before)[2]
    (out / "runs" / gone).unlink()
    assert cli.main(["sweep", str(path), "-o", str(out), "--serial", "--progress"]) == 0
    cap = capsys.readouterr()
    assert "1/1" in cap.err and "|" in cap.err and "sweep grid: 4 of 4 runs done (1 computed now, 3 already done, 0 failed)" in cap.out
    after = result_files(out)
    assert set(after) == set(before)
    assert [n for n in after if after[n] != before.get(n)] == [gone]
    assert cli.main(["sweep", str(path), "-o", str(out), "--serial"]) == 0
    cap = capsys.readouterr()
    assert "(0 computed now, 4 already done" in cap.out
    assert not any(bar in cap.err for bar in ("run/s", "s/run", "|"))      # no bar off a terminal
    summary = sw.read_table(out / "summary.csv")
    assert list(summary["A"]) == [12.0, 16.0] and list(summary["runs"]) == [2, 2]
    curves = sw.read_table(out / "mean_curves.csv")
    v = table["V"][(table["A"] == 12.0) & (table["k"] == 5)]
    np.testing.assert_allclose(curves["V_mean"][(curves["A"] == 12.0) & (curves["k"] == 5)], v.mean())
    np.testing.assert_allclose(curves["V_std"][(curves["A"] == 12.0) & (curves["k"] == 5)], v.std(ddof=1))


def test_summary_fits_z_with_an_error_bar(tmp_path):
    text = GRID.replace("run.taps = 5", "run.taps = 40").replace("A = [12.0, 16.0]", "A = [16.0]")
    out = tmp_path / "out"
    r = sw.run_sweep(sw.load_sweep(write(tmp_path, text)), out, serial=True, progress=False)
    (row,) = r.summary
    table = sw.read_table(out / "results.csv")
    V = np.stack([table["V"][table["seed"] == s] for s in (0, 1)])
    fit = th.analysis.fit_ensemble(V, np.arange(1, 41))
    assert row["fit_status"] == fit.status and row["runs"] == 2 and row["taps"] == 40
    if fit.ok:
        assert (row["z"], row["z_err"]) == (fit.z, fit.z_err)
        assert f"{fit.z:.3g} ± {fit.z_err:.2g}" in r.text
    assert row["pattern"] == th.analysis.detect_pattern(V, np.arange(1, 41)).pattern


def test_batched_runs_give_the_table_of_separate_runs(tmp_path, monkeypatch):
    path = write(tmp_path, GRID)
    alone = sw.run_sweep(sw.load_sweep(path), tmp_path / "alone", serial=True, progress=False)
    batched = sw.run_sweep(sw.load_sweep(path, batch=4), tmp_path / "batched", serial=True, progress=False)
    assert alone.exit_code == batched.exit_code == 0
    assert table_without_seconds(tmp_path / "alone" / "results.csv") == \
        table_without_seconds(tmp_path / "batched" / "results.csv")
    replicas = {json.loads(p.read_text())["replicas"] for p in (tmp_path / "batched" / "runs").glob("*.json")}
    assert replicas == {4}

    # a batch that fails is run again one run at a time
    from taichi_heaplets import simulation
    real_run = simulation.Simulation.run

    def run(self, *a, **k):
        if self.batched:
            raise RuntimeError("batch trouble")
        return real_run(self, *a, **k)

    monkeypatch.setattr(simulation.Simulation, "run", run)
    retried = sw.run_sweep(sw.load_sweep(path, batch=4), tmp_path / "retried", serial=True, progress=False)
    assert retried.exit_code == 0 and retried.done == 4
    assert table_without_seconds(tmp_path / "retried" / "results.csv") == \
        table_without_seconds(tmp_path / "alone" / "results.csv")


def test_tables_are_written_as_parquet_too_when_pyarrow_is_there(tmp_path):
    pq = pytest.importorskip("pyarrow.parquet")
    out = tmp_path / "out"
    sw.run_sweep(sw.load_sweep(write(tmp_path, GRID)), out, serial=True, progress=False)
    for name in ("results", "mean_curves", "summary"):
        t = pq.read_table(out / f"{name}.parquet").to_pydict()
        c = sw.read_table(out / f"{name}.csv")
        assert list(t) == list(c)
        for col in ("A", "k", "V", "V_mean", "z"):
            if col in c and c[col].dtype != object:
                np.testing.assert_array_equal(np.asarray(t[col], dtype=float), c[col].astype(float))


def test_a_sweep_run_imports_no_movie_or_figure_packages(tmp_path):
    path = write(tmp_path, GRID.replace("A = [12.0, 16.0]", "A = 12.0").replace("runs = 2", "runs = 1"))
    code = textwrap.dedent(f"""
        import sys
        from taichi_heaplets import sweep
        r = sweep.run_sweep(sweep.load_sweep({str(path)!r}), {str(tmp_path / 'out')!r}, serial=True, progress=False)
        assert r.done == 1, r.text
        print(sorted(m for m in ("matplotlib", "imageio", "imageio_ffmpeg", "PIL") if m in sys.modules))
        """)
    env = {**os.environ, "TI_ARCH": "x64"}
    p = python_child(code, env=env)
    assert p.stdout.strip().splitlines()[-1] == "[]"


def test_without_dask_the_message_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)
    path = write(tmp_path, GRID)
    with pytest.raises(sw.SweepError, match=r"pip install 'taichi_heaplets\[dist\]'"):
        sw.run_sweep(sw.load_sweep(path), tmp_path / "out")
    assert cli.main(["sweep", str(path), "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "dask[distributed] is not installed" in err and "--serial" in err
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- Dask
@pytest.fixture(scope="module")
def client():
    """One local cluster for the module: 2 spawned worker processes, one thread each."""
    distributed = pytest.importorskip("distributed")
    import dask
    with dask.config.set({"distributed.worker.multiprocessing-method": "spawn",
                          "distributed.scheduler.allowed-failures": 3}):
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                      silence_logs=40) as cluster, distributed.Client(cluster) as c:
            yield c


def test_a_stored_result_of_another_realisation_is_run_again(tmp_path, capsys):
    """A result written before ``schema.REALISATION`` (no realisation in it, as 0.3.0 wrote
    them) or under another is computed again; the others are kept."""
    path, out = write(tmp_path, GRID), tmp_path / "out"
    s = sw.load_sweep(path)
    assert sw.run_sweep(s, out, serial=True, progress=False).exit_code == 0
    old, other = sorted(result_files(out))[:2]
    for name, realisation in ((old, None), (other, "0.1")):
        data = json.loads((out / "runs" / name).read_text())
        assert data["realisation"] == schema.REALISATION
        data.pop("realisation") if realisation is None else data.update(realisation=realisation)
        (out / "runs" / name).write_text(json.dumps(data))
    before = result_files(out)
    r = sw.run_sweep(s, out, serial=True, progress=True)
    assert (r.done, len(r.computed), r.skipped) == (4, 2, 2)
    assert (f"grid: 2 stored results in {out} were drawn by another realisation than this version's "
            f"({schema.REALISATION}); they run again") in capsys.readouterr().err
    after = result_files(out)
    assert {n for n in after if after[n] != before[n]} == {old, other}
    for name in (old, other):
        assert json.loads((out / "runs" / name).read_text())["realisation"] == schema.REALISATION


def test_dask_gives_exactly_the_serial_table_and_reruns_only_the_missing_run(client, tmp_path):
    path = write(tmp_path, GRID)
    serial = sw.run_sweep(sw.load_sweep(path), tmp_path / "serial", serial=True, progress=False)
    out = tmp_path / "dask"
    r = sw.run_sweep(sw.load_sweep(path), out, scheduler=client, progress=False)
    assert serial.exit_code == r.exit_code == 0 and len(r.computed) == 4
    assert table_without_seconds(out / "results.csv") == table_without_seconds(tmp_path / "serial" / "results.csv")
    pids = {json.loads(p.read_text())["pid"] for p in (out / "runs").glob("*.json")}
    assert os.getpid() not in pids                      # the runs ran in the worker processes
    assert (out / "summary.csv").read_text() == (tmp_path / "serial" / "summary.csv").read_text()

    before = result_files(out)
    gone = sorted(before)[1]
    (out / "runs" / gone).unlink()
    again = sw.run_sweep(sw.load_sweep(path), out, scheduler=client, progress=False)
    assert [f"{i}.json" for i in again.computed] == [gone] and again.skipped == 3
    after = result_files(out)
    assert [n for n in after if after[n] != before.get(n)] == [gone]
    assert table_without_seconds(out / "results.csv") == table_without_seconds(tmp_path / "serial" / "results.csv")


def _heavy_for_A16(task):
    """The worker builds the runs at A = 16 on a layer of 1e9 grains a site (more than the
    scatter holds), so they fail there, in the worker, with a real traceback."""
    for run in task["runs"]:
        if run["id"].startswith("A16"):
            run["scene"] = run["scene"].replace("background = 1.0", "background = 1000000000.0")
    return sw.run_task(task)


def test_a_task_that_fails_in_its_worker_fails_alone_with_its_message(client, tmp_path):
    path = write(tmp_path, """
        name = "bad"
        [base]
        lattice.size = 16
        run.taps = 5
        backend.arch = "cpu"
        initial.kind = "two_heaps"
        [axes]
        A = [12.0, 16.0]
        """)
    out = tmp_path / "out"
    import cloudpickle          # send _heavy_for_A16 itself, so workers need not import this file
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    r = sw.run_sweep(sw.load_sweep(path), out, scheduler=client, progress=False, task_function=_heavy_for_A16)
    assert r.exit_code == 1 and r.done == 1 and len(r.failed) == 1
    (f,) = r.failed
    assert f.params["A"] == 16.0
    assert "total mass" in f.error and "exceeds the allowed" in f.error      # found when the worker builds it
    stored = json.loads((out / "failed" / f"{f.id}.json").read_text())
    assert stored["params"]["A"] == 16.0 and "Traceback" in stored["traceback"]
    assert "A = 16, N = 16, M = 16, seed 0: ValueError: heights: total mass" in r.text
    table = sw.read_table(out / "results.csv")
    assert set(table["A"]) == {12.0} and len(table["k"]) == 5
    # a rerun retries the failed run and skips the finished one
    again = sw.run_sweep(sw.load_sweep(path), out, scheduler=client, progress=False, task_function=_heavy_for_A16)
    assert again.computed == [] and again.skipped == 1 and len(again.failed) == 1


def test_a_bad_value_at_any_point_stops_the_sweep_before_any_run(tmp_path, capsys):
    path = write(tmp_path, GRID.replace("A = [12.0, 16.0]", "A = [8.0, -3]"))
    out = tmp_path / "out"
    sweep = sw.load_sweep(path)             # reading it works: --list shows the bad runs
    assert [r.scene is None for r in sweep.runs] == [False, False, True, True]
    ran = []
    with pytest.raises(sw.SweepError) as e:
        sw.run_sweep(sweep, out, serial=True, progress=False, task_function=lambda t: ran.append(t) or [])
    assert str(e.value) == (f"{path}: 2 of 4 runs (1 of 2 parameter points) cannot run, so nothing was run: "
                            "A = -3, N = 16, M = 16: [model] tapping_intensity (A) = -3 is out of range; "
                            "allowed: [0, inf)")
    assert ran == [] and not out.exists()
    assert cli.main(["sweep", str(path), "-o", str(out), "--serial", "-q"]) == 2
    err = capsys.readouterr().err
    assert err == f"heaplets: error: {e.value}\n" and not out.exists()
    assert cli.main(["sweep", str(path), "-o", str(out), "--list"]) == 0
    assert "bad: [model] tapping_intensity (A) = -3 is out of range" in capsys.readouterr().out
    # the initial state's mass too, as a run checks it before its folder is made
    heavy = write(tmp_path, GRID.replace("A = [12.0, 16.0]", "A = 12.0\n\"initial.background\" = [1.0, 1e9]")
                  .replace("[axes]", "initial.kind = \"two_heaps\"\n[axes]"), name="heavy.toml")
    with pytest.raises(sw.SweepError, match=r"2 of 4 runs \(1 of 2 parameter points\) cannot run, so nothing "
                                            r"was run: A = 12, N = 16, M = 16, initial.background = 1e\+09: "
                                            r"\[initial\] kind = 'two_heaps' gives [0-9.e+]+ grains in one "
                                            r"replica; allowed: at most"):
        sw.run_sweep(sw.load_sweep(heavy), out, serial=True, progress=False)
    assert not out.exists()
    capsys.readouterr()
    # one fault at every point (a misspelt --set) is said once
    assert cli.main(["sweep", str(write(tmp_path, GRID)), "-o", str(out), "--serial", "-q",
                     "--set", "model.tapping_intensty=3"]) == 2
    err = capsys.readouterr().err
    assert "4 of 4 runs (2 of 2 parameter points) cannot run, so nothing was run: at every point: [model] " \
           "unknown key 'tapping_intensty'" in err and err.count("unknown key") == 1
    # ... and one fault at some points, with those points named
    some = write(tmp_path, GRID.replace("runs = 2", '"initial.kind" = ["random", "file"]\nruns = 1'), "some.toml")
    assert cli.main(["sweep", str(some), "-o", str(out), "--serial", "-q"]) == 2
    assert capsys.readouterr().err.endswith(
        "2 of 4 runs (2 of 4 parameter points) cannot run, so nothing was run: at A = 12, N = 16, M = 16, "
        "initial.kind = file; A = 16, N = 16, M = 16, initial.kind = file: [initial] path is required\n")


def _die_once(task, marker):
    """Kill the worker process the first time; run the task the next time."""
    with open(marker, "a") as f:
        f.write(f"{os.getpid()}\n")
    if len(Path(marker).read_text().split()) == 1:
        os._exit(1)
    return sw.run_task(task)


def test_the_run_of_a_killed_worker_is_retried(client, tmp_path):
    path = write(tmp_path, GRID.replace("A = [12.0, 16.0]", "A = 12.0").replace("runs = 2", "runs = 1"))
    marker = tmp_path / "attempts"
    import cloudpickle          # send _die_once itself, so workers need not import this file
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    r = sw.run_sweep(sw.load_sweep(path), tmp_path / "out", scheduler=client, progress=False,
                     task_function=functools.partial(_die_once, marker=str(marker)))
    attempts = marker.read_text().split()
    assert r.exit_code == 0 and r.done == 1 and len(attempts) == 2 and attempts[0] != attempts[1]
    serial = sw.run_sweep(sw.load_sweep(path), tmp_path / "serial", serial=True, progress=False)
    assert table_without_seconds(tmp_path / "out" / "results.csv") == \
        table_without_seconds(tmp_path / "serial" / "results.csv") and serial.done == 1


def test_a_dotted_axis_key_needs_no_quotes(tmp_path):
    quoted = sw.load_sweep(write(tmp_path, GRID.replace("runs = 2", '"model.hop_scale" = [0.1, 0.2]'), "q.toml"))
    bare = sw.load_sweep(write(tmp_path, GRID.replace("runs = 2", "model.hop_scale = [0.1, 0.2]\n"
                                                                  "initial.kind = \"two_heaps\""), "b.toml"))
    assert [r.params["hop_scale"] for r in quoted.runs] == [0.1, 0.2, 0.1, 0.2] and len(bare.runs) == 4
    assert [(r.params["A"], r.params["hop_scale"]) for r in bare.runs] == \
        [(r.params["A"], r.params["hop_scale"]) for r in quoted.runs]
    assert all("kind = \"two_heaps\"" in r.scene for r in bare.runs)


def test_an_arch_that_is_not_there_stops_a_local_sweep_before_any_run(tmp_path, monkeypatch):
    from taichi_heaplets import backend
    monkeypatch.delenv("TI_ARCH", raising=False)
    monkeypatch.setattr(backend, "available_archs", lambda: ["cpu"])
    path = write(tmp_path, GRID.replace('backend.arch = "cpu"', 'backend.arch = "cpu"\n[[grid]]\n[[grid]]\n'
                                        'A = 12.0\n"backend.arch" = "vulkan"'))
    with pytest.raises(sw.SweepError) as e:
        sw.run_sweep(sw.load_sweep(path), tmp_path / "out", serial=True, progress=False)
    assert str(e.value) == (f"{path}: arch = 'vulkan' is not available on this machine: no Vulkan loader "
                            "(libvulkan.so.1) found; archs present: cpu; use arch = 'auto' to run on what there is")
    assert not (tmp_path / "out").exists()


def test_a_folder_that_held_other_runs_is_named(tmp_path, caplog):
    """Rerunning a folder with another sweep (here another base) warns that the former's
    runs leave the results table; rerunning the same sweep does not."""
    out = tmp_path / "out"
    path = write(tmp_path, GRID.replace("A = [12.0, 16.0]", "A = [12.0]").replace("runs = 2", "runs = 1"))
    sw.run_sweep(sw.load_sweep(path), out, serial=True, progress=False)
    with caplog.at_level("WARNING", logger="taichi_heaplets"):
        sw.run_sweep(sw.load_sweep(path), out, serial=True, progress=False)
    assert "runs it held are not in this sweep" not in caplog.text
    with caplog.at_level("WARNING", logger="taichi_heaplets"):
        r = sw.run_sweep(sw.load_sweep(path, overrides={"run.taps": 6}), out, serial=True, progress=False)
    assert f"{out}: 1 of the 1 runs it held are not in this sweep" in caplog.text
    assert "1 runs are new" in caplog.text and len(r.computed) == 1
    assert set(sw.read_table(out / "results.csv")["k"]) == set(range(1, 7))     # the new run alone


def test_the_runs_ids_stay_those_of_the_folders_made_before():
    """A run's id keys its stored result: a change to what a scene writes (Scene.to_dict,
    which the id hashes) would make every sweep folder made before run everything again.
    These are the ids of version 0.4's sweeps, which change only where the scenes do (a
    new realisation of the draws reruns a run through its stored result, not its id)."""
    assets = Path(__file__).resolve().parent.parent / "assets" / "sweeps"
    small, fig4 = sw.load_sweep(assets / "small.toml"), sw.load_sweep(assets / "fig4.toml")
    assert small.runs[0].id == "A8-N32-M32_s1_3143b30d96"
    assert (fig4.runs[0].id, fig4.runs[-1].id) == ("A2_s1_b97afc67a0", "A20_s10_7d378f495e")


# ---------------------------------------------------------------- signals from outside
LONG = (GRID.replace('name = "grid"', 'name = "long"').replace("run.taps = 5", "run.taps = 1000000\nbackend.threads = 1")
        .replace("A = [12.0, 16.0]", "A = [12.0]"))         # two runs of a million taps


def signalled_sweep(tmp_path, signum, *extra, after: float = 4.0) -> tuple[int, str]:
    """A sweep of two long runs, in a session of its own with SIGINT at its default (as a
    terminal's foreground job), sent ``signum`` (to the whole process group, as a Ctrl-C
    at the terminal is) ``after`` seconds from its sweep.json (4 s: its runs are under
    way); its exit status and its output."""
    import os
    import signal
    import subprocess
    import time
    path, out = write(tmp_path, LONG), tmp_path / "out"
    child = subprocess.Popen([sys.executable, "-m", "taichi_heaplets", "sweep", str(path), "-o", str(out), "-q",
                              *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while not (out / "sweep.json").is_file() and time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.1)
        time.sleep(after)
        os.killpg(child.pid, signum)
        text, _ = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    return child.returncode, text


@pytest.mark.parametrize("after", [0.0, 4.0])
def test_a_ctrl_c_at_the_terminal_stops_a_dask_sweep_without_a_traceback(tmp_path, after):
    """The local cluster's worker processes ignore SIGINT once started (sweep.worker), so a
    Ctrl-C, which reaches every process of the group, stops the sweep through its own
    process alone: the one line that says what it kept, no worker's traceback. A Ctrl-C
    while the cluster starts stops it too (workers still starting may print theirs)."""
    pytest.importorskip("distributed")
    import signal
    rc, text = signalled_sweep(tmp_path, signal.SIGINT, "--workers", "2", after=after)
    assert rc == 130, text
    assert f"heaplets: sweep interrupted: 0 of 2 runs have their result in {tmp_path / 'out'} (kept)" in text
    if after:
        assert "Traceback" not in text and "KeyboardInterrupt" not in text, text


def test_sigterm_stops_a_sweep_as_ctrl_c_does(tmp_path):
    import signal
    rc, text = signalled_sweep(tmp_path, signal.SIGTERM, "--serial")
    assert rc == 128 + signal.SIGTERM, text
    assert f"heaplets: sweep terminated: 0 of 2 runs have their result in {tmp_path / 'out'} (kept)" in text
    assert "Traceback" not in text, text


def test_a_folder_left_by_a_killed_sweep_is_taken_again_and_its_temporaries_removed(tmp_path, capsys):
    """A sweep killed as it began leaves at most its manifest's temporary file and empty
    runs/ and failed/ folders: the same command takes the folder. Temporary files that a kill
    left are removed when the sweep starts again; one whose writer still runs is left."""
    path = write(tmp_path, GRID)
    began = tmp_path / "began"
    (began / "runs").mkdir(parents=True)
    (began / "failed").mkdir()
    (began / ".sweep.tmp999999999.json").write_text("{")
    assert cli.main(["sweep", str(path), "-o", str(began), "--serial", "-q"]) == 0
    assert (began / "sweep.json").is_file() and len(list((began / "runs").glob("*.json"))) == 4
    stray = [began / ".results.tmp999999999.csv", began / "runs" / ".x.tmp999999999.json"]
    live = began / f".summary.tmp{os.getppid()}.csv"        # a process still writing it (this one's parent)
    for p in stray + [live]:
        p.write_text("x")
    assert cli.main(["sweep", str(path), "-o", str(began), "--serial", "-q"]) == 0
    assert not any(p.exists() for p in stray) and live.exists()
    assert not list(began.glob(".sweep.tmp*"))
    other = tmp_path / "other"
    (other / "runs").mkdir(parents=True)
    (other / "runs" / "mine.txt").write_text("x")             # not what a sweep leaves: refused
    assert cli.main(["sweep", str(path), "-o", str(other), "--serial", "-q"]) == 2
    assert "exists and is not a sweep folder (no sweep.json)" in capsys.readouterr().err


def test_a_table_read_back_gives_numbers_with_nan_for_empty_cells(tmp_path):
    """summary.csv leaves z empty where a point has no fit: read_table reads that column
    as floats with nan there, so it can be computed with; columns of words stay words."""
    path = tmp_path / "t.csv"
    path.write_text("point,A,z,fit_status,note\n0,12.0,1.0022,ok,\n1,8.0,,no_takeoff,\n2,6,0.5,ok,x\n")
    t = sw.read_table(path)
    assert t["point"].dtype.kind == "i" and list(t["point"]) == [0, 1, 2]
    assert t["A"].dtype.kind == "f" and list(t["A"]) == [12.0, 8.0, 6.0]
    assert t["z"].dtype.kind == "f" and t["z"][0] == 1.0022 and math.isnan(t["z"][1])
    assert list(t["fit_status"]) == ["ok", "no_takeoff", "ok"] and list(t["note"]) == ["", "", "x"]
    empty = tmp_path / "e.csv"
    empty.write_text("a,b\n,\n,\n")
    assert sw.read_table(empty)["a"].dtype == object
