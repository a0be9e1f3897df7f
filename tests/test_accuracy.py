"""The accuracy study: Pareto fronts, the grid, what the study measures, the command and
the demo (short forms)."""
from __future__ import annotations

import csv
import importlib.util
import io
import json
import os
import signal
import textwrap
from pathlib import Path

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import accuracy as acc
from taichi_heaplets import cli
from helpers import python_child

DEMO = Path(__file__).parent.parent / "demos" / "accuracy.py"


# ---------------------------------------------------------------- fronts
def test_strict_pareto_front():
    t = [1.0, 2.0, 3.0, 2.0, 4.0, 1.0]
    e = [5.0, 3.0, 1.0, 4.0, 1.0, 5.0]
    # (2, 4) is beaten by (2, 3); (4, 1) by (3, 1); the two (1, 5) tie and both stay
    np.testing.assert_array_equal(acc.pareto_front(t, e), [True, True, True, False, False, True])


def test_front_resolutions_ignore_small_differences():
    t = [1.00, 1.05, 2.0]
    e = [1.0, 1.0, 0.999]
    np.testing.assert_array_equal(acc.pareto_front(t, e), [True, False, True])
    # with 10 % and 1 % resolutions the first two tie, and the third's 0.1 % better error no
    # longer pays for twice the time
    np.testing.assert_array_equal(acc.pareto_front(t, e, 0.1, 0.01), [True, True, False])
    # a point much faster at the same error (within 1 %) does beat
    np.testing.assert_array_equal(acc.pareto_front([1.0, 2.0], [1.0, 0.995], 0.1, 0.01), [True, False])


def test_nan_points_are_never_on_the_front_and_beat_nobody():
    np.testing.assert_array_equal(acc.pareto_front([1.0, np.nan, 2.0], [np.nan, 0.0, 1.0]), [False, False, True])


# ---------------------------------------------------------------- the grid
def test_grid_varies_each_setting_around_the_defaults():
    g = acc.grid((0.5, 1.0, 2.0), (1e-2, 1e-3), (4, 16), ("f64", "f32"))
    assert len(g) == 2 * (3 * 2 + 1)           # the (1, 1e-3, 16) of both lists counted once
    for prec in ("f64", "f32"):
        defaults = [s for s in g if s.precision == prec and s.role == "default"]
        assert [s.solver for s in defaults] == [th.SolverParams()]
    assert {s.solver.check_interval for s in g if s.solver.dt_safety != 1.0} == {16}
    full = acc.grid((0.5, 1.0), (1e-2,), (4, 16), ("f32",), full=True)
    assert len(full) == 4 + 1                  # the product, and the defaults
    extra = acc.grid((1.0,), (1e-3,), (16,), ("f32",), extra=[th.SolverParams(dt_safety=2.5)])
    assert [s.role for s in extra] == ["default", "scene"]


def test_bad_study_arguments():
    p = acc.default_problem((8, 8), taps=1, start_tap=0)
    with pytest.raises(ValueError) as e:
        acc.run_accuracy(p, repeats=0)
    assert str(e.value) == "repeats = 0 is out of range; allowed: integers >= 1"
    with pytest.raises(ValueError) as e:
        acc.run_accuracy(p, cost="money")
    assert str(e.value) == "cost = 'money' is not allowed; choose one of 'wall', 'cpu', 'iterations'"
    with pytest.raises(ValueError) as e:
        acc.Setting("f16", th.SolverParams())
    assert str(e.value) == "precision = 'f16' is not allowed; choose 'f32' or 'f64'"
    with pytest.raises(ValueError) as e:
        acc.default_problem((8, 8), start_tap=-1)
    assert str(e.value) == "start_tap = -1 is out of range; allowed: integers >= 0"


