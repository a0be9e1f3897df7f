"""Scene files: checking (errors name key, value and what is allowed), writing back,
overrides, initial states, and every scene of assets/scenes run in a shortened form."""
from __future__ import annotations

import math
import re
import textwrap
from pathlib import Path

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import scene as sc
from taichi_heaplets.recorders import read_metrics
from taichi_heaplets.runner import start_run
from taichi_heaplets.scene import tomllib     # tomllib, or tomli on Python 3.10
from helpers import python_child

SCENES = sorted((Path(__file__).parent.parent / "assets" / "scenes").glob("*.toml"))
BASE = """
[lattice]
size = 16
[model]
tapping_intensity = 12.0
[run]
taps = 3
"""


def merged(extra: str) -> dict:
    """BASE with the tables of ``extra`` merged in."""
    raw = tomllib.loads(BASE)
    for table, values in tomllib.loads(extra).items():
        raw.setdefault(table, {}).update(values)
    return raw


def scene_of(text: str = BASE, **kw) -> sc.Scene:
    return sc.loads_scene(textwrap.dedent(text), "test.toml", **kw)


# ---------------------------------------------------------------- the scenes shipped
def test_the_scenes_are_there():
    assert {p.stem for p in SCENES} >= {"demo", "fig1_ridges_A6", "fig1_heaplets_A16.8", "fig2_merge_A16",
                                        "large_4096"}


@pytest.mark.parametrize("path", SCENES, ids=lambda p: p.stem)
def test_scene_reads_and_writes_back(path):
    s = sc.load_scene(path)
    assert s.name == path.stem and s.description
    again = sc.loads_scene(s.to_toml(), str(path), base=path.parent)
    assert again.to_dict() == s.to_dict() and again == s


def test_scenes_say_what_the_paper_says():
    by = {p.stem: sc.load_scene(p) for p in SCENES}
    assert by["demo"].shape == (128, 128) and by["demo"].recorders_of("movie")
    a6, a168 = by["fig1_ridges_A6"], by["fig1_heaplets_A16.8"]
    assert (a6.models[0].tapping_intensity, a168.models[0].tapping_intensity) == (6.0, 16.8)
    assert a6.shape == a168.shape and a6.seed == a168.seed and a6.initial == a168.initial   # same start
    for s in (a6, a168):
        assert s.recorders_of("stills")[0].schedule.taps(30) == [5, 10, 20, 30]
    fig2 = by["fig2_merge_A16"]
    assert fig2.models[0].tapping_intensity == 16.0 and fig2.initial["kind"] == "two_heaps"
    assert all(m.hop_scale == 0.2207 for s in by.values() for m in s.models)
    large = by["large_4096"]
    assert large.shape == (4096, 4096) and large.arch == "auto"
    assert {r.kind for r in large.recorders} == {"metrics", "snapshots"}
    assert len(large.recorders_of("snapshots")[0].schedule.taps(large.taps)) <= 5


@pytest.mark.parametrize("path", [pytest.param(p, marks=[pytest.mark.ffmpeg] * ("record.movie" in p.read_text()))
                                  for p in SCENES], ids=lambda p: p.stem)
def test_each_scene_runs_in_a_shortened_form(path, tmp_path):
    taps = 3
    s = sc.load_scene(path, {"lattice.size": 16, "run.taps": taps, "backend.arch": "cpu",
                             "run.progress": False})
    result = start_run(s, tmp_path / "run")
    assert result.status == "completed" and result.k == taps
    run = tmp_path / "run"
    for r in s.recorders:
        due = r.schedule.taps(taps)
        if r.kind == "metrics":
            assert read_metrics(run / "metrics.csv")["k"].tolist() == due
        elif r.kind == "snapshots":
            assert sorted(p.name for p in (run / "snapshots").iterdir()) == [f"k{k:07d}.npz" for k in due]
        elif r.kind == "movie":
            assert (run / r.options["file"]).stat().st_size > 0
            assert len(list((run / "frames").glob("*/*.npy"))) >= len(due)
        elif r.kind == "stills":
            names = sorted(p.name for p in (run / r.options["folder"]).glob("k*.png"))
            assert names == [f"k{k:07d}.png" for k in due]


