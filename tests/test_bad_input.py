"""Bad input is refused before any work with a ValueError that names what is wrong and
what is allowed, and a scene with bad input writes nothing; and the run guard: a NaN,
a negative height or a mass drift stops a run with an error naming the tap, and the
last good checkpoint stays."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

import taichi_heaplets as th

from helpers import heaplets, tiny_scene, write_scene
from taichi_heaplets.recorders import list_snapshots, read_checkpoint
from taichi_heaplets.runner import CHECKPOINT, SNAPSHOTS, STATUS_FILE, resume_run, start_run
from taichi_heaplets.scene import SceneError, load_scene, tomllib
from taichi_heaplets.simulation import MAX_MASS

SCENE = tiny_scene(size=8, taps=6, snapshots_every=1)


@pytest.fixture
def scene_file(tmp_path):
    return write_scene(tmp_path, SCENE)


# ---------------------------------------------------------------- parameters
@pytest.mark.parametrize("kwargs, message", [
    ({"hop_scale": -0.1}, "hop_scale (xi) = -0.1 is out of range; allowed: [0, inf)"),
    ({"screening": -1}, "screening (p) = -1 is out of range; allowed: [0, inf)"),
    ({"avalanche_rate": 0}, "avalanche_rate (eta) = 0 is out of range; allowed: (0, inf)"),
    ({"avalanche_rate": -1e-9}, "avalanche_rate (eta) = -1e-09 is out of range; allowed: (0, inf)"),
    ({"angle_of_repose": 0.0}, "angle_of_repose (theta_c) = 0.0 is out of range; allowed: [1e-12, 1.5707963267948966)"),
    ({"angle_of_repose": math.pi / 2},
     "angle_of_repose (theta_c) = 1.5707963267948966 is out of range; allowed: [1e-12, 1.5707963267948966)"),
    ({"angle_of_repose": -0.3}, "angle_of_repose (theta_c) = -0.3 is out of range; allowed: [1e-12, 1.5707963267948966)"),
    ({"angle_of_repose": float("nan")}, "angle_of_repose (theta_c) must be finite, got nan"),
    ({"hop_scale": float("inf")}, "hop_scale (xi) must be finite, got inf"),
    ({"tapping_intensity": -1}, "tapping_intensity (A) = -1 is out of range; allowed: [0, inf)"),
])
def test_model_parameters(kwargs, message):
    args = {"tapping_intensity": 1.0, **kwargs}
    with pytest.raises(ValueError) as e:
        th.ModelParams(**args)
    assert str(e.value) == message


@pytest.mark.parametrize("kwargs, message", [
    ({"slope_tolerance": 0}, "slope_tolerance = 0 is out of range; allowed: (0, 1e+12]"),
    ({"slope_tolerance": -1e-3}, "slope_tolerance = -0.001 is out of range; allowed: (0, 1e+12]"),
    ({"dt_safety": 0}, "dt_safety = 0 is out of range; allowed: (0, 3]"),
    ({"check_interval": 0}, "check_interval = 0 is out of range; allowed: integers in [1, 256]"),
    ({"max_iterations": 0}, "max_iterations = 0 is out of range; allowed: integers in [1, inf)"),
])
def test_solver_parameters(kwargs, message):
    with pytest.raises(ValueError) as e:
        th.SolverParams(**kwargs)
    assert str(e.value) == message


# ---------------------------------------------------------------- lattices and heights
@pytest.mark.parametrize("shape, message", [
    ((0, 8), "shape[0] (N) = 0 is out of range; allowed: integers in [1, 32768]"),
    ((8, -2), "shape[1] (M) = -2 is out of range; allowed: integers in [1, 32768]"),
    (0, "shape[0] (N) = 0 is out of range; allowed: integers in [1, 32768]"),
    ((8, 8, 8), "shape = (8, 8, 8) is not allowed; give (N, M) or N, with N, M >= 1"),
    ((8.5, 8), "shape[0] (N) must be an integer, got 8.5"),
    ("16", "shape = '16' is not allowed; give (N, M) or N, with N, M >= 1"),
])
def test_lattice_sizes(shape, message):
    with pytest.raises(ValueError) as e:
        th.Simulation(shape, th.ModelParams(tapping_intensity=1.0))
    assert str(e.value) == message


def bad(value, at=(2, 3), shape=(8, 8), dtype=np.float64):
    a = np.ones(shape, dtype)
    a[at] = value
    return a


@pytest.mark.parametrize("field, message", [
    (bad(np.nan), "heights: 1 non-finite value(s), first nan at (2, 3); heights must be finite and >= 0"),
    (bad(np.inf, (7, 0)), "heights: 1 non-finite value(s), first inf at (7, 0); heights must be finite and >= 0"),
    (bad(-np.inf), "heights: 1 non-finite value(s), first -inf at (2, 3); heights must be finite and >= 0"),
    (bad(-0.5, (0, 5)), "heights: 1 negative value(s), first -0.5 at (0, 5); heights must be >= 0"),
    (bad(-3, dtype=np.int32), "heights: 1 negative value(s), first -3 at (2, 3); heights must be >= 0"),
    (np.ones((8, 6)), "heights: shape (8, 6) does not match the lattice; expected (8, 8)"),
    (np.ones(64), "heights: shape (64,) does not match the lattice; expected (8, 8)"),
    (np.ones((8, 8), bool), "heights: dtype bool is not allowed; give float32, float64 or an integer array"),
    (np.ones((8, 8), np.float16), "heights: dtype float16 is not allowed; give float32, float64 or an integer array"),
    (np.ones((8, 8), complex), "heights: dtype complex128 is not allowed; give float32, float64 or an integer array"),
    (np.full((8, 8), "1"), "heights: dtype <U1 is not allowed; give float32, float64 or an integer array"),
    (np.full((8, 8), 2.0 ** 25), f"heights: total mass 2.147e+09 grains exceeds the allowed {MAX_MASS:.4g} "
                                 "per replica (the range of the exact fixed-point scatter)"),
])
def test_heights(field, message):
    with pytest.raises(ValueError) as e:
        th.Simulation((8, 8), th.ModelParams(tapping_intensity=1.0), initial=field)
    assert str(e.value) == message


def test_replaced_heights_are_checked_before_the_field_changes():
    sim = th.Simulation((8, 8), th.ModelParams(tapping_intensity=1.0), seed=3)
    before = sim.heights()
    with pytest.raises(ValueError, match="first nan at"):
        sim.set_heights(bad(np.nan))
    np.testing.assert_array_equal(sim.heights(), before)
    assert sim.k == 0


@pytest.mark.parametrize("value, message", [
    (np.nan, "mean_thickness = nan is out of range; allowed: [0, inf)"),
    (-3, "mean_thickness = -3.0 is out of range; allowed: [0, inf)"),
    ([1.0, float("inf")], "mean_thickness = inf is out of range; allowed: [0, inf)"),
    ([1.0, 2.0, 3.0], "mean_thickness: give one value or 2 (one per replica), got shape (3,)"),
    ("thick", "mean_thickness must be a real number or one per replica, got 'thick'"),
])
def test_a_mean_thickness_is_checked_before_the_field_changes(value, message):
    sim = th.Simulation((8, 8), th.ModelParams(tapping_intensity=1.0), replicas=2, seed=3)
    before, nbar = sim.heights(), sim.mean_thickness.copy()
    with pytest.raises(ValueError) as e:
        sim.set_heights(before + 1, mean_thickness=value)
    assert str(e.value) == message
    np.testing.assert_array_equal(sim.heights(), before)
    np.testing.assert_array_equal(sim.mean_thickness, nbar)
    sim.set_heights(before, mean_thickness=[0.0, 2.5])         # an empty layer's 0 is allowed
    assert sim.mean_thickness.tolist() == [0.0, 2.5]


def test_a_batch_needs_one_field_or_one_per_replica():
    with pytest.raises(ValueError) as e:
        th.Simulation((8, 8), th.ModelParams(tapping_intensity=1.0), replicas=2, initial=np.ones((3, 8, 8)))
    assert str(e.value) == "heights: shape (3, 8, 8) does not match the lattice; expected (2, 8, 8)"


def test_accuracy_problem_checks_its_initial_state():
    from taichi_heaplets.accuracy import Problem
    with pytest.raises(ValueError) as e:
        Problem("p", (8, 8), th.ModelParams(1.0), 0, bad(np.nan), taps=2)
    assert str(e.value) == "initial: 1 non-finite value(s), first nan at (2, 3); heights must be finite and >= 0"
    with pytest.raises(ValueError) as e:
        Problem("p", (8, 8), th.ModelParams(1.0), 0, np.ones((8, 8)), taps=0)
    assert str(e.value) == "taps = 0 is out of range; allowed: integers >= 1"


# ---------------------------------------------------------------- scenes and the command
@pytest.mark.parametrize("override, message", [
    ("model.hop_scale=-1", "[model] hop_scale (xi) = -1 is out of range; allowed: [0, inf)"),
    ("model.screening=-0.5", "[model] screening (p) = -0.5 is out of range; allowed: [0, inf)"),
    ("model.avalanche_rate=0", "[model] avalanche_rate (eta) = 0 is out of range; allowed: (0, inf)"),
    ("model.angle_of_repose=0", "[model] angle_of_repose (theta_c) = 0 is out of range; allowed: [1e-12, 1.5707963267948966)"),
    ("model.angle_of_repose=1.6", "[model] angle_of_repose (theta_c) = 1.6 is out of range; allowed: [1e-12, 1.5707963267948966)"),
    ("model.hop_scale=nan", "[model] hop_scale (xi) must be finite, got nan"),
    ("solver.slope_tolerance=0", "[solver] slope_tolerance = 0 is out of range; allowed: (0, 1e+12]"),
    ("solver.slope_tolerance=-1e-3", "[solver] slope_tolerance = -0.001 is out of range; allowed: (0, 1e+12]"),
    ("lattice.size=0", "[lattice] size = 0 is out of range; allowed: integers in [1, 32768]"),
    ("lattice.size=-4", "[lattice] size = -4 is out of range; allowed: integers in [1, 32768]"),
    ("lattice.size=[8,0]", "[lattice] size[1] = 0 is out of range; allowed: integers in [1, 32768]"),
])
def test_bad_scene_values_stop_the_command_before_it_writes(scene_file, tmp_path, capsys, override, message):
    out = tmp_path / "never"
    key, _, value = override.partition("=")
    assert heaplets("run", scene_file, "-o", out, "--set", override) == 2
    assert capsys.readouterr().err == f"heaplets: error: {scene_file}: override {key!r}: {message}\n"
    assert not out.exists()
    # the same through the library: SceneError is a ValueError
    with pytest.raises(ValueError) as e:
        load_scene(scene_file, {key: tomllib.loads(f"v = {value}")["v"]})
    assert isinstance(e.value, SceneError) and str(e.value) == f"{scene_file}: override {key!r}: {message}"


@pytest.mark.parametrize("name, array, message", [
    ("nan.npy", bad(np.nan), "heights: 1 non-finite value(s), first nan at (2, 3); heights must be finite and >= 0"),
    ("inf.npy", bad(np.inf), "heights: 1 non-finite value(s), first inf at (2, 3); heights must be finite and >= 0"),
    ("negative.npy", bad(-1.0), "heights: 1 negative value(s), first -1.0 at (2, 3); heights must be >= 0"),
    ("complex.npy", np.ones((8, 8), complex),
     "heights: dtype complex128 is not allowed; give float32, float64 or an integer array"),
    ("wide.npy", np.ones((8, 6)), "holds an array of shape (8, 6); the lattice needs (8 x 8)"),
])
def test_bad_initial_file_stops_the_command_before_it_writes(scene_file, tmp_path, capsys, name, array, message):
    np.save(tmp_path / name, array)
    scene_file.write_text(scene_file.read_text() + f'\n[initial]\nkind = "file"\npath = "{name}"\n')
    out = tmp_path / "never"
    assert heaplets("run", scene_file, "-o", out) == 2
    err = capsys.readouterr().err
    sep = ": " if message.startswith("heights") else " "
    assert err == f"heaplets: error: {scene_file}: [initial] path = {str(tmp_path / name)!r}{sep}{message}\n"
    assert not out.exists()


@pytest.mark.parametrize("name, content, message", [
    ("text.npy", b"1 2 3\n4 5 6\n", "is not a .npy array (it is not in NumPy's format, as numpy.save writes it)"),
    ("pickle.npy", __import__("pickle").dumps(np.ones((8, 8))),
     "is not a .npy array (it is not in NumPy's format, as numpy.save writes it)"),
    ("empty.npy", b"", "is not a .npy array"),
    ("zip.npy", None, "is not a .npy array (it is an archive of arrays in .npz format; name it .npz"),
    ("cut.npz", b"PK\x03\x04 not really", "is not a .npz archive of arrays"),
])
def test_an_initial_file_that_is_not_an_array_is_named(scene_file, tmp_path, capsys, name, content, message):
    if content is None:
        np.savez(tmp_path / "z.npz", heights=np.ones((8, 8)))
        content = (tmp_path / "z.npz").read_bytes()
    (tmp_path / name).write_bytes(content)
    scene_file.write_text(scene_file.read_text() + f'\n[initial]\nkind = "file"\npath = "{name}"\n')
    out = tmp_path / "never"
    assert heaplets("run", scene_file, "-o", out) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"heaplets: error: {scene_file}: [initial] path = {str(tmp_path / name)!r} {message}")
    assert err.count("\n") == 1 and not out.exists()


def test_an_archive_without_the_array_named_says_which_it_holds(scene_file, tmp_path, capsys):
    np.savez(tmp_path / "z.npz", a=np.ones((16, 16)), heights=np.ones((16, 16)))
    scene_file.write_text(scene_file.read_text() + '\n[initial]\nkind = "file"\npath = "z.npz"\nkey = "b"\n')
    assert heaplets("run", scene_file, "-o", tmp_path / "never") == 2
    err = capsys.readouterr().err
    assert "holds no array 'b' (initial.key); it holds 'a', 'heights'" in err and err.count("\n") == 1


@pytest.mark.parametrize("override, message", [
    ('model.tapping_intensity="12"', "[model] tapping_intensity = '12' is not allowed: it is a string; give a "
                                     "number (without quotes)"),
    ("record.snapshots.every='2'", "[record.snapshots] every must be an integer, got '2'"),
    ("model.tapping_intensity=abc", "[model] tapping_intensity = 'abc' is not allowed: it is a string; give a "
                                    "number"),       # typed without quotes: no advice to leave them out
])
def test_set_values_keep_their_toml_type(scene_file, tmp_path, capsys, override, message):
    out = tmp_path / "never"
    assert heaplets("run", scene_file, "-o", out, "--set", override) == 2
    key = override.partition("=")[0]
    assert capsys.readouterr().err == f"heaplets: error: {scene_file}: override {key!r}: {message}\n"
    assert not out.exists()


@pytest.mark.parametrize("command", ["run", "resume", "sweep"])
def test_a_malformed_set_value_is_an_error_naming_it(scene_file, tmp_path, capsys, command):
    out = tmp_path / "never"
    target = tmp_path if command == "resume" else scene_file
    assert heaplets(command, target, *(["-o", out] if command != "resume" else []),
                    "--set", "lattice.size=[8, 8") == 2
    assert capsys.readouterr().err == ("heaplets: error: --set 'lattice.size=[8, 8': the value '[8, 8' of "
                                       "lattice.size is not valid TOML (Unclosed array); give a number, true or "
                                       "false, a list such as [32, 48], or a string in double quotes "
                                       "(--set 'KEY=\"text\"')\n")
    assert not out.exists()


def test_accuracy_command_refuses_bad_input_before_it_writes(scene_file, tmp_path, capsys):
    out = tmp_path / "never"
    assert heaplets("accuracy", scene_file, "-o", out, "--set", "model.avalanche_rate=-1") == 2
    assert capsys.readouterr().err == (f"heaplets: error: {scene_file}: override 'model.avalanche_rate': [model] "
                                       "avalanche_rate (eta) = -1 is out of range; allowed: (0, inf)\n")
    assert heaplets("accuracy", "-o", out, "--set", "model.avalanche_rate=-1") == 2
    assert capsys.readouterr().err == ("heaplets: error: default scene: override 'model.avalanche_rate': [model] "
                                       "avalanche_rate (eta) = -1 is out of range; allowed: (0, inf)\n")
    assert heaplets("accuracy", "-o", out, "--size", "0") == 2
    assert capsys.readouterr().err == "heaplets: error: --size = 0 is out of range; allowed: integers >= 1\n"
    assert heaplets("accuracy", "-o", out, "--dt-safety", "0,5") == 2
    assert capsys.readouterr().err == ("heaplets: error: --dt-safety: dt_safety = 0.0 is out of range; "
                                       "allowed: (0, 3]\n")
    assert heaplets("accuracy", "-o", out, "--repeats", "0") == 2
    assert "--repeats = 0 is out of range" in capsys.readouterr().err
    assert not out.exists()


def test_an_output_path_through_a_file_is_named(scene_file, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    assert heaplets("run", scene_file, "-o", tmp_path / "afile" / "sub") == 1
    assert capsys.readouterr().err.endswith(f"{tmp_path / 'afile' / 'sub'}: cannot make the run folder there: "
                                            f"{tmp_path / 'afile'} is a file, not a folder\n")
    from taichi_heaplets import render
    with pytest.raises(ValueError, match="x.gif: cannot write the movie there: .*afile is a file, not a folder"):
        render.check_movie_path(tmp_path / "afile" / "x.gif")


def test_a_date_or_number_where_a_string_belongs_says_to_quote_it(scene_file, capsys):
    assert heaplets("run", scene_file, "--set", "name=2024-06-01") == 2
    assert capsys.readouterr().err.endswith("[scene] name = 2024-06-01 is not allowed; give a string, in double "
                                            "quotes (\"2024-06-01\", which on a command line is --set "
                                            "'KEY=\"...\"')\n")


@pytest.mark.parametrize("command", ["run SCENE", "sweep SWEEP", "accuracy", "movie RUN", "plot RUN"])
def test_an_empty_output_name_is_refused_not_read_as_the_current_folder(scene_file, tmp_path, capsys, command):
    words = command.replace("SCENE", str(scene_file)).replace("SWEEP", str(tmp_path / "s.toml")).replace(
        "RUN", str(tmp_path)).split()
    with pytest.raises(SystemExit) as e:
        heaplets(*words, "-o", "")
    assert e.value.code == 2
    name = words[0]
    assert capsys.readouterr().err == (f"heaplets: error: {name}: argument -o/--output: '': give a name "
                                       f"(see `heaplets {name} --help`)\n")


def test_a_run_of_no_taps_draws_no_figure_and_warns_of_nothing(tmp_path):
    scene_file = write_scene(tmp_path, tiny_scene(size=8, taps=6, snapshots_every=1, extra="[record.stills]\nat = [1]\n"))
    assert heaplets("run", scene_file, "-o", tmp_path / "none", "--taps", "0", "-q") == 0
    assert not (tmp_path / "none" / "metrics.png").exists()
    assert " WARNING " not in (tmp_path / "none" / "run.log").read_text()
    assert heaplets("run", scene_file, "-o", tmp_path / "one", "--taps", "1", "-q") == 0
    assert (tmp_path / "one" / "metrics.png").is_file()
    assert heaplets("run", scene_file, "-o", tmp_path / "batch", "--taps", "0", "--set", "lattice.replicas=2",
                    "-q") == 0                                              # a row per replica, still no taps
    assert " WARNING " not in (tmp_path / "batch" / "run.log").read_text()
    assert heaplets("run", scene_file, "-o", tmp_path / "late", "--set", "record.metrics={at = [3]}",
                    "--taps", "3", "-q") == 0                               # one row, after taps
    assert (tmp_path / "late" / "metrics.png").is_file()


def test_accuracy_list_options_are_refused_empty_unreadable_or_repeated(capsys):
    """Every list option of accuracy and bench reads its items one way: none empty, each
    of its kind, none twice (they ran twice, were refused or were dropped before)."""
    for option, bad, why in (("--dt-safety", "", "'': give a comma-separated list, e.g. 0.5,1,2"),
                             ("--tolerance", " , ", "' , ': give a comma-separated list, e.g. 1e-4,1e-3"),
                             ("--dt-safety", "1,x", "'1,x': 'x': not a number"),
                             ("--dt-safety", "0.5,,1", "'0.5,,1': an empty item"),
                             ("--check-interval", "4,", "'4,': an empty item"),
                             ("--dt-safety", "0.5,1,0.5", "'0.5,1,0.5': '0.5' is given twice; give each value once"),
                             ("--check-interval", "4,4.5", "'4,4.5': '4.5': not an integer"),
                             ("--scheme", "rkl1,rk4", "'rkl1,rk4': 'rk4': choose from explicit, rkl2, rkl1"),
                             ("--scheme", "rkl1,rkl1", "'rkl1,rkl1': 'rkl1' is given twice"),
                             ("--precision", "f32,f32", "'f32,f32': 'f32' is given twice")):
        with pytest.raises(SystemExit) as e:
            heaplets("accuracy", option, bad)
        assert e.value.code == 2
        assert f"argument {option}: {why}" in capsys.readouterr().err


def test_bench_refuses_sizes_and_states_out_of_range(capsys):
    for bad, why in (("rk4", "'rk4': scheme = 'rk4' is not allowed; choose one of 'explicit', 'rkl2', 'rkl1'; "
                              "give a comma-separated list, e.g. explicit,rkl2,rkl1"),
                     ("rkl1,rkl1", "'rkl1,rkl1': 'rkl1' is given twice; give each value once"),
                     (",", "',': give a comma-separated list, e.g. explicit,rkl2,rkl1")):
        with pytest.raises(SystemExit) as e:
            heaplets("bench", "--schemes", bad)
        assert e.value.code == 2
        assert f"argument --schemes: {why}" in capsys.readouterr().err
    for bad, why in (("abc", "'abc': not an integer; give a comma-separated list, e.g. 64,256"),
                     ("64,0", "'64,0': '0': out of range; allowed: integers >= 1"),
                     ("16,32,16", "'16,32,16': '16' is given twice; give each value once")):
        with pytest.raises(SystemExit) as e:
            heaplets("bench", "--sizes", bad)
        assert e.value.code == 2
        assert f"argument --sizes: {why}" in capsys.readouterr().err
    for bad, why in (("12", "'12': give the intensity and the taps, e.g. 14.4,25"),
                     ("12,15,3", "'12,15,3': give the intensity and the taps"),
                     ("12,x", "'12,x': give the intensity and the taps"),
                     ("0,15", "'0,15' is out of range; allowed: A in (0, inf), TAPS an integer >= 0"),
                     ("inf,15", "'inf,15' is out of range"), ("12,-1", "'12,-1' is out of range")):
        with pytest.raises(SystemExit) as e:
            heaplets("bench", "--scheme-state", bad)
        assert e.value.code == 2
        assert f"argument --scheme-state: {why}" in capsys.readouterr().err
    for bad, why in (("14.4,0", "'14.4,0' is out of range; allowed: A in (0, inf), TAPS an integer >= 1"),
                     ("0,100", "'0,100' is out of range"), ("14.4", "'14.4': give the intensity and the taps")):
        with pytest.raises(SystemExit) as e:
            heaplets("bench", "--run-case", bad)
        assert e.value.code == 2
        assert f"argument --run-case: {why}" in capsys.readouterr().err
    for bad, why in (("x", "'x': give an integer, e.g. 5"), ("0", "'0' is out of range; allowed: an integer >= 1")):
        for option in ("--scheme-rounds", "--run-rounds", "--threads"):
            with pytest.raises(SystemExit) as e:
                heaplets("bench", option, bad)
            assert e.value.code == 2
            assert f"argument {option}: {why}" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        heaplets("bench", "--check-interval", "257")
    assert e.value.code == 2
    assert "argument --check-interval: '257' is out of range; allowed: an integer in [1, 256]" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        heaplets("bench", "--reference-max", "-1")
    assert e.value.code == 2
    assert "argument --reference-max: '-1' is out of range; allowed: an integer >= 0" in capsys.readouterr().err


@pytest.mark.parametrize("option, value, why", [
    ("--taps", "0", "'0' is out of range; allowed: an integer >= 1"),
    ("--from-tap", "-1", "'-1' is out of range; allowed: an integer >= 0"),
    ("--time-resolution", "-1", "'-1' is out of range; allowed: a finite number >= 0"),
    ("--time-resolution", "nan", "'nan' is out of range; allowed: a finite number >= 0"),
    ("--threads", "0", "'0' is out of range; allowed: an integer >= 1"),
])
def test_accuracy_options_out_of_range_are_refused_by_name(tmp_path, capsys, option, value, why):
    with pytest.raises(SystemExit) as e:
        heaplets("accuracy", "-o", tmp_path / "never", option, value)
    assert e.value.code == 2
    assert f"argument {option}: {why}" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


# ---------------------------------------------------------------- the run guard
def corrupt_after_step(sim, k, change):
    """Make tap ``k`` of ``sim`` end with ``change`` applied to its field, as a faulty
    kernel would (the field is written behind set_heights' checks)."""
    step = sim.step

    def faulty():
        out = step()
        if sim.k == k:
            a = sim.field.to_numpy()
            change(a)
            sim.field.from_numpy(a)
        return out

    sim.step = faulty


def put(value, at=(0, 1, 2)):
    def change(a):
        a[at] = value
    return change


def add_mass(fraction):
    def change(a):
        a[0, 0, 0] += fraction * a[0].astype(np.float64).sum()
    return change


@pytest.mark.parametrize("change, message", [
    (put(np.nan), "tap k = 3: 1 non-finite height(s) in replica 0"),
    (put(np.inf), "tap k = 3: 1 non-finite height(s) in replica 0"),
    (put(-2.0), "tap k = 3: negative height -2 in replica 0"),
    (add_mass(0.01), "tap k = 3: relative mass drift 0.01 in replica 0 exceeds 0.001"),
])
def test_guard_names_the_tap(change, message):
    sim = th.Simulation((12, 12), th.ModelParams(tapping_intensity=12.0), seed=2)
    corrupt_after_step(sim, 3, change)
    with pytest.raises(th.SimulationError) as e:
        sim.run(taps=6)
    assert str(e.value) == message
    assert sim.k == 3


def test_guard_names_the_replica_of_a_batch():
    sim = th.Simulation((12, 12), th.ModelParams(tapping_intensity=12.0), seed=2, replicas=3)
    corrupt_after_step(sim, 2, put(np.nan, at=(1, 4, 4)))
    with pytest.raises(th.SimulationError) as e:
        sim.run(taps=4)
    assert str(e.value) == "tap k = 2: 1 non-finite height(s) in replica 1"


def test_guard_threshold_on_mass_drift():
    """float32 round-off moves about 1e-9 of the mass a tap; a threshold below that trips
    on the first tap, the default (1e-3) does not, and a disabled guard lets a NaN pass."""
    sim = th.Simulation((16, 16), th.ModelParams(tapping_intensity=12.0), seed=5)
    with pytest.raises(th.SimulationError, match=r"^tap k = 1: relative mass drift [0-9.e+-]+ in replica 0 "
                                                 r"exceeds 1e-15$"):
        sim.run(taps=3, guard=th.Guard(mass_drift=1e-15))
    sim = th.Simulation((16, 16), th.ModelParams(tapping_intensity=12.0), seed=5)
    assert len(sim.run(taps=3, guard=th.Guard())["k"]) == 3
    corrupt_after_step(sim, 4, put(np.nan))
    history = sim.run(taps=2, guard=th.Guard(enabled=False))
    assert np.isnan(sim.heights()).any() and list(history["k"]) == [4, 5]


def test_guard_default_threshold_in_float64(f64):
    sim = th.Simulation((12, 12), th.ModelParams(tapping_intensity=12.0), seed=2)
    corrupt_after_step(sim, 2, add_mass(1e-8))
    with pytest.raises(th.SimulationError) as e:
        sim.run(taps=3)
    assert str(e.value) == "tap k = 2: relative mass drift 1e-08 in replica 0 exceeds 1e-09"


class FaultAt:
    """A recorder that, from ``initialize`` on, makes tap ``k`` end with a NaN (a faulty
    kernel); it records nothing itself."""

    def __init__(self, k):
        self.k = k

    def initialize(self, sim):
        corrupt_after_step(sim, self.k, put(np.nan))

    def due(self, k):
        return False

    def handle(self, sim, record):
        pass

    def finalize(self, sim):
        pass


def test_guard_stops_a_run_folder_and_the_last_good_snapshot_stays(scene_file, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(th.SimulationError) as e:
        start_run(load_scene(scene_file), out, extra_recorders=[FaultAt(4)])
    assert str(e.value) == "tap k = 4: 1 non-finite height(s) in replica 0"
    status = json.loads((out / STATUS_FILE).read_text())
    assert status["status"] == "failed" and "tap k = 4" in status["error"]
    assert status["k"] == 3 and status["failed_at_k"] == 4     # the last tap on disk, and where it failed
    snaps = list_snapshots(out / SNAPSHOTS)
    assert [k for k, _ in snaps] == [0, 1, 2, 3]          # nothing written for the bad tap
    state, _, _ = read_checkpoint(snaps[-1][1])
    assert state["k"] == 3 and np.isfinite(state["heights"]).all()
    assert not (out / CHECKPOINT).exists()
    # resuming continues from the good snapshot (the fault is gone) to the end
    result = resume_run(out)
    assert result.status == "completed" and result.k == 6
    assert np.isfinite(read_checkpoint(out / CHECKPOINT)[0]["heights"]).all()


class StatusReader:
    """Reads run.json's k at every tap, as a run killed there would leave it."""

    def __init__(self, directory):
        self.directory, self.seen = directory, []

    def initialize(self, sim):
        pass

    def due(self, k):
        return True

    def handle(self, sim, record):
        self.seen.append((sim.k, json.loads((self.directory / STATUS_FILE).read_text())["k"]))

    def finalize(self, sim):
        pass


def test_run_json_gives_the_last_tap_on_disk_while_the_run_goes(scene_file, tmp_path, monkeypatch):
    """So a run killed without warning (kill -9) leaves a run.json that says how far its
    saved state goes (snapshots every tap here, each written after the other recorders;
    run.json takes each, its writes not spaced out as they are by default)."""
    from taichi_heaplets import runner
    monkeypatch.setattr(runner, "STATUS_EVERY", 0.0)
    out = tmp_path / "run"
    reader = StatusReader(out)
    start_run(load_scene(scene_file), out, extra_recorders=[reader])
    assert reader.seen == [(k, k - 1) for k in range(1, 7)]
    assert json.loads((out / STATUS_FILE).read_text())["k"] == 6


def test_guard_leaves_the_checkpoint_of_an_earlier_segment(scene_file, tmp_path):
    scene_file.write_text(scene_file.read_text().replace("every = 1\n", "every = 100\n")
                          .replace("[record.snapshots]\nevery = 100", "[record.snapshots]\nat = [1]"))
    out = tmp_path / "run"
    first = start_run(load_scene(scene_file, {"run.taps": 2}), out)
    assert first.status == "completed" and read_checkpoint(out / CHECKPOINT)[0]["k"] == 2
    before = (out / CHECKPOINT).read_bytes()
    with pytest.raises(th.SimulationError, match=r"^tap k = 4: 1 non-finite height"):
        resume_run(out, taps=6, extra_recorders=[FaultAt(4)])
    assert (out / CHECKPOINT).read_bytes() == before
    assert json.loads((out / STATUS_FILE).read_text())["status"] == "failed"
    result = resume_run(out, taps=6)
    assert result.status == "completed" and result.k == 6


def test_the_python_entry_points_name_a_wrong_argument(scene_file, tmp_path):
    """start_run, resume_run, load_sweep and Simulation.run refuse what they cannot take
    by the argument's name, and take overrides as a dict or as KEY=VALUE strings alike."""
    from taichi_heaplets.recorders import Metrics
    from taichi_heaplets.sweep import SweepError, load_sweep
    scene = load_scene(scene_file)
    with pytest.raises(ValueError, match=r"^scene must be a Scene \(scene.load_scene\(path\) reads one\), got '"):
        start_run(str(scene_file), tmp_path / "a")
    with pytest.raises(ValueError, match=r"^extra_recorders must be a list of recorders, got .*; give \[Metrics"):
        start_run(scene, tmp_path / "a", extra_recorders=Metrics(tmp_path / "x.csv"))
    assert not (tmp_path / "a").exists()
    assert start_run(load_scene(scene_file, {"run.taps": 1}), tmp_path / "r").k == 1
    assert resume_run(tmp_path / "r", overrides=["run.taps=2"]).k == 2
    from taichi_heaplets.runner import ResumeRefused
    with pytest.raises(ResumeRefused, match=r"overrides = 5 is not allowed; give a dict of dotted keys"):
        resume_run(tmp_path / "r", overrides=5)
    sweep = tmp_path / "s.toml"
    sweep.write_text(f'scene = "{scene_file}"\n[axes]\nA = [12.0]\n')
    assert load_sweep(sweep, overrides=["run.taps=3"]).runs[0].scene == load_sweep(
        sweep, overrides={"run.taps": 3}).runs[0].scene
    for kw, said in ((dict(batch=-1), "batch = -1"), (dict(batch=0), "batch = 0"), (dict(threads=1.5), "threads = 1.5"),
                     (dict(runs=True), "runs = True")):
        with pytest.raises(SweepError, match=f"{said} is not allowed; give an integer >= 1"):
            load_sweep(sweep, **kw)
    sim = th.Simulation(8, th.ModelParams(tapping_intensity=12.0), seed=1)
    with pytest.raises(ValueError, match=r"^guard must be a Guard \(Guard\(\), .*got True$"):
        sim.run(1, guard=True)
