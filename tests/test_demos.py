"""Every script in demos/ runs headless in a short form and writes what it says."""
from __future__ import annotations

import csv
import importlib.util
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

DEMOS = Path(__file__).parent.parent / "demos"
FIGURE_DEMOS = ("fig1", "fig2", "fig3", "fig4", "peak_rules", "finite_size")


def load(name: str):
    path = DEMOS / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"demo_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module         # where dataclasses look up a module's names
    spec.loader.exec_module(module)
    return module


def rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def finite(rs, *cols) -> bool:
    return all(math.isfinite(float(r[c])) for r in rs for c in cols)


def png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    """One output folder for the quick demos, so the later ones reuse the quick ensemble."""
    return tmp_path_factory.mktemp("demos")


def quick(name: str, out: Path, *extra: str) -> int:
    return load(name).main(["--quick", "--threads", "1", "--out", str(out), *extra])


def test_the_figure_demos_exist():
    assert set(FIGURE_DEMOS) <= {p.stem for p in DEMOS.glob("*.py")}


def test_coarsening_without_a_display_says_to_add_headless(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    with pytest.raises(SystemExit) as e:
        load("coarsening").main(["--size", "16", "--taps", "1"])
    assert e.value.code == 2 and "add --headless" in capsys.readouterr().err


def test_coarsening_runs_headless(tmp_path, capsys):
    movie = tmp_path / "demo.gif"
    assert load("coarsening").main(["--arch", "cpu", "--headless", "--size", "16", "--taps", "3",
                                    "-o", str(movie)]) == 0
    assert movie.stat().st_size > 0 and "(4 frames)" in capsys.readouterr().out


def test_fig4_quick(out):
    assert quick("fig4", out) == 0
    assert png(out / "fig4.png")
    rs = rows(out / "data" / "fig4_z.csv")
    assert [float(r["A"]) for r in rs] == [5.0, 8.0, 12.0]
    assert all(0.0 <= float(r["pattern_fraction"]) <= 1.0 for r in rs)
    # the quick ensemble is large and long enough for every intensity's V(k) to take off and fit
    assert [r["status"] for r in rs] == ["ok"] * 3 and finite(rs, "z", "z_err")
    assert finite(rs, "V_end") and all(int(r["runs"]) == 2 for r in rs)
    # the ensemble's sweep folder holds one curve per replica and tap, all finite and positive
    runs, _, _ = load("common").read_sweep(out / "data" / "ensemble_80")
    V = np.stack([r["V"] for r in runs.values()], axis=1)
    nbar = np.array([r["nbar"] for r in runs.values()])
    common = load("common")
    assert V.shape == (common.QUICK_TAPS, 6) and np.isfinite(V).all() and (V > 0).all()
    assert np.allclose(nbar, nbar[0], rtol=0.2)


def test_fig4_reuses_a_saved_ensemble(out, capsys):
    assert quick("fig4", out) == 0
    assert "loaded" in capsys.readouterr().err


def test_fig3_quick(out):
    assert quick("fig3", out) == 0
    assert png(out / "fig3.png")
    rs = rows(out / "data" / "fig3_curves.csv")
    assert set(rs[0]) == {"A", "N", "k", "V_mean", "V_p16", "V_p84"}
    assert finite(rs, "V_mean", "V_p16", "V_p84")
    assert all(float(r["V_p16"]) <= float(r["V_p84"]) for r in rs)
    assert {int(r["N"]) for r in rs} == {48, 72}
    shift = rows(out / "data" / "fig3_shift.csv")
    assert math.isfinite(float(shift[-1]["shift_vs_small"]))


def test_fig1_quick(out):
    assert quick("fig1", out) == 0
    assert png(out / "fig1.png") and png(out / "fig1_readings.png")
    rs = rows(out / "data" / "fig1_metrics.csv")
    assert {(r["scene"], r["reading"]) for r in rs} == {
        (s, r) for s in ("fig1_ridges_A6", "fig1_heaplets_A16.8") for r in ("figures", "printed")}
    assert finite(rs, "V", "l")
    with np.load(out / "data" / "fig1_fields.npz") as z:
        # both intensities start from the same initial state
        assert np.array_equal(z["fig1_ridges_A6_figures_k0"], z["fig1_heaplets_A16.8_figures_k0"])


@pytest.mark.ffmpeg
def test_fig1_quick_writes_its_movies(out):
    if not (out / "data" / "fig1_metrics.csv").is_file():
        assert quick("fig1", out) == 0
    for name in ("fig1_ridges_A6", "fig1_heaplets_A16.8"):
        assert (out / "movies" / f"{name}.mp4").stat().st_size > 0


def test_fig2_quick(out):
    assert quick("fig2", out) == 0
    assert png(out / "fig2.png")
    rs = rows(out / "data" / "fig2_metrics.csv")
    mass = np.array([float(r["mass_left"]) + float(r["mass_right"]) for r in rs])
    assert np.allclose(mass, mass[0], rtol=1e-4)      # the layer keeps its grains


@pytest.mark.ffmpeg
def test_fig2_quick_writes_its_movie(out):
    if not (out / "data" / "fig2_metrics.csv").is_file():
        assert quick("fig2", out) == 0
    assert (out / "movies" / "fig2_merge_A16.mp4").stat().st_size > 0


def test_peak_rules_quick(out):
    assert quick("peak_rules", out) == 0
    assert png(out / "peak_rules.png")
    rs = rows(out / "data" / "peak_rules.csv")
    assert {(r["peak_rule"], float(r["A"])) for r in rs} == {
        (p, a) for p in ("nearest", "window", "ascent") for a in (5.0, 8.0)}
    assert finite(rs, "V_end")
    assert all(r["status"] == "ok" for r in rs if r["peak_rule"] == "nearest")


def test_finite_size_quick(out):
    assert quick("finite_size", out) == 0
    assert png(out / "finite_size.png")
    rs = rows(out / "data" / "finite_size_Ac.csv")
    assert [int(r["N"]) for r in rs] == [20, 32]
    assert finite(rs, "predicted", "A_c") and all(int(r["seeds"]) == 2 for r in rs)
    runs = rows(out / "data" / "finite_size_runs.csv")
    assert {r["pattern"] for r in runs} <= {"0", "1"}
    curves = rows(out / "data" / "finite_size_curves.csv")
    assert finite(curves, "V_mean", "l_mean")


def test_finite_size_adds_seeds_to_a_saved_run(tmp_path):
    assert quick("finite_size", tmp_path, "--seeds", "1") == 0
    # a fresh folder holds no shared ensemble: finite_size runs it, and its V(k) curve is drawn
    assert saved_taps(tmp_path / "data" / "ensemble_80") == load("common").QUICK_TAPS
    assert {int(r["N"]) for r in rows(tmp_path / "data" / "finite_size_curves.csv")} == {48, 72}
    saved = tmp_path / "data" / "finite_size_20" / "runs"
    before = {p.name: p.stat().st_mtime_ns for p in saved.glob("*.json")}
    assert quick("finite_size", tmp_path, "--seeds", "2") == 0
    after = {p.name: p.stat().st_mtime_ns for p in saved.glob("*.json")}
    assert {name: after[name] for name in before} == before      # kept, not rerun
    assert {json.loads((saved / name).read_text())["seed"] for name in set(after) - set(before)} == {2}
    runs = rows(tmp_path / "data" / "finite_size_runs.csv")
    assert {(r["N"], r["seed"]) for r in runs} == {(n, s) for n in ("20", "32") for s in ("1", "2")}
    ac = rows(tmp_path / "data" / "finite_size_Ac.csv")
    # the merged runs give what one batch of both seeds gives
    one = tmp_path / "one"
    assert quick("finite_size", one, "--seeds", "2") == 0
    key = lambda r: (int(r["N"]), float(r["A"]), int(r["seed"]))  # noqa: E731
    assert rows(one / "data" / "finite_size_Ac.csv") == ac
    assert sorted(rows(one / "data" / "finite_size_runs.csv"), key=key) == sorted(runs, key=key)


def saved_taps(folder: Path) -> int:
    """The taps of the runs saved in an ensemble's sweep folder (0 when it holds none)."""
    if not (folder / "results.csv").is_file():
        return 0
    runs, _, _ = load("common").read_sweep(folder)
    return min((len(r["k"]) for r in runs.values()), default=0)


def test_performance_quick(tmp_path):
    import json
    spec = importlib.util.spec_from_file_location("demo_performance", DEMOS / "performance.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main(["--quick", "--arch", "cpu", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "data" / "performance.json").read_text())
    assert [r["N"] for r in data["per_N"]] == [16, 32]
    assert all(r["seconds_per_tap"] > 0 and r["iterations_per_tap"] > 0 for r in data["per_N"])
    assert len(data["run"]["k"]) == 10
    assert (tmp_path / "perf_tap_vs_N.png").stat().st_size > 1000
    assert (tmp_path / "perf_iterations_vs_k.png").stat().st_size > 1000


def context(tmp_path: Path, *extra: str):
    common = load("common")
    return common, common.Context(common.parser("x").parse_args(["--threads", "1", "--out", str(tmp_path), *extra]))


def test_an_ensemble_run_in_parts_is_the_ensemble_run_in_one_batch(tmp_path, capsys):
    """The full Fig. 4 ensemble is the saved one plus the seeds it adds: a sweep folder
    that holds some of an ensemble's runs runs only the others, as a batch of their own;
    that must be what one batch of all of them gives. An ensemble of another length is
    run anew, never made of saved runs."""
    common, ctx = context(tmp_path)
    runs = ((5.0, 1), (8.0, 1), (12.0, 2), (8.0, 3))
    one = common.ensemble(ctx, common.Ensemble("one", 12, 6, runs))
    common.ensemble(ctx, common.Ensemble("parts", 12, 6, runs[:2]))
    capsys.readouterr()
    merged = common.ensemble(ctx, common.Ensemble("parts", 12, 6, runs))
    assert "parts: 2 runs computed, 2 were saved" in capsys.readouterr().err
    for key in (*common.PER_TAP, "k", "A", "seed", "nbar"):
        np.testing.assert_array_equal(merged[key], one[key], err_msg=key)
    short = common.ensemble(ctx, common.Ensemble("parts", 12, 4, runs[2:]))
    assert "parts: 2 runs computed, 0 were saved" in capsys.readouterr().err
    first = common.first_taps(one, 4)
    for key in common.PER_TAP:        # (8, 3) and (12, 2): the last two runs of one, in order of (A, seed)
        np.testing.assert_array_equal(short[key], first[key][:, 2:], err_msg=key)


def test_ensembles_saved_in_the_earlier_format_are_read(tmp_path):
    """Ensemble files of the demos' earlier format (one .npz per batch, with its settings
    in meta; added seeds in a second file) that hold every run are read instead of
    running it; other settings or fewer taps are not, and --fresh runs it."""
    common, ctx = context(tmp_path)
    rng = np.random.default_rng(3)
    old = {key: rng.uniform(1.0, 2.0, (6, 2)) for key in common.PER_TAP}
    for name, r in (("same_A_8_12.npz", 0), ("same_A_8_12_seeds2-2.npz", 1)):
        meta = {"N": 12, "A": [8.0], "seeds": [201 + r], "taps": 6, "model": {}, "solver": {}}
        np.savez(tmp_path / "data" / name, meta=np.array(json.dumps(meta, sort_keys=True)), state_k=np.array(6),
                 nbar=np.array([2.5 + r]), k=np.arange(1, 7), **{key: v[:, [r]] for key, v in old.items()})
    ens = common.Ensemble("same_A_8_12", 12, 4, ((8.0, 201), (8.0, 202)))
    data = common.ensemble(ctx, ens)
    for key in common.PER_TAP:
        np.testing.assert_array_equal(data[key], old[key][:4], err_msg=key)
    assert data["seed"].tolist() == [201, 202] and data["nbar"].tolist() == [2.5, 3.5]
    assert data["k"].tolist() == [1, 2, 3, 4] and not (tmp_path / "data" / "same_A_8_12").exists()
    assert common.earlier_files(tmp_path / "data", replace(ens, taps=8)) is None
    assert common.earlier_files(tmp_path / "data", replace(ens, model={"peak_rule": "window"})) is None
    assert common.earlier_files(tmp_path / "data", replace(ens, runs=((8.0, 201), (8.0, 203)))) is None
    common, ctx = context(tmp_path, "--fresh")
    ran = common.ensemble(ctx, ens)
    assert (tmp_path / "data" / "same_A_8_12" / "results.csv").is_file() and (ran["V"] != data["V"]).all()


def test_the_full_ensemble_is_the_saved_one_and_what_full_adds():
    from taichi_heaplets.sweep import loads_sweep
    common = load("common")
    full = common.shared_ensemble(False, common.SHARED_PARTS)
    every = list(full.runs)
    parts = {p: common.shared_ensemble(False, (p,)) for p in common.SHARED_PARTS}
    assert parts["base"] == common.shared_ensemble(False)
    union = [r for d in parts.values() for r in d.runs]
    assert sorted(union) == sorted(every) and len(set(every)) == len(every)
    A = sorted(set(a for a, _ in every))
    assert all(every.count((a, s)) == 1 for a in A for s in range(1, 11)) and len(every) == 10 * len(A)
    assert A[0] == 2.0 and A[-1] == 20.0 and max(np.diff(A)) <= 1.0
    # one sweep folder: the saved ensemble's runs are runs of the full one, which runs only the rest
    ids = {p: {r.id for r in loads_sweep(e.sweep_text()).runs} for p, e in parts.items()}
    assert ids["base"] | ids["extra"] | ids["fill"] == {r.id for r in loads_sweep(full.sweep_text()).runs}
    assert len(ids["base"]) + len(ids["extra"]) + len(ids["fill"]) == len(every)
    assert {e.name for e in parts.values()} == {full.name}


def test_finite_size_runs_the_shared_ensemble_when_it_is_not_saved(tmp_path, monkeypatch):
    """The thresholds on the shared ensemble's lattice (80 x 80; here 12 x 12, two A) and
    its V(k) curve: into an empty folder, finite_size runs the ensemble and saves it
    (the thresholds' taps, then on to its full length for the curves) instead of
    leaving that lattice out."""
    fs = load("finite_size")
    small = fs.common.Ensemble("ensemble_80", 12, 12, ((8.0, 1), (16.8, 1)))
    monkeypatch.setattr(fs.common, "shared_ensemble", lambda quick, parts=("base",): small)
    assert fs.main(["--sizes", "12", "--taps", "10", "--seeds", "1", "--curve-sizes", "--same-A", "8",
                    "--threads", "1", "--out", str(tmp_path)]) == 0
    assert saved_taps(tmp_path / "data" / "ensemble_80") == 12
    ac = rows(tmp_path / "data" / "finite_size_Ac.csv")
    assert [(int(r["N"]), int(r["taps"])) for r in ac] == [(12, 10)]
    runs = rows(tmp_path / "data" / "finite_size_runs.csv")
    assert [(float(r["A"]), int(r["seed"])) for r in runs] == [(16.8, 1)]     # the ensemble's A >= 16
    assert {int(r["N"]) for r in rows(tmp_path / "data" / "finite_size_curves.csv")} == {12}


def finished_sweep(tmp_path, text: str, *extra: str) -> Path:
    """The folder of a serial ``heaplets sweep`` of the sweep file ``text``."""
    from taichi_heaplets import cli
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(text)
    folder = tmp_path / "sweep"
    assert cli.main(["sweep", str(sweep), "-o", str(folder), "--serial", "-q", *extra]) == 0
    return folder


def test_fig4_from_a_sweep_folder(tmp_path):
    """fig4.py --from-sweep: z(A) of a finished `heaplets sweep` (here 2 A x 2 runs of 30
    taps on 16 x 16 under rkl2), written as fig4_z_<taps>.csv with a taps column, and the
    figure naming the relaxation the runs used."""
    folder = finished_sweep(tmp_path, 'name = "fig4"\n[base]\nlattice.size = 16\nrun.taps = 30\nrun.seed = 1\n'
                            '[axes]\nA = [4.0, 9.0]\nruns = 2\n', "--set", 'solver.scheme="rkl2"')
    out = tmp_path / "fig"
    assert load("fig4").main(["--from-sweep", str(folder), "--out", str(out)]) == 0
    rs = rows(out / "data" / "fig4_z_30.csv")
    assert [float(r["A"]) for r in rs] == [4.0, 9.0]
    assert all(r["taps"] == "30" and r["runs"] == "2" for r in rs)
    assert all(0.0 <= float(r["pattern_fraction"]) <= 1.0 for r in rs)
    for point, row in zip(rows(folder / "summary.csv"), rs):      # z as the sweep fitted it
        if point["z"]:
            assert float(row["z"]) == pytest.approx(float(point["z"]), rel=1e-5)
        else:
            assert math.isnan(float(row["z"]))
    assert png(out / "fig4_30.png")


def test_fig3_from_a_sweep_folder(tmp_path):
    """fig3.py --from-sweep: mean curves per (N, A) of a finished sweep, the larger lattice
    last, and the saturation shift between the two lattices at its A."""
    folder = finished_sweep(tmp_path, 'name = "fig3"\n[base]\nrun.taps = 30\nrun.seed = 1\n[[grid]]\n'
                            'A = [6.0, 9.0]\nsize = 16\nruns = 2\n[[grid]]\nA = 9.0\nsize = 24\nruns = 2\n')
    out = tmp_path / "fig"
    assert load("fig3").main(["--from-sweep", str(folder), "--out", str(out), "--late", "5"]) == 0
    shift = rows(out / "data" / "fig3_shift_30.csv")
    assert [(float(r["A"]), int(r["N"]), int(r["runs"])) for r in shift] == [(6.0, 16, 2), (9.0, 16, 2), (9.0, 24, 2)]
    curves = rows(out / "data" / "fig3_curves_30.csv")
    small = [float(r["V_mean"]) for r in curves if r["N"] == "16" and r["A"] == "9"]
    big = [float(r["V_mean"]) for r in curves if r["N"] == "24"]
    assert len(small) == len(big) == 30
    expected = math.log10(np.mean(big[-5:]) / np.mean(small[-5:]))
    assert float(shift[-1]["shift_vs_small"]) == pytest.approx(expected, rel=1e-4)
    assert float(shift[-1]["expected_2dlog10L"]) == pytest.approx(2 * math.log10(24 / 16), rel=1e-4)
    assert png(out / "fig3_30.png")


def test_late_exponent_from_a_sweep_folder(tmp_path):
    """late_exponent.py --from-sweep: the local exponent d ln V / d ln k of the mean curve
    and its range over the runs, per log-bin, from a finished sweep."""
    folder = finished_sweep(tmp_path, 'name = "late"\n[base]\nlattice.size = 24\nmodel.tapping_intensity = 9.0\n'
                            'run.taps = 60\nrun.seed = 1\n[axes]\nruns = 2\n')
    out = tmp_path / "fig"
    assert load("late_exponent").main(["--from-sweep", str(folder), "--out", str(out)]) == 0
    rs = rows(out / "data" / "late_exponent.csv")
    k = [float(r["k"]) for r in rs]
    assert len(rs) >= 3 and k == sorted(k) and 1 <= k[0] and k[-1] <= 60
    assert finite(rs, "z_local", "z_local_min", "z_local_max", "V_mean")
    assert all(float(r["z_local_min"]) <= float(r["z_local_max"]) for r in rs)
    assert png(out / "late_exponent.png")


def test_threshold_bisects_each_seed_and_keeps_the_grid_rows(tmp_path):
    assert quick("finite_size", tmp_path, "--seeds", "1") == 0
    grid_rows = rows(tmp_path / "data" / "finite_size_Ac.csv")
    assert {r["method"] for r in grid_rows} == {"grid"}
    assert quick("threshold", tmp_path, "--seeds", "2") == 0
    assert png(tmp_path / "threshold.png")
    table = rows(tmp_path / "data" / "finite_size_Ac.csv")
    assert [r for r in table if r["method"] == "grid"] == grid_rows           # kept as they were
    bis = [r for r in table if r["method"] == "bisection"]
    assert [(int(r["N"]), int(r["taps"]), int(r["seeds"])) for r in bis] == [(20, 24, 2), (24, 24, 2)]
    for N in (20, 24):
        path = tmp_path / "data" / "threshold" / f"ac_{N}_24.json"
        study = json.loads(path.read_text())
        lo, hi = study["bracket"]
        for s, (a, b) in enumerate(zip(lo, hi), start=1):
            ran = {r["A"]: r["formed"] for r in study["runs"] if r["seed"] == s}
            assert a < b and ran[a] is True and ran[b] is False      # a pattern at the low end, none at the high
            assert abs((b - a) - (hi[0] - lo[0])) < 0.05            # every bracket halved as often
        assert study["A_c"] == pytest.approx(np.mean([0.5 * (a + b) for a, b in zip(lo, hi)]))
        assert study["A_c_err"] >= (hi[0] - lo[0]) / math.sqrt(12) * 0.99
    runs = {p.name: len(json.loads(p.read_text())["runs"]) for p in (tmp_path / "data" / "threshold").glob("*.json")}
    assert quick("threshold", tmp_path, "--seeds", "2") == 0                 # every run read back, none run
    assert {p.name: len(json.loads(p.read_text())["runs"])
            for p in (tmp_path / "data" / "threshold").glob("*.json")} == runs
    assert rows(tmp_path / "data" / "finite_size_Ac.csv") == table
    assert quick("finite_size", tmp_path, "--seeds", "1") == 0                # the grid again keeps the bisection rows
    assert [r for r in rows(tmp_path / "data" / "finite_size_Ac.csv") if r["method"] == "bisection"] == bis


def test_threshold_power_law_fit_recovers_an_exponent():
    fit = load("threshold").power_law([40, 160, 640, 2560], [2.0 * n ** 0.5 for n in (40, 160, 640, 2560)],
                                      [0.01] * 4)
    assert fit[0] == pytest.approx(0.5) and 0 < fit[1] < 1e-3 and fit[2] == pytest.approx(2.0)


def test_threshold_midpoints_resolve_fine_brackets_and_keep_coarse_ones():
    threshold = load("threshold")
    decimals = threshold.decimals
    assert [decimals(w) for w in (7.45, 1.0, 0.22, 0.11, 0.1)] == [2] * 5     # as the saved runs were named
    assert decimals(0.055) == 3 and decimals(0.0069) == 4
    lo, hi = 18.22, 18.22 + 0.0275                                             # five halvings of 0.88
    mid = threshold.midpoint(lo, hi)
    assert lo < mid < hi and abs(mid - 0.5 * (lo + hi)) <= 0.1 * (hi - lo)