# ---------------------------------------------------------------- errors
@pytest.mark.parametrize("extra, expected", [
    ("[lattice]\nsise = 3", ["[lattice]", "unknown key 'sise'", "did you mean 'size'", "allowed: size, replicas"]),
    ("[model]\ntaping_intensity = 3", ["[model]", "unknown key 'taping_intensity'", "'tapping_intensity'"]),
    ("[recrd]\nx = 1", ["[scene]", "unknown key 'recrd'", "did you mean 'record'"]),
    ("[record.movei]\nevery = 1", ["[record]", "unknown key 'movei'", "allowed: metrics, snapshots, movie, stills"]),
    ("[record.movie]\nevery = 1\nfps = 0", ["[record.movie]", "fps = 0 is out of range", "(0, 120]"]),
    ("[record.movie]\nevery = 1\nfile = 'a.avi'", ["[record.movie]", "file = 'a.avi'", ".mp4 or .gif"]),
    ("[record.movie]\nevery = 1\nfile = '../a.mp4'", ["file = '../a.mp4'", "plain file name"]),
    ("[record.movie]\nevery = 1\ncolormap = 'nope'", ["[record.movie]", "colormap = 'nope'", "viridis"]),
    ("[record.movie]\nevery = 1\nrange = [5, 1]", ["range = [5, 1]", "hi > lo"]),
    ("[record.movie]\nevery = 1\nrange = 'auto'", ["range = 'auto'", "\"per_frame\" or [lo, hi]"]),
    ("[record.snapshots]\ncompress = true", ["[record.snapshots]", "needs a schedule", "every = K"]),
    ("[record.stills]\ngeometric = {start = 1, factor = 0.5}", ["[record.stills]", "geometric.factor = 0.5"]),
    ("[record.stills]\nat = [1]\nreplica = 2", ["replica = 2 is out of range", "[0, 0]"]),
    ("[backend]\narch = 'tpu'", ["[backend]", "arch = 'tpu'", "'auto', 'cpu', 'gpu', 'cuda', 'vulkan'"]),
    ("[backend]\nthreads = 0", ["[backend]", "threads = 0 is out of range"]),
    ("[initial]\nkind = 'three_heaps'", ["[initial]", "kind = 'three_heaps'", "'random', 'file', 'two_heaps'"]),
    ("[initial]\nkind = 'two_heaps'\nradii = [0.7, 0.1]", ["radii[0] = 0.7 is out of range", "(0, 0.5]"]),
    ("[initial]\nkind = 'file'\npath = 'missing.npy'", ["[initial]", "missing.npy", "no such file"]),
    ("[initial]\nkind = 'random'\npath = 'x.npy'", ["[initial]", "unknown key 'path'", "allowed: kind, relax"]),
])
def test_bad_keys_and_values_are_named(extra, expected):
    with pytest.raises(sc.SceneError) as e:
        sc.parse_scene(merged(extra), "test.toml")
    assert str(e.value).startswith("test.toml: ")
    for piece in expected:
        assert piece in str(e.value)


