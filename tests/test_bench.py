"""The benchmark command on tiny sizes: it runs, writes its JSON and its ratios add up."""
import json
import os

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import bench
from taichi_heaplets.kernels import prepared as launches


def test_bench_writes_figures_and_ratios(tmp_path):
    out = tmp_path / "bench.json"
    lines = []
    r = bench.run_bench([16], arch="cpu", reference_max=16, batch=True, scheme_rounds=1, out=out, echo=lines.append)
    assert json.loads(out.read_text())["machine"]["arch"] in ("x64", "arm64", os.environ.get("TI_ARCH"))
    saved = json.loads(out.read_text())
    assert saved["complete"] is True and saved["versions"] == th.backend.versions()
    assert saved["options"]["sizes"] == [16] and saved["options"]["reference_max"] == 16 and saved["date"][:2] == "20"
    assert any(line.startswith("machine:") for line in lines)
    for row in r["avalanche"]:
        assert row["site_updates_per_s"] > 0 and row["effective_GB_per_s"] > 0
        assert row["ratio_vs_numpy"] == pytest.approx(row["site_updates_per_s"] / row["numpy_site_updates_per_s"])
    for row in r["tap"]:
        assert row["grains_per_s"] > 0 and row["iterations_per_tap"] > 0 and row["numpy_tap_seconds"] > 0
    assert r["batch"]["identical"] is True
    assert 0 <= r["launches"]["launch_share_fused"] < 1
    prepared = r["prepared"]                # launches at N = 8, prepared and Taichi's own
    assert prepared["used"] is launches.available(th.backend.current())
    for part in ("tap", "relaxation", "measures"):
        times = prepared[part]
        assert times["prepared_seconds"] > 0 and times["taichi_seconds"] > 0
        assert times["speedup"] == pytest.approx(times["taichi_seconds"] / times["prepared_seconds"])
    assert launches.ENABLED is True         # put back after the comparison
    assert any(line.startswith("launches at N = 8, prepared") for line in lines)
    for row in r["schemes"]:                # whole taps by scheme, side by side
        assert row["schemes"] == ["explicit", "rkl2", "rkl1"]
        assert all(row["tap_seconds"][s] > 0 and row["passes_per_tap"][s] > 0 for s in row["schemes"])
        assert row["speedup_vs_explicit"]["explicit"] == 1.0
        for s in row["schemes"]:            # the tap in two parts that add up, and the bound of the passes
            relax, rest = row["relax_seconds"][s], row["rest_seconds"][s]
            assert relax > 0 and rest > 0
            assert relax + rest == pytest.approx(row["tap_seconds"][s])
            assert row["seconds_per_pass"][s] == pytest.approx(relax / row["passes_per_tap"][s])
            assert row["pass_ratio_vs_explicit"][s] == pytest.approx(row["passes_per_tap"]["explicit"]
                                                                      / row["passes_per_tap"][s])
            assert row["relax_speedup_vs_explicit"][s] == pytest.approx(row["relax_seconds"]["explicit"] / relax)
    assert any(line.startswith("whole taps by relaxation scheme (A = 12, after 15 taps; best of 1 round of 3 taps)")
               for line in [x.strip() for x in lines])
    assert any(line.startswith("where those taps' time goes") for line in [x.strip() for x in lines])
    row = bench.bench_schemes(th, 16, ("rkl2", "explicit"), taps=1, rounds=1, A=16.8, after=2)
    assert (row["A"], row["after"], row["schemes"]) == (16.8, 2, ["rkl2", "explicit"])
    seconds = row["tap_seconds"]
    assert row["speedup_vs_rkl2"]["explicit"] == pytest.approx(seconds["rkl2"] / seconds["explicit"])
    with pytest.raises(ValueError, match="--schemes = 'implicit' is not allowed"):
        bench.run_bench([16], arch="cpu", schemes=("explicit", "implicit"), out=None, echo=lines.append)