def test_the_warm_up_compiles_the_launch_plan_that_is_timed(monkeypatch):
    """The warm-up runs on the problem's own lattice, so that it compiles the kernels of the
    timed runs' launch plan (the plan follows the lattice: an 8 x 8 warm-up took 8 lanes
    where a 16 x 16 study takes 16, and the study timed rkl1's compilation, 1.5 s, as the
    defaults' relaxation at 64 x 64)."""
    from taichi_heaplets import simulation
    plans = []
    real = simulation.Simulation.__init__

    def recorded(self, *args, **kwargs):
        real(self, *args, **kwargs)
        plans.append((self.backend.precision, self.plan))
    monkeypatch.setattr(simulation.Simulation, "__init__", recorded)
    p = acc.default_problem((16, 16), taps=1, start_tap=0)
    acc.run_accuracy(p, [acc.Setting("f32", th.SolverParams())], repeats=1, arch="cpu")
    th.init(arch="cpu", precision="f32")
    assert sorted({precision for precision, _ in plans}) == ["f32", "f64"]      # the setting, the reference
    assert len(set(plans)) == 2, plans              # one plan a precision: warm-up and timed runs alike


# ---------------------------------------------------------------- a study
@pytest.fixture(scope="module")
def report():
    problem = acc.default_problem((16, 16), taps=2, start_tap=3)
    # the explicit scheme's grid (the properties of its step below), and the default setting
    settings = acc.grid((0.5, 1.0, 2.0), (1e-3,), (4, 16), ("f64", "f32"), schemes=("explicit",))
    r = acc.run_accuracy(problem, settings, repeats=1, arch="cpu")
    yield r
    th.init(arch="cpu", precision="f32")


def rows(report, case, precision=None, **solver):
    out = [r for r in report.rows if r.case == case and (precision is None or r.setting.precision == precision)
           and all(getattr(r.setting.solver, k) == v for k, v in solver.items())]
    return out


def test_study_restores_the_backend(report):
    assert th.backend.current().precision == "f32"
    sim = th.Simulation((4, 4), th.ModelParams(1.0))          # a new Simulation works after the study
    assert sim.heights().dtype == np.float32


def test_every_setting_runs_every_case(report):
    settings = report.settings()
    assert len(report.rows) == len(settings) * len(acc.CASES)
    roles = [s.role for s in settings]
    assert roles.count("reference") == 1 and roles.count("reference check") == 1 and roles.count("default") == 2
    for r in report.rows:
        assert r.converged and r.seconds > 0 and r.iterations >= 0 and r.cpu_seconds >= 0


def test_reference_has_no_error_and_its_check_is_small(report):
    for case in acc.CASES:
        ref = [r for r in rows(report, case) if r.setting.role == "reference"][0]
        assert ref.L1 == ref.Linf == ref.V_rel == 0
        assert ref.V == pytest.approx(report.reference_V[case])
    for case in ("relax", "heap", "tap"):
        check = report.reference_error(case)
        explicit = rows(report, case, "f64", dt_safety=1.0, check_interval=16, scheme="explicit")[0]
        assert check.L1 < 0.5 * explicit.L1      # the reference resolves the explicit step's error


def test_error_is_first_order_in_the_step(report):
    """The explicit step's error in the relaxed field scales like dt (dt_safety c)."""
    for case in ("relax", "tap"):
        e = {c: rows(report, case, "f64", dt_safety=c, check_interval=16, scheme="explicit")[0].L1
             for c in (0.5, 1.0, 2.0)}
        assert 1.4 < e[1.0] / e[0.5] < 3.0 and 1.4 < e[2.0] / e[1.0] < 3.0, e


def test_check_interval_changes_the_time_not_the_result(report):
    for case in acc.CASES:
        for prec in ("f64", "f32"):
            a, b = (rows(report, case, prec, dt_safety=1.0, check_interval=k, scheme="explicit")[0]
                    for k in (4, 16))
            assert (a.L1, a.Linf, a.V_rel, a.iterations) == (b.L1, b.Linf, b.V_rel, b.iterations)


def test_float32_errors_are_those_of_float64_and_mass_drift_is_round_off(report):
    """Rounding is far below the step's error: float32 gives the float64 error to 1 %."""
    for case in ("relax", "heap", "tap"):
        a, b = (rows(report, case, p, dt_safety=1.0, check_interval=16, scheme="explicit")[0] for p in ("f32", "f64"))
        assert a.L1 == pytest.approx(b.L1, rel=1e-2)
    for r in report.rows:
        assert r.mass_drift < (1e-6 if r.setting.precision == "f32" else 1e-12)