@pytest.mark.parametrize("table, key, value, expected", [
    ("model", "tapping_intensity", "-1.0", "tapping_intensity (A) = -1.0 is out of range; allowed: [0, inf)"),
    ("model", "peak_rule", "'highest'", "peak_rule = 'highest' is not allowed"),
    ("solver", "dt_safety", "5", "dt_safety = 5 is out of range; allowed: (0, 3]"),
    ("lattice", "size", "0", "size = 0 is out of range"),
    ("lattice", "size", "[4, 5, 6]", "give N or [N, M]"),
    ("run", "taps", "-2", "taps = -2 is out of range"),
    ("run", "wall_time", "0", "wall_time = 0 is out of range"),
    ("run", "progress", "'sometimes'", "progress = 'sometimes' is not allowed"),
    ("run", "guard", "1", "guard = 1 is not allowed; give true or false"),
])
def test_bad_values_in_each_table(table, key, value, expected):
    raw = tomllib.loads(BASE)
    raw.setdefault(table, {})[key] = tomllib.loads(f"v = {value}")["v"]
    with pytest.raises(sc.SceneError) as e:
        sc.parse_scene(raw, "test.toml")
    assert f"[{table}]" in str(e.value) and expected in str(e.value)


def test_missing_pieces():
    with pytest.raises(sc.SceneError, match=r"\[model\] is required"):
        scene_of("[lattice]\nsize = 8\n[run]\ntaps = 1\n")
    with pytest.raises(sc.SceneError, match=r"\[run\] needs a length: taps = K, wall_time"):
        scene_of("[lattice]\nsize = 8\n[model]\ntapping_intensity = 1\n")
    with pytest.raises(sc.SceneError, match=r"\[lattice\] size is required"):
        scene_of("[model]\ntapping_intensity = 1\n[run]\ntaps = 1\n")
    with pytest.raises(sc.SceneError, match="not valid TOML"):
        scene_of("[lattice\n")
    with pytest.raises(sc.SceneError, match="two recorders write 'm.gif'"):
        scene_of(BASE + "[[record.movie]]\nevery = 1\nfile = 'm.gif'\n[[record.movie]]\nat = [1]\nfile = 'm.gif'\n")
    # two movies whose frames would share one folder (each showed the other's frames)
    with pytest.raises(sc.SceneError, match=re.escape("[record] movies 'a.b.gif' and 'a_b.gif' would keep their "
                                                      "frames in one folder, frames/a_b_gif")):
        scene_of(BASE + "[[record.movie]]\nevery = 1\nfile = 'a.b.gif'\n[[record.movie]]\nat = [1]\n"
                 "file = 'a_b.gif'\n")


# ---------------------------------------------------------------- meaning
def test_defaults_and_replicas():
    s = scene_of()
    assert s.models == (th.ModelParams(tapping_intensity=12.0),) and s.solver == th.SolverParams()
    assert (s.arch, s.precision, s.threads, s.seed, s.replicas) == ("auto", "f32", None, 0, None)
    assert s.recorders == () and s.initial == {"kind": "random"}
    b = scene_of(BASE.replace("tapping_intensity = 12.0", "tapping_intensity = [6.0, 12.0, 16.8]"))
    assert b.replicas == 3 and [m.tapping_intensity for m in b.models] == [6.0, 12.0, 16.8]
    with pytest.raises(sc.SceneError, match="lists 3 values but \\[lattice\\] replicas = 2"):
        scene_of(BASE.replace("tapping_intensity = 12.0", "tapping_intensity = [6.0, 12.0, 16.8]")
                 .replace("size = 16", "size = 16\nreplicas = 2"))