def test_whole_runs_by_scheme_are_the_runs_themselves(tmp_path):
    """``--run-sizes``: each scheme's mean passes per tap are those of its own run from the
    paper's initial state (seed 1), and the ratios follow from the figures."""
    lines = []
    r = bench.run_bench([16], arch="cpu", tap_sizes=[], schemes=("explicit", "rkl1"), scheme_sizes=[],
                        run_sizes=[16, 32], run_case=(12.0, 4), scheme_rounds=1, numba=False, batch=False,
                        out=tmp_path / "bench.json", echo=lines.append)
    assert [row["N"] for row in r["runs"]] == [16, 32]
    for row in r["runs"]:
        assert (row["A"], row["taps"], row["schemes"]) == (12.0, 4, ["explicit", "rkl1"])
        for s in row["schemes"]:
            own = th.Simulation((row["N"],) * 2, th.ModelParams(tapping_intensity=12.0), th.SolverParams(scheme=s),
                                seed=1).run(4)
            assert row["passes_per_tap"][s] == np.mean(own["iterations"]) > 0
            assert row["seconds_per_tap"][s] > 0
        assert row["speedup_vs_explicit"]["rkl1"] == pytest.approx(row["seconds_per_tap"]["explicit"]
                                                                   / row["seconds_per_tap"]["rkl1"])
        assert row["pass_ratio_vs_explicit"]["rkl1"] == pytest.approx(row["passes_per_tap"]["explicit"]
                                                                      / row["passes_per_tap"]["rkl1"])
    assert "whole runs by relaxation scheme (A = 12, 4 taps from the initial state; best of 1 round)" in \
        [x.strip() for x in lines]
    assert json.loads((tmp_path / "bench.json").read_text())["runs"][1]["N"] == 32
    assert [row["rounds"] for row in r["runs"]] == [1, 1]


def test_whole_runs_take_their_own_rounds(tmp_path):
    """``--run-rounds`` sets the whole runs' rounds apart from the scheme comparison's."""
    lines = []
    r = bench.run_bench([16], arch="cpu", tap_sizes=[], schemes=("explicit", "rkl1"), scheme_sizes=[],
                        run_sizes=[16], run_case=(12.0, 2), scheme_rounds=3, run_rounds=2, numba=False,
                        batch=False, out=tmp_path / "bench.json", echo=lines.append)
    assert r["runs"][0]["rounds"] == 2
    assert "whole runs by relaxation scheme (A = 12, 2 taps from the initial state; best of 2 rounds)" in \
        [x.strip() for x in lines]


def test_numba_peer_computes_the_same_iteration(rng):
    """The peer must do the same work: one iteration of the numba loop equals the reference."""
    iterate = bench.numba_iteration()
    if iterate is None:
        pytest.skip("numba not installed")
    from taichi_heaplets import reference as ref
    n = rng.uniform(0, 5, (12, 10))
    beta, sc2, safety = 3.0, 1 / 3, 1.0
    want, _, s2 = ref.avalanche_iteration(n, beta, sc2, -1.0, safety)
    out = np.empty_like(n)
    c = ref.step_factor(s2, beta, safety, np.float64)
    got_s2 = iterate(n, out, beta, sc2, c)
    np.testing.assert_allclose(out, want, rtol=1e-12, atol=1e-12)
    assert got_s2 == pytest.approx(s2)