def test_slope_tolerance_biases_the_heap():
    """The heap case under the explicit scheme: tol = 1e-2 leaves the cone steeper, V ~ s^3
    several per cent high; tol = 1e-3 ten times less. (A super step can take the excess from
    above 1e-2 to below 1e-3 at once: under rkl1 both tolerances give this cone the same V.)"""
    problem = acc.default_problem((24, 24), taps=1, start_tap=0)
    settings = acc.grid((1.0,), (1e-2, 1e-3), (16,), ("f32",), schemes=("explicit",))
    r = acc.run_accuracy(problem, settings, repeats=1)
    loose, tight = (rows(r, "heap", "f32", slope_tolerance=t, scheme="explicit")[0] for t in (1e-2, 1e-3))
    assert loose.V > tight.V > r.reference_V["heap"]
    assert loose.V_rel > 5 * tight.V_rel
    assert loose.V_rel < 3 * 1e-2 / th.ModelParams(1.0).critical_slope     # at most V ~ (1 + tol / s_c)^3
    assert th.backend.current().precision == "f32"


def test_fronts_and_the_defaults_verdicts(report):
    for case in acc.CASES:
        case_rows = [r for r in rows(report, case) if r.setting.role != "reference"]
        for m in acc.METRICS:
            on = [r for r in case_rows if r.front[m]]
            assert on, (case, m)
            # nothing on the front is beaten by anything, within the resolutions
            t = np.array([r.seconds for r in case_rows])
            e = np.array([getattr(r, m) for r in case_rows])
            for r in on:
                beaten = (t <= r.seconds * 1.1) & (e <= getattr(r, m) * 1.01) & \
                         ((t * 1.1 < r.seconds) | (e * 1.01 < getattr(r, m)))
                assert not beaten.any()
    verdict = report.defaults_on_front()
    assert set(verdict) == {(p, c, m) for p in ("f64", "f32") for c in acc.CASES for m in acc.METRICS}
    joint = report.joint_front()
    assert any(joint.values()) and not any(joint[s] for s in joint if s.role == "reference")
    # by iterations (a deterministic cost) the check intervals tie, so K = 4 is on a front if K = 16 is
    report.refront(cost="iterations")
    for case in acc.CASES:
        a, b = (rows(report, case, "f64", dt_safety=1.0, check_interval=k, scheme="explicit")[0] for k in (4, 16))
        assert a.front == b.front
    report.refront(cost="wall")