def test_overrides_reach_every_entry_of_an_array_of_tables():
    text = BASE + "[[record.movie]]\nevery = 1\nfile = 'a.mp4'\n[[record.movie]]\nevery = 2\nfile = 'b.gif'\n"
    s = scene_of(text, overrides={"record.movie.fps": 3, "lattice.size": [8, 10], "run.taps": 7})
    assert [r.options["fps"] for r in s.recorders_of("movie")] == [3, 3]
    one = scene_of(text, overrides={"record.movie[1].fps": 4})
    assert [r.options["fps"] for r in one.recorders_of("movie")] == [10.0, 4]      # the second movie alone
    single = scene_of(BASE + "[record.stills]\nat = [1]\n", overrides={"record.stills[0].panel": True})
    assert single.recorders_of("stills")[0].options["panel"] is True           # a single table is entry 0
    with pytest.raises(sc.SceneError, match=r"override 'record.movie\[2\].fps': \[record.movie\] has no entry 2; "
                                            r"the scene has 2 \(indices 0-1\)$"):
        scene_of(text, overrides={"record.movie[2].fps": 4})
    with pytest.raises(sc.SceneError, match=r"\[record.stills\] has no entry 0; the scene has none$"):
        scene_of(text, overrides={"record.stills[0].panel": True})
    with pytest.raises(sc.SceneError, match=r"'model\[0\].screening': a top-level table takes no index"):
        scene_of(text, overrides={"model[0].screening": 1.0})
    with pytest.raises(sc.SceneError, match=r"'record.movie\[1\]': give a key after the index"):
        scene_of(text, overrides={"record.movie[1]": {"fps": 7}})
    assert s.shape == (8, 10) and s.taps == 7
    assert sc.parse_override("run.taps=5") == ("run.taps", 5)
    assert sc.parse_override("lattice.size=[4, 6]") == ("lattice.size", [4, 6])
    assert sc.parse_override("backend.arch=cpu") == ("backend.arch", "cpu")
    with pytest.raises(sc.SceneError, match="unknown table 'runn'"):
        scene_of(overrides={"runn.taps": 1})
    with pytest.raises(sc.SceneError, match="give KEY=VALUE"):
        sc.parse_override("run.taps")


@pytest.mark.parametrize("text, value", [
    ("backend.arch=cpu", "cpu"), ("record.movie.range=per_frame", "per_frame"),
    ("record.movie.file=a.mp4", "a.mp4"), ("record.movie.colormap=\"magma\"", "magma"),
    ("run.wall_time=1e3", 1000.0), ("run.guard=false", False), ("model.hop_scale=nan", None),
    ("record.stills.geometric={start = 1, factor = 2}", {"start": 1, "factor": 2}),
])
def test_set_values_are_toml_and_a_bare_word_is_a_string(text, value):
    key, got = sc.parse_override(text)
    assert key == text.partition("=")[0]
    assert (math.isnan(got) if value is None else got == value and type(got) is type(value))


@pytest.mark.parametrize("text", ["lattice.size=[32, 48", "model.tapping_intensity=12,5",
                                  "model.tapping_intensity=12a", "initial.path=\"heights.npy",
                                  "initial.path=../h.npy", "run.taps=1 2", "run.taps="])
def test_malformed_set_values_are_errors_that_name_them(text):
    key, _, value = text.partition("=")
    with pytest.raises(sc.SceneError) as e:
        sc.parse_override(text)
    assert str(e.value).startswith(f"--set {text!r}: ")
    assert (f"the value {value!r} of {key} is not valid TOML" in str(e.value)) if value else "has no value" in str(e.value)


@pytest.mark.parametrize("key, value, message", [
    ("model.tapping_intensity", '"12"', "[model] tapping_intensity = '12' is not allowed: it is a string; "
                                        "give a number (without quotes)"),
    ("model.tapping_intensity", '[6.0, "12"]', "[model] tapping_intensity = '12' is not allowed: it is a string"),
    ("model.hop_scale", '"0.2"', "[model] hop_scale = '0.2' is not allowed: it is a string"),
    ("solver.dt_safety", '"1"', "[solver] dt_safety = '1' is not allowed: it is a string"),
    ("solver.check_interval", '"16"', "[solver] check_interval must be an integer, got '16'"),
    ("run.wall_time", '"60"', "[run] wall_time = '60' is not allowed: it is a string"),
    ("run.taps", '"3"', "[run] taps must be an integer, got '3'"),
    ("record.movie.fps", '"5"', "[record.movie[0]] fps = '5' is not allowed: it is a string"),
    ("record.movie.range", '["0", 5]', "[record.movie[0]] range[0] = '0' is not allowed: it is a string"),
    ("record.movie.geometric", '{start = "1", factor = 2}',
     "[record.movie[0]] geometric.start = '1' is not allowed: it is a string"),
    ("initial.background", '"2"', "[initial] background = '2' is not allowed: it is a string"),
])
def test_a_string_where_a_number_belongs_is_refused(key, value, message):
    text = BASE + '[initial]\nkind = "two_heaps"\n[[record.movie]]\nevery = 1\n'
    with pytest.raises(sc.SceneError) as e:
        scene_of(text, overrides=dict([sc.parse_override(f"{key}={value}")]))
    assert str(e.value).startswith(f"test.toml: override {key!r}: {message}")


