"""The structure-factor recorder: [record.structure_factor] in a scene, structure_factor.csv
(k, replica, q, S, L_S) equal to analysis' functions on the field, and a resumed run's
table equal to the uninterrupted one."""
from __future__ import annotations

import csv

import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import analysis
from taichi_heaplets import scene as sc
from taichi_heaplets.recorders import Metrics, Snapshots, every, read_checkpoint
from taichi_heaplets.recorders.structure_factor import STRUCTURE_FACTOR_FILE, StructureFactor
from taichi_heaplets.runner import build_recorders, resume_run, start_run

from helpers import SignalAt, write_scene

SCENE = """
name = "sf"
[lattice]
size = [16, 12]
replicas = 2
[model]
tapping_intensity = 12.0
[backend]
arch = "cpu"
[run]
seed = 2
taps = 8
progress = false
[record.metrics]
every = 1
[record.snapshots]
every = 2
[record.structure_factor]
every = 2
"""


def read_table(path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


# ---------------------------------------------------------------- the scene
def test_the_scene_table_round_trips():
    s = sc.loads_scene(SCENE, "sf.toml")
    (spec,) = s.recorders_of("structure_factor")
    assert spec.schedule == every(2) and spec.options == {}
    assert [r.kind for r in s.recorders] == ["metrics", "snapshots", "structure_factor"]
    text = s.to_toml()
    assert "[record.structure_factor]\nevery = 2\n" in text
    assert sc.loads_scene(text, "sf.toml") == s


@pytest.mark.parametrize("table, expected", [
    ("[record.structure_factor]\n", "[record.structure_factor] needs a schedule: every = K"),
    ("[record.structure_factor]\nevery = 2\nfile = 'x.csv'\n", "[record.structure_factor] unknown key 'file'"),
    ("[[record.structure_factor]]\nevery = 2\n", "structure_factor: give one [record.structure_factor] table"),
    ("[record.structure_factor]\nevery = 0\n", "every = 0 is out of range"),
])
def test_bad_tables_are_named(table, expected):
    text = SCENE.split("[record.structure_factor]")[0] + table
    with pytest.raises(sc.SceneError) as e:
        sc.loads_scene(text, "sf.toml")
    assert str(e.value).startswith("sf.toml: ") and expected in str(e.value)


def test_it_is_built_before_the_snapshots_which_flush_it_first(tmp_path):
    recs = build_recorders(sc.loads_scene(SCENE, "sf.toml"), tmp_path)
    assert [type(r) for r in recs] == [Metrics, StructureFactor, Snapshots]
    metrics, sf, snapshots = recs
    assert sf.path == tmp_path / STRUCTURE_FACTOR_FILE and sf.schedule == every(2)
    assert snapshots.before_write == [metrics.flush, sf.flush]


# ---------------------------------------------------------------- the file
def test_the_file_holds_the_structure_factor_of_each_saved_field(tmp_path):
    run = tmp_path / "run"
    assert start_run(sc.load_scene(write_scene(tmp_path, SCENE)), run).status == "completed"
    header, rows = read_table(run / STRUCTURE_FACTOR_FILE)
    assert header == ["k", "replica", "q", "S", "L_S"]
    assert sorted({int(r[0]) for r in rows}) == [0, 2, 4, 6, 8]
    for k in (0, 2, 4, 6, 8):
        heights = read_checkpoint(run / "snapshots" / f"k{k:07d}.npz")[0]["heights"]
        assert heights.shape == (2, 16, 12)
        for replica, field in enumerate(heights):
            mine = np.array([[float(x) for x in r[2:]] for r in rows if (int(r[0]), int(r[1])) == (k, replica)])
            q, S = analysis.radial_structure_factor(field)
            assert mine.shape == (len(q), 3)
            np.testing.assert_array_equal(mine[:, 0], q)
            np.testing.assert_array_equal(mine[:, 1], S)
            np.testing.assert_array_equal(mine[:, 2], analysis.structure_factor_length(field))
    assert len({r[4] for r in rows if r[0] == "8"}) == 2          # one length per replica, on each of its rows


def test_a_flat_field_has_no_length(tmp_path):
    sim = th.Simulation((8, 8), th.ModelParams(tapping_intensity=12.0), seed=1, initial=np.full((8, 8), 2.0))
    sf = StructureFactor(tmp_path / "sf.csv", every(1))
    sim.run(0, [sf])
    _, rows = read_table(tmp_path / "sf.csv")
    assert rows and all(r[0] == "0" and float(r[3]) == 0.0 and r[4] == "nan" for r in rows)


# ---------------------------------------------------------------- resuming
def test_a_resumed_run_writes_the_table_of_the_uninterrupted_run(tmp_path):
    path = write_scene(tmp_path, SCENE)
    start_run(sc.load_scene(path), tmp_path / "whole")
    cut = start_run(sc.load_scene(path), tmp_path / "cut", extra_recorders=[SignalAt(5)])
    assert (cut.status, cut.k) == ("interrupted", 5)
    assert sorted({r[0] for r in read_table(tmp_path / "cut" / STRUCTURE_FACTOR_FILE)[1]}) == ["0", "2", "4"]
    assert resume_run(tmp_path / "cut").status == "completed"
    whole = (tmp_path / "whole" / STRUCTURE_FACTOR_FILE).read_text()
    assert (tmp_path / "cut" / STRUCTURE_FACTOR_FILE).read_text() == whole


def test_resume_keeps_the_rows_up_to_the_checkpoint(tmp_path):
    sim = th.Simulation((12, 12), th.ModelParams(tapping_intensity=12.0), seed=3)
    sim.run(6, [StructureFactor(tmp_path / "sf.csv", every(2))])
    before = read_table(tmp_path / "sf.csv")[1]
    again = StructureFactor(tmp_path / "sf.csv", every(2))
    again.resume_at(3)
    again.initialize(sim)
    again.finalize(sim)
    after = read_table(tmp_path / "sf.csv")[1]
    assert sorted({r[0] for r in before}) == ["0", "2", "4", "6"]
    assert after == [r for r in before if int(r[0]) <= 3] and after