def test_table_csv_and_plot(report, tmp_path):
    text = report.table()
    for case in acc.CASES:
        assert f"case {case} (V_ref = " in text
    assert "defaults (f32) on the joint front: " in text
    table = list(csv.DictReader(io.StringIO(report.to_csv())))
    assert len(table) == len(report.rows)
    assert set(table[0]) == set(acc.Report.COLUMNS)
    first = report.rows[0]
    assert float(table[0]["L1"]) == first.L1 and table[0]["case"] == first.case
    png = report.plot(tmp_path / "accuracy.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_importing_the_module_starts_neither_taichi_nor_matplotlib():
    """The command registry imports every command module to build the parser."""
    code = ("import argparse, sys, taichi_heaplets.accuracy, taichi_heaplets.commands.accuracy as a; "
            "a.add_parser(argparse.ArgumentParser().add_subparsers()); "
            "print('taichi' in sys.modules, 'matplotlib' in sys.modules)")
    out = python_child(code).stdout
    assert out.strip().splitlines()[-1] == "False False"


# ---------------------------------------------------------------- the command and the demo
QUICK = ["--taps", "1", "--from-tap", "1", "--dt-safety", "1", "--tolerance", "1e-3", "--check-interval", "16",
         "--repeats", "1"]


def test_accuracy_command(tmp_path, capsys):
    out = tmp_path / "acc"
    assert cli.main(["accuracy", "--size", "8", "--precision", "f32", "-o", str(out), *QUICK]) == 0
    stdout = capsys.readouterr().out
    assert "case relax" in stdout and "case heap" in stdout and f"wrote {out / 'accuracy.csv'}" in stdout
    table = list(csv.DictReader((out / "accuracy.csv").open()))
    assert {r["precision"] for r in table} == {"f64", "f32"}          # the reference is f64
    assert (out / "accuracy.png").stat().st_size > 0
    about = json.loads((out / "accuracy.json").read_text())
    assert about["complete"] is True and about["versions"] == th.backend.versions()
    assert about["problem"]["shape"] == [8, 8] and about["options"]["precision"] == ["f32"]
    assert len(about["settings"]) == len({(r["precision"], r["role"], r["scheme"], r["dt_safety"], r["slope_tolerance"],
                                           r["check_interval"]) for r in table})
    assert th.backend.current().precision == "f32"


def test_an_interrupted_study_keeps_the_settings_it_finished(tmp_path, capsys, monkeypatch):
    """A Ctrl-C after the reference and two more settings: accuracy.csv holds those three,
    accuracy.json says it is not complete, the exit status is 130. Before the reference
    is done there is nothing to keep."""
    from taichi_heaplets import accuracy
    real = accuracy._Runner.warm_up
    for allowed, kept in ((3, 3), (0, None)):
        calls = []

        def warm_up(self, setting, calls=calls, allowed=allowed):
            if len(calls) == allowed:
                raise KeyboardInterrupt
            calls.append(setting)
            return real(self, setting)
        monkeypatch.setattr(accuracy._Runner, "warm_up", warm_up)
        out = tmp_path / f"acc{allowed}"
        assert cli.main(["accuracy", "--size", "8", "--precision", "f32", "--no-plot", "-o", str(out), *QUICK,
                         "--check-interval", "4,16"]) == 130
        err = capsys.readouterr().err
        if kept is None:
            assert "before the reference was done: nothing to keep" in err and not out.exists()
            continue
        assert f"the {kept} settings done" in err and "accuracy.json" in err
        table = list(csv.DictReader((out / "accuracy.csv").open()))
        assert [r["role"] for r in table if r["case"] == "relax"][:2] == ["reference", "reference check"]
        assert len({r["role"] + r["check_interval"] + r["precision"] for r in table}) == kept
        assert json.loads((out / "accuracy.json").read_text())["complete"] is False
    th.init(arch="cpu", precision="f32")


def test_sigterm_stops_a_study_as_ctrl_c_does_with_its_own_status(tmp_path, capsys, monkeypatch):
    from taichi_heaplets import accuracy
    real = accuracy._Runner.warm_up
    calls = []

    def warm_up(self, setting):
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)       # the handler raises where the study is
        calls.append(setting)
        return real(self, setting)
    monkeypatch.setattr(accuracy._Runner, "warm_up", warm_up)
    out = tmp_path / "acc"
    before = signal.getsignal(signal.SIGTERM)
    assert cli.main(["accuracy", "--size", "8", "--precision", "f32", "--no-plot", "-o", str(out), *QUICK,
                     "--check-interval", "4,16"]) == 143
    assert "the 2 settings done" in capsys.readouterr().err
    assert json.loads((out / "accuracy.json").read_text())["complete"] is False
    assert signal.getsignal(signal.SIGTERM) == before             # the command's handler is gone again
    th.init(arch="cpu", precision="f32")


def test_a_study_interrupted_while_it_draws_keeps_its_own_files_and_no_older_ones(tmp_path, capsys, monkeypatch):
    """A folder with an earlier study is said to be replaced; the new files replace the old
    ones (an interrupt while accuracy.png is drawn leaves the new table and accuracy.json,
    and no figure of the earlier study); the temporary files a kill left are removed."""
    from taichi_heaplets.accuracy_report import Report
    out = tmp_path / "acc"
    out.mkdir()
    (out / "accuracy.png").write_bytes(b"an older figure")
    (out / "accuracy.json").write_text('{"complete": true, "date": "2026-01-02T03:04:05"}')
    (out / ".accuracy.tmp999999999.png").write_bytes(b"")       # left by a kill
    (out / "mine").mkdir()
    for name in (".bashrc.tmp", "mine/.notes.tmp.txt"):        # the user's own: kept
        (out / name).write_text("x")
    monkeypatch.setattr(Report, "plot", lambda self, path, dpi=110: (_ for _ in ()).throw(KeyboardInterrupt))
    assert cli.main(["accuracy", "--size", "8", "--precision", "f32", "-o", str(out), *QUICK]) == 130
    err = capsys.readouterr().err
    assert f"{out} holds a complete study of 2026-01-02T03:04:05: this study replaces its files" in err
    assert (f"heaplets: accuracy interrupted while its files were written: {out} holds accuracy.csv, accuracy.json "
            "(accuracy.png is not drawn)") in err
    assert sorted(p.name for p in out.iterdir()) == [".bashrc.tmp", "accuracy.csv", "accuracy.json", "mine"]
    assert (out / "mine" / ".notes.tmp.txt").exists()
    assert json.loads((out / "accuracy.json").read_text())["complete"] is True
    th.init(arch="cpu", precision="f32")