@pytest.mark.parametrize("overrides, message", [
    ({"run.taps": 5}, "test.toml: [solver] dt_safety = 5 is out of range"),          # the file's value
    ({"record.movie.every": 2}, "test.toml: [solver] dt_safety = 5 is out of range"),  # another key
    ({"solver.dt_safety": 7}, "test.toml: override 'solver.dt_safety': [solver] dt_safety = 7 is out of range"),
    ({"record.movie[0].fps": -1}, "test.toml: override 'record.movie[0].fps': [record.movie[0]] fps = -1 is out"),
    ({"record.movie.fps": -1, "solver.dt_safety": 1}, "test.toml: override 'record.movie.fps': [record.movie[0]] "
                                                      "fps = -1 is out"),
    # a misspelt key of the file, beside an override of the key it was meant to be (which the
    # message's "did you mean" and "allowed:" name): the file's
    ({"solver.dt_safety": 1}, "test.toml: [solver] unknown key 'dtsafety'"),
    ({"record.movie.every": 2}, "test.toml: [record.movie[0]] unknown key 'evry'"),
    # ... and an override's own misspelling: the override's
    ({"solver.dtsafety": 1}, "test.toml: override 'solver.dtsafety': [solver] unknown key 'dtsafety'"),
])
def test_an_error_names_the_override_only_where_its_value_came_from_one(overrides, message):
    """The file's own dt_safety = 5, or its misspelt key, is the file's fault, whatever
    else is overridden; an override's value or key is the override's."""
    bad_file = "override" not in message
    text = BASE + '[[record.movie]]\nevery = 1\n'
    if bad_file:
        text = BASE + {"out of range": '[solver]\ndt_safety = 5\n[[record.movie]]\nevery = 1\n',
                       "'dtsafety'": '[solver]\ndtsafety = 1\n[[record.movie]]\nevery = 1\n',
                       "'evry'": '[[record.movie]]\nevery = 1\nevry = 2\n'}[
            next(k for k in ("out of range", "'dtsafety'", "'evry'") if k in message)]
    with pytest.raises(sc.SceneError) as e:
        scene_of(text, overrides=overrides)
    assert str(e.value).startswith(message)


def test_no_module_needs_tomllib_of_python_311(tmp_path):
    """On Python 3.10 (no tomllib) the package reads scenes and sweeps with tomli."""
    code = textwrap.dedent("""
        import sys, importlib.abc
        class NoTomllib(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name == "tomllib":
                    raise ModuleNotFoundError("No module named 'tomllib'")
        sys.modules.pop("tomllib", None)
        sys.meta_path.insert(0, NoTomllib())
        sys.version_info = (3, 10, 0)            # as Python 3.10 reports itself
        import tomli
        from taichi_heaplets import scene, sweep, cli
        assert scene.tomllib is tomli and sweep.tomllib is tomli
        s = scene.loads_scene('[lattice]\\nsize = 8\\n[model]\\ntapping_intensity = 1.0\\n[run]\\ntaps = 2\\n')
        w = sweep.loads_sweep('[base]\\nlattice.size = 8\\nrun.taps = 2\\n[axes]\\nA = [1.0, 2.0]\\n')
        assert s.shape == (8, 8) and len(w.runs) == 2 and "tomllib" not in sys.modules
        print("ok")
        """)
    pytest.importorskip("tomli")
    r = python_child(code, timeout=120)
    assert r.stdout.strip().endswith("ok"), r.stdout[-2000:]