def test_the_scheme_bench_warms_the_kernels_of_the_plan_it_times(monkeypatch):
    """The kernels a round times are compiled before its clock starts: the warm-up lattice
    is small but launched in the timed lattice's layouts and lanes (a lattice of its own
    plan took 8 lanes, so one round at 16 lanes had timed their compilation)."""
    warmed, timed = [], []
    set_layout, from_state = th.Simulation.set_layout, th.Simulation.from_state

    def spy(self, layout, relax=None, lanes=None):
        set_layout(self, layout, relax, lanes)
        warmed.append((self.shape, self.plan.layout, self.plan.relax_layout, self.plan.lanes))

    def rebuilt(cls, state):
        sim = from_state(state)
        timed.append((sim.plan.layout, sim.plan.relax_layout, sim.plan.lanes))
        return sim

    monkeypatch.setattr(th.Simulation, "set_layout", spy)
    monkeypatch.setattr(th.Simulation, "from_state", classmethod(rebuilt))
    bench.bench_schemes(th, 48, ("explicit", "rkl1"), taps=1, rounds=1, after=1)
    assert len(warmed) == 2 and len(timed) == 2
    assert timed[0][2] == 16 and all(t == timed[0] for t in timed)
    for shape, *plan in warmed:
        assert tuple(plan) == timed[0] and shape[1] * shape[2] < 48 * 48


def test_an_interrupted_bench_marks_its_file_incomplete_and_says_so(tmp_path, monkeypatch, capsys):
    """What is measured goes to the file as it comes in; an interrupted bench leaves it
    marked "complete": false (an earlier, complete file is not left looking whole) and
    says what it kept."""
    from taichi_heaplets import cli
    out = tmp_path / "bench.json"
    out.write_text(json.dumps({"complete": True, "tap": ["earlier"]}))

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(bench, "bench_tap", interrupted)
    assert cli.main(["bench", "--sizes", "16", "--arch", "cpu", "--no-numba", "-o", str(out)]) == 130
    assert capsys.readouterr().err.endswith(f"heaplets: bench interrupted: what it measured so far is in {out} "
                                            '(with "complete": false)\n')
    data = json.loads(out.read_text())
    assert data["complete"] is False and data["tap"] == [] and len(data["avalanche"]) == 1
    monkeypatch.setattr(bench, "copy_bandwidth", interrupted)      # before any part is measured
    out.write_text(json.dumps({"complete": True, "tap": ["earlier"]}))
    assert cli.main(["bench", "--sizes", "16", "--arch", "cpu", "--no-numba", "-o", str(out)]) == 130
    assert json.loads(out.read_text())["complete"] is False


@pytest.mark.parametrize("command", ["bench", "accuracy"])
def test_an_output_that_cannot_be_written_is_refused_before_any_work(tmp_path, capsys, command):
    from taichi_heaplets import cli
    (tmp_path / "afile").write_text("")
    (tmp_path / "adir").mkdir()
    cases = [(tmp_path / "afile" / "x", f"{tmp_path / 'afile'} is a file, not a folder")]
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    cases.append((tmp_path / "dangling", f"a link to {tmp_path / 'nowhere'}, which does not exist"))
    cases += ([(tmp_path / "adir", "that is a folder; give the name of a file"), ("", "give a file name"),
               (f"{tmp_path}/new/", "give a file name")]
              if command == "bench" else [(tmp_path / "afile", f"{tmp_path / 'afile'} is a file, not a folder")])
    for path, said in cases:
        assert cli.main([command, "--size" + ("s" if command == "bench" else ""), "16", "-o", str(path)]) == 2
        err = capsys.readouterr().err
        shown = repr(path) if isinstance(path, str) else path       # a file name refused as such is quoted
        assert err.startswith(f"heaplets: error: --output {shown}") and said in err, err


def test_quickest_keeps_the_least_time_within_its_budget(monkeypatch):
    clock = iter([0.0, 3.0, 10.0, 11.0, 20.0, 20.5])
    monkeypatch.setattr(bench.time, "perf_counter", lambda: next(clock))
    calls = []
    assert bench.quickest(lambda: calls.append(1), rounds=3, budget=10.0) == 0.5
    assert len(calls) == 3
    clock = iter([0.0, 12.0])                   # one call past the budget: timed once
    calls.clear()
    assert bench.quickest(lambda: calls.append(1), rounds=3, budget=10.0) == 12.0 and len(calls) == 1