def test_set_without_a_scene_overrides_the_default_problem(tmp_path, capsys):
    """--set with no SCENE changes the default problem: setting its own A gives the default
    study's errors to the last digit, another A names itself."""
    def study(out, *extra):
        assert cli.main(["accuracy", "--size", "8", "--precision", "f32", "--no-plot", "-o", str(out), *QUICK,
                         *extra]) == 0
        rows = list(csv.DictReader((out / "accuracy.csv").open()))
        keep = ("case", "scheme", "role", "dt_safety", "iterations", "L1", "Linf", "V_rel", "V")
        return [{k: v for k, v in r.items() if k in keep} for r in rows], capsys.readouterr().out
    plain, _ = study(tmp_path / "a")
    same, _ = study(tmp_path / "b", "--set", "model.tapping_intensity=12")
    assert same == plain and any(r["L1"] not in ("", "0", "0.0") for r in plain)
    _, stdout = study(tmp_path / "c", "--set", "model.tapping_intensity=6", "--seed", "3")
    assert "8x8_A6_seed3, 8 x 8, A = 6, seed 3" in stdout
    from taichi_heaplets.commands.accuracy import _default_scene_name      # another rule: another name
    from taichi_heaplets.scene import loads_scene
    scene = loads_scene("[lattice]\nsize = 8\n[model]\ntapping_intensity = 12.0\n[run]\nseed = 1\ntaps = 1\n")
    window = _default_scene_name(scene, {"model.peak_rule": "window", "lattice.size": 8})
    assert window.startswith("8x8_A12_seed1_") and window != _default_scene_name(scene, {"model.peak_rule": "ascent"})
    assert _default_scene_name(scene, {"lattice.size": 8, "run.seed": 1}) == "8x8_A12_seed1"
    th.init(arch="cpu", precision="f32")


def test_accuracy_command_on_a_scene(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text(textwrap.dedent("""
        name = "small"
        [lattice]
        size = 32
        [model]
        tapping_intensity = 6.0
        [solver]
        dt_safety = 0.75
        [backend]
        arch = "cpu"
        [run]
        seed = 2
        taps = 10
    """))
    out = tmp_path / "acc"
    assert cli.main(["accuracy", str(scene), "--set", "lattice.size=8", "--no-plot", "-o", str(out),
                     "--precision", "f32", *QUICK]) == 0
    assert "small, 8 x 8, A = 6, seed 2" in capsys.readouterr().out
    table = list(csv.DictReader((out / "accuracy.csv").open()))
    assert {r["role"] for r in table} >= {"default", "scene", "reference"}
    assert {float(r["dt_safety"]) for r in table if r["role"] == "scene"} == {0.75}
    assert not (out / "accuracy.png").exists()
    th.init(arch="cpu", precision="f32")


def test_demo_short_form(tmp_path):
    spec = importlib.util.spec_from_file_location("demo_accuracy", DEMO)
    demo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(demo)
    assert demo.main(["--quick", "--out", str(tmp_path)]) == 0
    th.init(arch="cpu", precision="f32")
    for name in ("accuracy.png", "accuracy_ensemble.png", "data/accuracy.csv", "data/accuracy.txt",
                 "data/accuracy_ensemble.json"):
        assert (tmp_path / name).stat().st_size > 0, name