def test_recorders_scheduled_after_the_last_tap_are_warned_of(tmp_path, caplog):
    path = tmp_path / "late.toml"
    path.write_text(BASE + "[record.stills]\nat = [2, 3, 5, 9]\n[[record.movie]]\nat = [1, 2]\n"
                           "[record.snapshots]\nat = [4]\n")
    with caplog.at_level("WARNING", logger="taichi_heaplets"):
        s = sc.load_scene(path)
    assert s.unreached() == [
        f"{path}: [record.snapshots] at = [4] lies beyond the run's last tap (run.taps = 3): nothing is recorded there",
        f"{path}: [record.stills] at = [5, 9] lies beyond the run's last tap (run.taps = 3): nothing is "
        "recorded there"]
    assert [r.getMessage() for r in caplog.records] == s.unreached()
    two = sc.parse_scene(sc.apply_overrides(s.to_dict(), {"record.stills": [{"at": [1]}, {"at": [2, 7], "folder": "late"}]}), "two")
    assert two.unreached()[-1].startswith("two: [record.stills[1]] at = [7] lies beyond")
    caplog.clear()
    assert sc.load_scene(path, {"run.taps": 9}).unreached() == [] and caplog.records == []
    assert sc.load_scene(path, warn=False) == s and caplog.records == []


def test_toml_writer_round_trips():
    data = {"name": "x \"q\"", "a": {"b": 1, "c": [1.5, 2.0], "d": {"e": True, "f": {"g": "h"}},
                                        "t": [{"u": 1}, {"u": 2, "w": {"start": 1, "factor": 2.5}}]},
            "z": {"inf": math.inf}}
    assert tomllib.loads(sc.dumps_toml(data)) == data
    text = "".join(map(chr, range(0x80))) + "\u00e9\u2192\U0001f600"     # every control character, and more
    assert tomllib.loads(sc.dumps_toml({"description": text}))["description"] == text


def test_control_characters_are_kept_in_the_scene_written_back_and_refused_in_file_names(tmp_path):
    """A description with a line break and a control character reads back from the run's
    scene.toml (it stopped resume and movie before); a name with one is refused."""
    base = 'name = "c"\n[lattice]\nsize = 8\n[model]\ntapping_intensity = 12.0\n[run]\ntaps = 1\n'
    scene = sc.loads_scene('description = "A = 12\\r\\nsecond\\u0001 line"\n' + base)
    assert scene.description == "A = 12\r\nsecond\u0001 line"
    assert sc.loads_scene(sc.dumps_toml(scene.to_dict())) == scene
    with pytest.raises(sc.SceneError, match=r"name = 'a\\x01b' is not allowed; give a file name without control"):
        sc.loads_scene(base.replace('name = "c"', 'name = "a\\u0001b"'))
    with pytest.raises(sc.SceneError, match=r"file = 'm\\tv.gif' is not allowed; give a file name without control"):
        sc.loads_scene(base + '[[record.movie]]\nfile = "m\\tv.gif"\nevery = 1\n')


