"""The run loop (runloop.py): the hooks it calls and in what order, the starting
state's record built once, stop rules, the guard before any recorder, finalize on failure."""
import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import runloop, schema
from taichi_heaplets.recorders import Metrics, read_metrics


class Log(runloop.Callback):
    """Notes every hook it is called with."""

    def __init__(self, name, calls, start=True, every=1, stop_at=None):
        self.name, self.calls, self.start, self.every, self.stop_at = name, calls, start, every, stop_at
        self.records = []

    def initialize(self, sim):
        self.calls.append((self.name, "initialize", sim.k))

    def due(self, k):
        return k % self.every == 0

    def handle(self, sim, record):
        self.calls.append((self.name, "handle", int(record["k"][0])))
        self.records.append(record)

    def stop(self, sim, record):
        return "enough" if self.stop_at is not None and sim.k >= self.stop_at else None

    def finalize(self, sim):
        self.calls.append((self.name, "finalize", sim.k))


@pytest.fixture
def sim():
    return th.Simulation((12, 12), th.ModelParams(tapping_intensity=12.0), seed=3)


def test_hooks_in_order_and_the_starting_record_built_once(sim):
    calls = []
    a, b = Log("a", calls), Log("b", calls, every=2)
    history = runloop.run(sim, 3, [a, b])
    assert calls == [("a", "initialize", 0), ("b", "initialize", 0), ("a", "handle", 0), ("b", "handle", 0),
                     ("a", "handle", 1), ("a", "handle", 2), ("b", "handle", 2), ("a", "handle", 3),
                     ("a", "finalize", 3), ("b", "finalize", 3)]
    assert a.records[0] is b.records[0]                 # one record of tap 0, handed to both
    assert np.isnan(a.records[0]["seconds"]).all() and np.isnan(a.records[0]["unstable_fraction"]).all()
    assert list(history) == list(schema.MEASURES) and list(history["k"]) == [1, 2, 3]
    assert not a.start and not b.start                  # a second run continues: no second tap 0
    runloop.run(sim, 1, [a])
    assert calls[-3:] == [("a", "initialize", 3), ("a", "handle", 4), ("a", "finalize", 4)]


def test_a_progress_object_is_closed_once_when_the_taps_are_over_before_the_recorders_finish(sim):
    calls = []

    class Bar:
        def update(self, record):
            calls.append(("bar", "update", sim.k))

        def close(self):
            calls.append(("bar", "close", sim.k))

    sim.run(2, [Log("movie", calls)], progress=Bar())
    assert calls[-4:] == [("movie", "handle", 2), ("bar", "update", 2), ("bar", "close", 2),
                          ("movie", "finalize", 2)]
    assert [c for c in calls if c[1] == "close"] == [("bar", "close", 2)]


def test_start_false_skips_the_starting_record(sim):
    calls = []
    runloop.run(sim, 1, [Log("a", calls)], start=False)
    assert ("a", "handle", 0) not in calls and ("a", "handle", 1) in calls


def test_a_stop_ends_the_run_after_every_callback_had_the_tap(sim):
    calls = []
    history = runloop.run(sim, 10, [Log("s", calls, start=False, stop_at=2), Log("a", calls, start=False)])
    assert list(history["k"]) == [1, 2] and sim.k == 2
    assert ("a", "handle", 2) in calls and ("a", "handle", 3) not in calls


def test_the_same_history_as_simulation_run(sim):
    other = th.Simulation((12, 12), th.ModelParams(tapping_intensity=12.0), seed=3)
    h1 = runloop.run(sim, 4, [runloop.Guard()])
    h2 = other.run(4)
    for key in schema.MEASURES:
        if key != "seconds":
            np.testing.assert_array_equal(h1[key], h2[key])
    np.testing.assert_array_equal(sim.heights(), other.heights())


def test_the_guard_listed_first_refuses_a_bad_tap_before_a_recorder_writes_it(sim, tmp_path):
    step = sim.step

    def faulty():
        out = step()
        if sim.k == 2:
            a = sim.heights()
            a[0, 0] += 0.01 * a.sum()           # 1 % more mass: a drift the guard refuses
            sim.set_heights(a, mean_thickness=sim.mean_thickness)
        return out

    sim.step = faulty
    calls = []
    metrics = Metrics(tmp_path / "m.csv")
    with pytest.raises(th.SimulationError, match="^tap k = 2: relative mass drift 0.01 in replica 0"):
        runloop.run(sim, 5, [runloop.Guard(), metrics, Log("a", calls)])
    assert list(read_metrics(tmp_path / "m.csv")["k"]) == [0, 1]        # written at finalize, without tap 2
    assert calls[-1] == ("a", "finalize", 2)                               # finalize despite the failure


def test_stop_rules_name_their_reason(sim):
    rules = runloop.StopRules([runloop.WallTime(1e9), runloop.Saturation("V", window=2, tolerance=10.0)])
    runloop.run(sim, 50, [rules])
    assert rules.reason == "saturation" and sim.k == 4     # two windows of 2 taps, within a factor 10
    assert runloop.stop_rule(lambda s, r: s.k >= 6).stop(sim, None) is None
    assert runloop.stop_rule(lambda s, r: s.k >= 4).stop(sim, None) == "stop"