def test_two_heaps_touch_and_rest_at_the_angle_of_repose():
    model = th.ModelParams(tapping_intensity=16.0)
    h = sc.two_heaps((40, 60), model, radii=(0.25, 0.15), overlap=0.5, background=1.0)
    assert h.min() == pytest.approx(1.0)
    row = h[h.shape[0] // 2 - 1: h.shape[0] // 2 + 1].mean(axis=0)       # through both centres
    peaks = [j for j in range(1, len(row) - 1) if row[j] >= row[j - 1] and row[j] >= row[j + 1] and row[j] > 1.5]
    assert len(peaks) == 2 and row[peaks[0]] > row[peaks[1]]               # a larger and a smaller heap
    neck = row[peaks[0]:peaks[1] + 1].min()
    assert neck > 1.0 + 0.1                                                 # they touch: the neck stands above the layer
    slopes = np.abs(np.diff(h, axis=1))
    assert slopes.max() <= model.critical_slope + 1e-9


def test_initial_state_from_a_file_and_from_a_snapshot(tmp_path, rng):
    field = rng.uniform(0, 4, (12, 10)).astype(np.float32)
    np.save(tmp_path / "start.npy", field)
    s = scene_of(BASE.replace("size = 16", "size = [12, 10]") + "[initial]\nkind = 'file'\npath = 'start.npy'\nrelax = false\n",
                 base=tmp_path)
    sim = s.build_simulation()
    np.testing.assert_array_equal(sim.heights(), field)
    # lattice size taken from the file when not given; a snapshot's (1, N, M) heights work
    np.savez(tmp_path / "snap.npz", heights=field[None])
    s2 = scene_of("[model]\ntapping_intensity = 1\n[run]\ntaps = 1\n[initial]\nkind = 'file'\npath = 'snap.npz'\n",
                  base=tmp_path)
    assert s2.shape == (12, 10)
    batch = s2.with_overrides({"lattice.replicas": 2, "initial.relax": False})
    both = batch.build_simulation().heights()
    assert both.shape == (2, 12, 10) and (both == field).all()          # one field starts every replica
    with pytest.raises(sc.SceneError, match=r"shape \(12, 10\); the lattice needs \(16 x 16\)"):
        scene_of(BASE + "[initial]\nkind = 'file'\npath = 'start.npy'\n", base=tmp_path)
    np.save(tmp_path / "neg.npy", -field)
    with pytest.raises(sc.SceneError, match=r"negative value\(s\), first .* heights must be >= 0"):
        scene_of(BASE.replace("size = 16", "size = [12, 10]") + "[initial]\nkind = 'file'\npath = 'neg.npy'\n",
                 base=tmp_path)


def test_random_initial_state_is_the_simulations_own():
    s = scene_of(BASE.replace("[run]", "[run]\nseed = 5"))
    a = s.build_simulation()
    b = th.Simulation((16, 16), th.ModelParams(tapping_intensity=12.0), seed=5)
    np.testing.assert_array_equal(a.heights(), b.heights())


def test_a_path_typed_with_set_is_taken_from_the_current_folder(tmp_path, monkeypatch):
    """A scene file's relative initial.path is taken from the scene's folder; the same path
    given as a --set string, from the current folder, as a command line reads it; an
    absolute one, and a key set through a dict (as a sweep's tables do), as they are."""
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    np.save(scenes / "start.npy", np.full((16, 16), 2.0))
    np.save(tmp_path / "start.npy", np.full((16, 16), 3.0))
    path = scenes / "s.toml"
    path.write_text(BASE + '[initial]\nkind = "file"\npath = "start.npy"\nrelax = false\n')
    monkeypatch.chdir(tmp_path)
    assert sc.load_scene(path).initial["path"] == str(scenes / "start.npy")
    typed = sc.load_scene(path, ['initial.path="start.npy"'])
    assert typed.initial["path"] == str(tmp_path / "start.npy")
    assert typed.build_simulation().heights().max() == 3.0
    assert sc.load_scene(path, [f'initial.path="{scenes / "start.npy"}"']).initial["path"] == str(scenes / "start.npy")
    assert sc.load_scene(path, {"initial.path": "start.npy"}).initial["path"] == str(scenes / "start.npy")
    assert sc.parse_override("initial.path=h.npy") == ("initial.path", str(tmp_path / "h.npy"))
    inline = sc.load_scene(path, ['initial={kind = "file", path = "start.npy", relax = false}'])
    assert inline.initial["path"] == str(tmp_path / "start.npy")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert sc.load_scene(path, ['initial.path="~/start.npy"']).initial["path"] == str(tmp_path / "start.npy")
    with pytest.raises(sc.SceneError, match=r"\[initial\] path = '' is not allowed; give a .npy or .npz file"):
        sc.load_scene(path, ['initial.path=""'])


def test_an_initial_file_need_not_be_there_for_what_does_not_build_the_state(tmp_path):
    np.save(tmp_path / "start.npy", np.full((16, 16), 2.0))
    path = tmp_path / "s.toml"
    path.write_text(BASE + '[initial]\nkind = "file"\npath = "start.npy"\nrelax = false\n')
    full = sc.load_scene(path)
    (tmp_path / "start.npy").unlink()
    with pytest.raises(sc.SceneError, match=r"\[initial\] path = '.*start.npy': no such file"):
        sc.load_scene(path)
    light = sc.load_scene(path, read_initial=False)
    assert light == full and light.initial == {"kind": "file", "path": str(tmp_path / "start.npy"),
                                               "key": "heights", "relax": False}
    path.write_text(path.read_text().replace("size = 16", ""))      # the lattice then comes from the file
    with pytest.raises(sc.SceneError, match="no such file"):
        sc.load_scene(path, read_initial=False)


def test_the_kind_names_come_from_the_registries():
    import taichi_heaplets.scene as scene_module
    from taichi_heaplets.initial import INITIAL_STATES
    assert scene_module.RECORDER_KINDS[:4] == ("metrics", "snapshots", "movie", "stills")
    assert "structure_factor" in scene_module.RECORDER_KINDS
    assert scene_module.INITIAL_KINDS == tuple(INITIAL_STATES) and scene_module.INITIAL_KINDS[0] == "random"


def test_overrides_may_be_given_as_set_strings(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("[lattice]\nsize = 8\n[model]\ntapping_intensity = 1.0\n[run]\ntaps = 2\n")
    by_strings = sc.load_scene(path, ["lattice.size=32", "run.taps=5"])
    assert by_strings == sc.load_scene(path, {"lattice.size": 32, "run.taps": 5})
    assert (by_strings.shape, by_strings.taps) == ((32, 32), 5)
    assert sc.load_scene(path, "run.taps=3").taps == 3
    from types import MappingProxyType
    assert sc.load_scene(path, MappingProxyType({"run.taps": 4})).taps == 4      # any Mapping, as a dict
    with pytest.raises(sc.SceneError, match="give KEY=VALUE"):
        sc.load_scene(path, ["run.taps"])


@pytest.mark.parametrize("replicas", [None, 3])
def test_a_scene_takes_every_seed_a_simulation_takes(replicas):
    """The largest seed: replica r runs seed + r, each below 2**32, in a scene as in Python."""
    R = replicas or 1
    lattice = f"replicas = {replicas}\n" if replicas else ""
    text = BASE.replace("size = 16", "size = 16\n" + lattice)
    top = 2 ** 32 - R
    s = scene_of(text, overrides={"run.seed": top})
    assert s.seed == top
    th.Simulation((4, 4), th.ModelParams(tapping_intensity=12.0), seed=top, replicas=replicas)
    with pytest.raises(sc.SceneError, match=rf"seed = {top + 1} is out of range; allowed: .*{top}"):
        scene_of(text, overrides={"run.seed": top + 1})
    with pytest.raises(ValueError, match="seed"):
        th.Simulation((4, 4), th.ModelParams(tapping_intensity=12.0), seed=top + 1, replicas=replicas)
    if replicas:        # both say why the bound is below 2**32 - 1, and name the seed given
        why = rf"seed = {top + 1} is out of range.* for {R} replicas \(replica r runs seed \+ r\)"
        with pytest.raises(sc.SceneError, match=why):
            scene_of(text, overrides={"run.seed": top + 1})
        with pytest.raises(ValueError, match=why):
            th.Simulation((4, 4), th.ModelParams(tapping_intensity=12.0), seed=top + 1, replicas=replicas)
