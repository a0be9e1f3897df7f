"""Faults and damage: every one ends in one clear `heaplets: error:` line, and nothing that was
good is damaged. Damaged checkpoints and snapshots, a full disk, memory, a killed run, two
resumes at once, errors found before any work, a damaged run.json, the API's messages."""
from __future__ import annotations

import errno
import fcntl
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

import taichi_heaplets as th
from helpers import SignalAt, heaplets, python_child, tiny_scene, write_scene
from taichi_heaplets import backend, memory, schema
from taichi_heaplets.recorders import read_checkpoint, read_metrics
from taichi_heaplets.recorders.files import write_npz
from taichi_heaplets.recorders.snapshots import CheckpointError, TimedCheckpoints
from taichi_heaplets.runner import CHECKPOINT, FRAMES, resume_run, start_run
from taichi_heaplets.scene import load_scene

REPO = Path(__file__).resolve().parents[1]
SCENE = tiny_scene(size=16, taps=8, snapshots_every=3)




@pytest.fixture
def scene_file(tmp_path):
    return write_scene(tmp_path, SCENE)


@pytest.fixture
def whole(scene_file, tmp_path):
    """The run never interrupted."""
    start_run(load_scene(scene_file), tmp_path / "whole")
    return tmp_path / "whole"


@pytest.fixture
def cut(scene_file, tmp_path):
    """A run interrupted at k = 5: snapshots at 0 and 3, checkpoint.npz at 5."""
    result = start_run(load_scene(scene_file), tmp_path / "cut", extra_recorders=[SignalAt(5)])
    assert (result.status, result.k) == ("interrupted", 5)
    return tmp_path / "cut"


def same_result(a: Path, b: Path) -> None:
    ma, mb = read_metrics(a / "metrics.csv"), read_metrics(b / "metrics.csv")
    for key in ma:
        if key != "seconds":
            np.testing.assert_array_equal(ma[key], mb[key], err_msg=key)
    ca, cb = read_checkpoint(a / CHECKPOINT)[0], read_checkpoint(b / CHECKPOINT)[0]
    assert ca["k"] == cb["k"]
    np.testing.assert_array_equal(ca["heights"], cb["heights"])


def one_error_line(err: str) -> str:
    assert err.startswith("heaplets: error: ") and err.endswith("\n"), err
    lines = [line for line in err.splitlines() if not line.startswith("[Taichi]")]
    assert len([line for line in lines if line.startswith("heaplets: error:")]) == 1 and "Traceback" not in err, err
    return lines[-1]


# ---------------------------------------------------------------- damaged checkpoints
def damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    else:                                   # one bit flipped in the middle (the heights' entry)
        b = bytearray(data)
        b[len(b) // 2] ^= 0x10
        path.write_bytes(bytes(b))


@pytest.mark.parametrize("how", ["truncated", "empty", "bitflip"])
def test_damaged_checkpoint_is_read_as_an_error_naming_it(tmp_path, how):
    path = tmp_path / "c.npz"
    write_npz(path, heights=np.arange(4096, dtype=np.float32).reshape(1, 64, 64), k=np.int64(3),
              seeds=np.zeros(1, np.int64), state_json=np.array("{}"))
    assert read_checkpoint(path)[0]["k"] == 3
    damage(path, how)
    with pytest.raises(CheckpointError) as e:
        read_checkpoint(path)
    assert str(e.value).startswith(f"{path}: not a readable checkpoint (")
    if how == "empty":
        assert str(e.value) == f"{path}: not a readable checkpoint (the file is empty)"


@pytest.mark.parametrize("how", ["truncated", "empty", "bitflip"])
def test_resume_passes_over_a_damaged_checkpoint_to_the_newest_snapshot(cut, whole, how, capsys):
    damage(cut / CHECKPOINT, how)
    assert heaplets("resume", cut) == 0
    err = capsys.readouterr().err
    assert f"{cut / CHECKPOINT}: not a readable checkpoint" in err and "resuming from snapshots/k0000003.npz" in err
    logged = (cut / "run.log").read_text()
    assert "resuming scene tiny at tap k = 3 from snapshots/k0000003.npz" in logged
    assert logged.count(f"{cut / CHECKPOINT}: not a readable checkpoint") == 1     # said in run.log as well, once
    assert json.loads((cut / "run.json").read_text())["status"] == "completed"
    same_result(whole, cut)


def test_a_resume_says_what_it_passed_over_even_where_run_log_cannot_be_opened(cut, capsys):
    damage(cut / CHECKPOINT, "empty")
    (cut / "run.log").unlink()
    (cut / "run.log").mkdir()               # run.log cannot be opened: the segment cannot begin
    assert heaplets("resume", cut) == 1
    err = capsys.readouterr().err
    assert f"{cut / CHECKPOINT}: not a readable checkpoint (the file is empty); resuming from snapshots/k0000003.npz" \
        " instead" in err and "run.log" in err.splitlines()[-1], err


def test_plot_and_movie_of_a_run_killed_before_its_first_output_say_so(scene_file, tmp_path, capsys):
    """A run folder with run.json and scene.toml alone (killed while it compiled): plot and
    movie say that the run has written nothing yet, not that its scene records nothing."""
    folder = tmp_path / "early"
    folder.mkdir()
    (folder / "scene.toml").write_text(load_scene(scene_file).to_toml())
    (folder / "run.json").write_text('{"status": "running", "k": 0}')
    assert heaplets("plot", folder) == 1
    assert one_error_line(capsys.readouterr().err) == (
        f"heaplets: error: {folder}: the run has written no metrics table yet (run.json says running at k = 0); "
        "`heaplets resume` goes on with it")
    assert heaplets("movie", folder, "-o", tmp_path / "m.gif") == 1
    assert one_error_line(capsys.readouterr().err) == (
        f"heaplets: error: {folder}: no snapshots and no kept movie frames yet to make a movie from (run.json says "
        "running at k = 0); `heaplets resume` goes on with the run")


def test_a_run_stopped_by_saturation_is_told_how_to_go_on(tmp_path, capsys):
    """A run that saturation stopped: resume says that --taps needs the rule moved too
    (run.saturation.after), and with it the run goes on to the new total."""
    scene = write_scene(tmp_path, tiny_scene(size=16, taps=200, snapshots_every=100)
                        + "[run.saturation]\nwindow = 2\ntolerance = 0.5\n")
    out = tmp_path / "sat"
    assert heaplets("run", scene, "-o", out, "-q") == 0
    k = json.loads((out / "run.json").read_text())["k"]
    assert json.loads((out / "run.json").read_text())["reason"] == "saturation" and k < 20
    capsys.readouterr()
    assert heaplets("resume", out) == 0
    assert (f"nothing to do: the run is stopped at k = {k}; give --taps N to continue further, with --set "
            "run.saturation.after=N") in capsys.readouterr().err
    assert heaplets("resume", out, "--taps", k + 5) == 0
    assert (f"stopped by saturation at k = {k}, and its rule stops it again at the next tap; --set "
            f"run.saturation.after={k + 5} lets it run to k = {k + 5}") in capsys.readouterr().err
    assert json.loads((out / "run.json").read_text())["k"] == k + 1
    assert heaplets("resume", out, "--taps", k + 6, "--set", f"run.saturation.after={k + 6}") == 0
    assert json.loads((out / "run.json").read_text())["k"] == k + 6
    assert read_metrics(out / "metrics.csv")["k"].tolist() == list(range(k + 7))


def test_a_metrics_table_cut_short_from_outside_is_named_by_plot_and_resume(cut, capsys):
    """A metrics.csv damaged from outside (cut in the middle of a row): plot and resume say
    which line, in one error line; the resume carries no damage or gap into the table."""
    path = cut / "metrics.csv"
    lines = path.read_text().splitlines()
    cut_text = "\n".join(lines[:3]) + "\n" + lines[3][:5]
    path.write_text(cut_text)
    for command in (("plot", cut), ("resume", cut)):
        assert heaplets(*command) == 1
        assert one_error_line(capsys.readouterr().err) == (
            f"heaplets: error: {path}: line 4 is damaged: it has 2 cells where the header has "
            f"{len(lines[0].split(','))}; restore the file (or remove it, and its rows are lost)")
    assert path.read_text() == cut_text
    bad = lines[:3] + [",".join(c if i != lines[0].split(",").index("iterations") else "1.5"
                                for i, c in enumerate(lines[3].split(",")))]
    path.write_text("\n".join(bad) + "\n")                      # an integer column holding 1.5
    assert heaplets("plot", cut) == 1
    assert "line 4 is damaged: it holds a cell that is not a number of its column's kind" in capsys.readouterr().err


def test_a_resume_of_a_run_started_by_another_realisation_warns_once_and_records_it(cut, capsys):
    """A run folder of 0.3.0, whose hops took the library's cos and sin: the resume says from
    which tap on the draws are this version's, and run.json keeps both; a later resume is
    of this realisation and says nothing of it."""
    status = json.loads((cut / "run.json").read_text())
    assert status["realisation"] == schema.REALISATION
    del status["realisation"]
    (cut / "run.json").write_text(json.dumps({**status, "version": "0.3.0"}))
    assert heaplets("resume", cut, "-q") == 0
    err = capsys.readouterr().err
    assert (f"{cut} was started by taichi_heaplets 0.3.0, which draws another realisation: the taps from k = 6 on "
            f"follow this version's draws (realisation {schema.REALISATION}), not those an uninterrupted run of "
            f"0.3.0 takes") in err
    status = json.loads((cut / "run.json").read_text())
    assert (status["realisation"], status["realisation_before"], status["status"]) == (
        schema.REALISATION, "version 0.3.0 to k = 5", "completed")
    assert heaplets("resume", cut, "--taps", "9", "-q") == 0
    assert "realisation" not in capsys.readouterr().err
    assert json.loads((cut / "run.json").read_text())["realisation_before"] == "version 0.3.0 to k = 5"


def test_a_resume_of_another_realisation_from_the_start_or_refused_records_no_mixture(scene_file, tmp_path, capsys):
    """Interrupted before its first checkpoint, a run of 0.3.0 resumes from the start: all
    of it is this version's, so nothing is said of it. A resume refused (a model change
    from a checkpoint) leaves run.json as it was."""
    def as_03(folder):
        status = json.loads((folder / "run.json").read_text())
        status.pop("realisation")
        (folder / "run.json").write_text(json.dumps({**status, "version": "0.3.0"}))

    early = tmp_path / "early"
    assert heaplets("run", scene_file, "-o", early, "--set", "run.taps=0", "-q") == 0
    for p in [early / CHECKPOINT, *(early / "snapshots").glob("*.npz")]:
        p.unlink()
    as_03(early)
    assert heaplets("resume", early, "--taps", "4", "-q") == 0
    assert "realisation" not in capsys.readouterr().err
    status = json.loads((early / "run.json").read_text())
    assert status["realisation"] == schema.REALISATION and "realisation_before" not in status

    later = tmp_path / "later"
    assert heaplets("run", scene_file, "-o", later, "--set", "run.taps=2", "-q") == 0
    as_03(later)
    before = (later / "run.json").read_bytes()
    assert heaplets("resume", later, "--taps", "4", "--set", "model.tapping_intensity=3.0", "-q") == 2
    capsys.readouterr()
    assert (later / "run.json").read_bytes() == before


def test_resume_refuses_when_nothing_is_readable_and_changes_nothing(cut, capsys):
    damage(cut / CHECKPOINT, "truncated")
    damage(cut / "snapshots" / "k0000003.npz", "bitflip")
    damage(cut / "snapshots" / "k0000000.npz", "empty")
    before = {p: p.read_bytes() for p in cut.rglob("*") if p.is_file()}
    assert heaplets("resume", cut) == 1
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"heaplets: error: {cut}: no readable checkpoint or snapshot to resume from: ")
    for name in (CHECKPOINT, "snapshots/k0000003.npz", "snapshots/k0000000.npz"):
        assert f"{cut / name}: not a readable checkpoint" in line
    assert {p: p.read_bytes() for p in cut.rglob("*") if p.is_file()} == before     # run.json as it was too
    assert json.loads((cut / "run.json").read_text())["status"] == "interrupted"


# ---------------------------------------------------------------- a full disk
def full_disk_from(k_first: int, monkeypatch, text_too: bool = False):
    """Every .npz (and with ``text_too`` every text) write from tap ``k_first`` on fails with ENOSPC."""
    savez = np.savez_compressed
    state = {"full": False}

    def savez_full(f, **arrays):
        if "k" in arrays and int(arrays["k"]) >= k_first:
            state["full"] = True
        if state["full"]:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return savez(f, **arrays)
    monkeypatch.setattr(np, "savez_compressed", savez_full)
    if text_too:
        write_text = Path.write_text

        def write_text_full(self, *args, **kwargs):
            if state["full"]:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return write_text(self, *args, **kwargs)
        monkeypatch.setattr(Path, "write_text", write_text_full)


def test_a_full_disk_records_the_failure_and_says_how_to_resume(scene_file, whole, tmp_path, monkeypatch, capsys):
    out = tmp_path / "full"
    full_disk_from(6, monkeypatch)
    assert heaplets("run", scene_file, "-o", out) == 1
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"heaplets: error: {out}: no space left on device while writing {out / 'snapshots' / 'k0000006.npz'}; "
                    f"the run stopped at tap k = 6; free some space, then continue it with `heaplets resume {out}`, "
                    "which goes on from tap 3, the last state on disk")
    status = json.loads((out / "run.json").read_text())
    assert (status["status"], status["reason"], status["failed_at_k"]) == ("failed", "disk_full", 6)
    assert "No space left on device" in status["error"]
    assert not list(out.rglob(".*tmp*")) and not (out / "snapshots" / "k0000006.npz").exists()
    monkeypatch.undo()
    assert heaplets("resume", out) == 0
    assert "resuming scene tiny at tap k = 3 from snapshots/k0000003.npz" in (out / "run.log").read_text()
    status = json.loads((out / "run.json").read_text())
    assert status["status"] == "completed" and "error" not in status
    same_result(whole, out)


def test_a_disk_too_full_for_run_json_says_so(scene_file, tmp_path, monkeypatch, capsys):
    out = tmp_path / "full"
    full_disk_from(6, monkeypatch, text_too=True)
    assert heaplets("run", scene_file, "-o", out) == 1
    line = one_error_line(capsys.readouterr().err)
    assert "the run stopped at tap k = 6 (run.json could not be updated: No space left on device)" in line
    assert line.endswith(f"free some space, then continue it with `heaplets resume {out}`, which goes on from "
                         "tap 3, the last state on disk")
    assert json.loads((out / "run.json").read_text())["status"] == "running"      # the old file, whole
    monkeypatch.undo()
    assert heaplets("resume", out) == 0         # no live process holds the folder: it goes on


def test_a_movie_the_full_disk_stopped_is_a_disk_full_failure(scene_file, tmp_path, monkeypatch, capsys):
    from taichi_heaplets import render
    scene_file.write_text(scene_file.read_text() + '\n[[record.movie]]\nfile = "m.gif"\nevery = 2\n')
    out = tmp_path / "m"

    def no_room(path, *args, **kwargs):
        raise render.MovieError(f"{path}: ffmpeg failed (exit status 1: No space left on device); the movie was "
                                "not written")
    monkeypatch.setattr(render, "write_movie", no_room)
    assert heaplets("run", scene_file, "-o", out) == 1
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"heaplets: error: {out}: no space left on device ({out / 'm.gif'}: ffmpeg failed (exit status 1: "
                    "No space left on device); the movie was not written); the run stopped at tap k = 8; free some "
                    f"space, then continue it with `heaplets resume {out}`")
    status = json.loads((out / "run.json").read_text())
    assert (status["status"], status["reason"]) == ("failed", "disk_full")


# ---------------------------------------------------------------- memory
def ndarray_bytes(sim) -> int:
    """The bytes of every ndarray a Simulation holds (in attributes, or in tuples, lists,
    dicts and the package's objects that hold them, as its relaxation)."""
    seen, total = set(), 0

    def walk(value):
        nonlocal total
        if isinstance(value, (tuple, list)):
            for v in value:
                walk(v)
        elif isinstance(value, dict):
            for v in value.values():
                walk(v)
        elif type(value).__name__.endswith("Ndarray") and id(value) not in seen:
            seen.add(id(value))
            total += value.to_numpy().nbytes
        elif type(value).__module__.startswith("taichi_heaplets") and hasattr(value, "__dict__") \
                and id(value) not in seen:
            seen.add(id(value))
            walk(vars(value))

    for value in vars(sim).values():
        walk(value)
    return total


@pytest.mark.parametrize("precision", ["f32", "f64"])
@pytest.mark.parametrize("shape, replicas, model", [
    ((32, 48), None, {}), ((15, 20), 3, {}), ((32, 32), None, {"screening": 0.0}),
    ((16, 24), 2, {"peak_rule": "window"}), ((20, 16), None, {"peak_rule": "ascent"}),
    ((32, 48), None, {"scheme": "rkl2"}), ((15, 20), 3, {"scheme": "rkl2"}), ((32, 48), None, {"scheme": "rkl1"}),
])
def test_the_estimate_counts_the_device_fields_a_simulation_allocates(precision, shape, replicas, model):
    scheme = model.pop("scheme", "explicit")
    m = th.ModelParams(tapping_intensity=12.0, **model)
    sim = th.Simulation(shape, [m] * replicas if replicas else m, th.SolverParams(scheme=scheme), seed=1)
    sim.step()
    R = replicas or 1
    est = memory.device_bytes(shape, R, precision, m, sim.plan.lanes, scheme)
    actual = ndarray_bytes(sim)
    assert actual <= est <= actual + 256 * R


@pytest.mark.skipif(os.environ.get("TI_ARCH", "cpu") not in ("cpu", "x64", "arm64"),
                    reason="the fields are on a GPU: the message gives the figures apart")
def test_a_scene_larger_than_memory_is_refused_before_any_folder(scene_file, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(memory, "available_host", lambda: 24 * 2 ** 30)
    out = tmp_path / "big"
    assert heaplets("run", scene_file, "-o", out, "--set", "lattice.size=32768") == 1
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"heaplets: error: {scene_file}: lattice.size = 32768 x 32768 (f32) needs about 44 GiB of device "
                    "memory (the fields, on the CPU: host memory) and 24.1 GiB of host working memory, 68.1 GiB in "
                    "all; this machine has 24 GiB available (MemAvailable); use a smaller lattice.size (or fewer "
                    "replicas), or give --allow-large to run anyway")
    assert not out.exists()


def test_allow_large_overrides_the_refusal(scene_file, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(memory, "available_host", lambda: 2 ** 20)
    assert heaplets("run", scene_file, "-o", tmp_path / "r", "--taps", 2) == 1
    assert "needs about" in capsys.readouterr().err and not (tmp_path / "r").exists()
    assert heaplets("run", scene_file, "-o", tmp_path / "r", "--taps", 2, "--allow-large") == 0
    assert heaplets("resume", tmp_path / "r", "--taps", 3) == 1
    assert "needs about" in capsys.readouterr().err
    assert json.loads((tmp_path / "r" / "run.json").read_text())["k"] == 2
    assert heaplets("resume", tmp_path / "r", "--taps", 3, "--allow-large") == 0
    assert json.loads((tmp_path / "r" / "run.json").read_text())["k"] == 3


def test_running_out_of_memory_anyway_is_one_error_line(scene_file, tmp_path, monkeypatch, capsys):
    def no_memory(self):
        raise RuntimeError("[host_memory_pool.cpp:allocate_raw_memory@62] Virtual memory allocation (4294967296 B) "
                           "failed.")
    monkeypatch.setattr(th.Simulation, "_allocate", no_memory)
    out = tmp_path / "r"
    assert heaplets("run", scene_file, "-o", out, "--allow-large") == 1
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"heaplets: error: {out}: out of memory (RuntimeError: [host_memory_pool.cpp:")
    assert line.endswith(f"continue it with `heaplets resume {out}` where there is more")
    status = json.loads((out / "run.json").read_text())
    assert (status["status"], status["reason"]) == ("failed", "out_of_memory")


def test_on_a_cuda_gpu_both_figures_are_held_against_their_memories(scene_file, monkeypatch):
    scene = load_scene(scene_file, {"lattice.size": 8192})
    gpu = backend.Backend(arch="cuda", precision="f32", threads=None, requested="cuda")
    monkeypatch.setattr(memory, "available_host", lambda: 64 * 2 ** 30)
    monkeypatch.setattr(memory, "available_device", lambda be: (2 * 2 ** 30, "the CUDA device's total"))
    with pytest.raises(memory.MemoryRefused) as e:
        memory.check(scene, gpu)
    assert "needs about 2.81 GiB of device memory (cuda: 2 GiB available, the CUDA device's total) and " \
           "1.56 GiB of host memory (64 GiB available, MemAvailable)" in str(e.value)
    monkeypatch.setattr(memory, "available_device", lambda be: (4 * 2 ** 30, "the CUDA device's total"))
    assert memory.check(scene, gpu).device == memory.device_bytes((8192, 8192), 1, "f32", scene.models[0], 0)


def test_a_cgroup_memory_limit_counts_when_it_leaves_less(monkeypatch):
    files = {"/sys/fs/cgroup/memory.max": 2 ** 30, "/sys/fs/cgroup/memory.current": 2 ** 28}
    monkeypatch.setattr(memory, "_read_int", files.get)
    assert memory.host_memory() == (3 * 2 ** 28, "the cgroup memory limit")
    files["/sys/fs/cgroup/memory.max"] = None            # "max": no limit
    assert memory.host_memory()[1] == "MemAvailable"


# ---------------------------------------------------------------- a killed run
def test_timed_checkpoints_follow_the_clock(tmp_path):
    now = [0.0]
    sim = th.Simulation((8, 8), th.ModelParams(tapping_intensity=12.0), seed=2)
    rec = TimedCheckpoints(tmp_path / CHECKPOINT, 10.0, clock=lambda: now[0])
    rec.initialize(sim)
    sim.step()
    assert not rec.due(sim.k) and not (tmp_path / CHECKPOINT).exists()
    now[0] = 10.0
    assert rec.due(sim.k)
    rec.handle(sim, None)
    assert read_checkpoint(tmp_path / CHECKPOINT)[0]["k"] == 1 and not rec.due(2)
    with pytest.raises(ValueError, match=r"checkpoint_every = 0 is out of range; allowed: seconds > 0"):
        TimedCheckpoints(tmp_path / CHECKPOINT, 0)


def kill_9_at(k: int, scene_file: Path, folder: Path) -> None:
    """Run the scene into ``folder`` in a child process that SIGKILLs itself at tap k."""
    code = textwrap.dedent(f"""
        import os, signal
        from taichi_heaplets.runner import start_run
        from taichi_heaplets.scene import load_scene

        class KillAt:
            def initialize(self, sim): pass
            def due(self, k): return k == {k}
            def handle(self, sim, record): os.kill(os.getpid(), signal.SIGKILL)
            def finalize(self, sim): pass
        start_run(load_scene({str(scene_file)!r}), {str(folder)!r}, extra_recorders=[KillAt()])
        """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == -signal.SIGKILL, out.stderr


def test_kill_9_loses_at_most_the_checkpoint_interval(scene_file, whole, tmp_path):
    scene_file.write_text(scene_file.read_text().replace("every = 3", "every = 100")
                          .replace("progress = false", "progress = false\ncheckpoint_every = 1e-9"))
    killed = tmp_path / "killed"
    kill_9_at(6, scene_file, killed)
    assert json.loads((killed / "run.json").read_text())["status"] == "running"
    assert read_checkpoint(killed / CHECKPOINT)[0]["k"] == 5          # the tap before the kill
    result = resume_run(killed)
    assert result.status == "completed" and result.taps == 3
    assert "resuming scene tiny at tap k = 5 from checkpoint.npz" in (killed / "run.log").read_text()
    same_result(whole, killed)


def test_kill_9_keeps_the_table_of_metrics_png_up_to_the_checkpoint(tmp_path):
    """A scene with stills and no [record.metrics]: metrics.png's own table (in frames/) is
    written before every checkpoint as metrics.csv is, so a run killed and resumed draws
    every tap, as the run never interrupted does."""
    text = tiny_scene(size=16, taps=8, snapshots_every=100).replace("[record.metrics]\nevery = 1\n",
                                                                   "[record.stills]\nat = [8]\n")
    scene_file = write_scene(tmp_path, text.replace("progress = false", "progress = false\ncheckpoint_every = 1e-9"))
    start_run(load_scene(scene_file), tmp_path / "whole")
    killed = tmp_path / "killed"
    kill_9_at(6, scene_file, killed)
    assert read_checkpoint(killed / CHECKPOINT)[0]["k"] == 5
    assert read_metrics(killed / FRAMES / "metrics.csv")["k"].tolist() == list(range(6))   # on disk at the kill
    assert resume_run(killed).status == "completed"
    a, b = read_metrics(tmp_path / "whole" / FRAMES / "metrics.csv"), read_metrics(killed / FRAMES / "metrics.csv")
    assert b["k"].tolist() == list(range(9))
    for key in a:
        if key != "seconds":
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_a_resume_removes_stray_temporary_files(cut):
    stray = [cut / ".metrics.tmp4242.csv", cut / "snapshots" / ".k0000006.tmp4242.npz", cut / ".run.tmp7.json"]
    kept = [cut / "notes.txt", cut / ".hidden", cut / "snapshots" / "tmp.npz"]
    for p in stray + kept:
        p.write_text("x")
    assert resume_run(cut).status == "completed"
    assert not any(p.exists() for p in stray) and all(p.exists() for p in kept)
    assert not list(cut.rglob(".*tmp*"))
    assert "removed snapshots/.k0000006.tmp4242.npz, left by an interrupted write" in (cut / "run.log").read_text()


# ---------------------------------------------------------------- two processes on one folder
def test_a_folder_locked_by_another_process_is_refused(cut, capsys):
    before = (cut / "run.json").read_bytes()
    fd = os.open(cut, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert heaplets("resume", cut) == 1
        line = one_error_line(capsys.readouterr().err)
        assert line.startswith(f"heaplets: error: {cut} is in use by another heaplets process")
        assert heaplets("run", cut / "scene.toml", "-o", cut, "--force") == 1
        assert "is in use by another heaplets process" in capsys.readouterr().err
        assert heaplets("run", cut / "scene.toml", "-o", cut) == 1        # not "already holds a run"
        line = one_error_line(capsys.readouterr().err)
        assert line.startswith(f"heaplets: error: {cut} is in use by another heaplets process")
    finally:
        os.close(fd)
    assert (cut / "run.json").read_bytes() == before and (cut / CHECKPOINT).exists()
    assert resume_run(cut).status == "completed"


def test_two_resumes_started_together_one_runs_one_is_refused(scene_file, tmp_path):
    scene_file.write_text(scene_file.read_text().replace("taps = 8", "taps = 1000000"))
    cut = tmp_path / "cut"
    start_run(load_scene(scene_file), cut, extra_recorders=[SignalAt(2)])
    cmd = [sys.executable, "-m", "taichi_heaplets", "resume", str(cut), "-q"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        deadline = time.monotonic() + 120
        while all(p.poll() is None for p in procs) and time.monotonic() < deadline:
            time.sleep(0.1)
        done = [p for p in procs if p.poll() is not None]
        assert len(done) == 1, "both resumes are running"
        loser, winner = done[0], next(p for p in procs if p is not done[0])
        assert loser.returncode == 1
        assert f"heaplets: error: {cut} is in use by another heaplets process" in loser.stderr.read()
        while json.loads((cut / "run.json").read_text()).get("pid") != winner.pid and winner.poll() is None:
            time.sleep(0.1)         # until it runs (its Ctrl-C handler is in place)
        winner.send_signal(signal.SIGINT)
        assert winner.wait(timeout=60) == 128 + signal.SIGINT
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert json.loads((cut / "run.json").read_text())["status"] == "interrupted"


# ---------------------------------------------------------------- found before any folder is made
def test_a_bad_ti_arch_leaves_no_folder(scene_file, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TI_ARCH", "tpu")
    assert heaplets("run", scene_file, "-o", tmp_path / "r") == 1
    assert one_error_line(capsys.readouterr().err).startswith("heaplets: error: TI_ARCH = 'tpu' is not a Taichi arch")
    assert not (tmp_path / "r").exists()


@pytest.mark.skipif("cuda" in backend.available_archs(), reason="a CUDA device is present")
def test_a_named_arch_that_is_absent_is_an_error_before_any_folder(scene_file, tmp_path, capsys):
    for arch in ("cuda", "gpu"):
        assert heaplets("run", scene_file, "-o", tmp_path / "r", "--arch", arch) == 1
        line = one_error_line(capsys.readouterr().err)
        assert line.startswith(f"heaplets: error: arch = {arch!r} is not available on this machine: no CUDA device")
        assert line.endswith("use arch = 'auto' to run on what there is")
        assert not (tmp_path / "r").exists()
    was = backend.current()
    with pytest.raises(backend.ArchUnavailable, match="arch = 'cuda' is not available"):
        th.init(arch="cuda")
    assert th.init(arch="cpu", precision="f32") is was           # Taichi was not touched


@pytest.mark.skipif("cuda" in backend.available_archs(), reason="a CUDA device is present")
def test_taichi_falling_back_from_a_named_arch_is_an_error_and_auto_says_it_takes_the_cpu():
    code = textwrap.dedent("""
        import logging, taichi_heaplets as th
        from taichi_heaplets import backend
        logging.basicConfig(level=logging.WARNING, format="%(message)s")
        backend.available_archs = lambda: ["cpu", "vulkan"]      # a loader, but no device Taichi can start
        try:
            th.init("vulkan")
        except backend.ArchUnavailable as e:
            print("REFUSED", e)
        b = th.init("auto")
        print("AUTO", b.arch, b.fallback)
        th.init("auto", precision="f64")         # started again (a serial sweep's next run): said once
        """)
    out = python_child(code, env={k: v for k, v in os.environ.items() if k != "TI_ARCH"}, timeout=120)
    assert "REFUSED arch = 'vulkan' is not available on this machine: Taichi could not start it and would run " \
           "on x64" in out.stdout or "on arm64" in out.stdout
    assert "AUTO x64 no CUDA GPU found" in out.stdout or "AUTO arm64 no CUDA GPU found" in out.stdout
    assert "arch = 'auto' runs on the CPU (" in out.stderr and "): no CUDA GPU found" in out.stderr
    assert out.stderr.count("arch = 'auto' runs on the CPU (") == 1


def test_an_initial_file_with_too_many_grains_leaves_no_folder(scene_file, tmp_path, capsys):
    np.save(tmp_path / "heavy.npy", np.full((16, 16), 5e6, dtype=np.float32))
    scene_file.write_text(scene_file.read_text() + '\n[initial]\nkind = "file"\npath = "heavy.npy"\n')
    assert heaplets("run", scene_file, "-o", tmp_path / "r") == 2
    line = one_error_line(capsys.readouterr().err)
    assert line == (f"heaplets: error: {scene_file}: [initial] path = {str(tmp_path / 'heavy.npy')!r} holds 1.28e+09 "
                    "grains in one replica; allowed: at most 1.074e+09 (2**30, the range of the exact fixed-point "
                    "scatter)")
    assert not (tmp_path / "r").exists()


def test_a_random_initial_state_too_heavy_for_the_scatter_is_refused(scene_file, tmp_path, capsys):
    assert heaplets("run", scene_file, "-o", tmp_path / "r", "--set", "lattice.size=[21000, 21000]",
                    "--allow-large") == 2
    assert "[lattice] size = 21000 x 21000: the random initial state (mean 2.5 per site) holds about 1.102e+09 " \
           "grains in one replica; allowed: at most 1.074e+09" in one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------- run.json
@pytest.mark.parametrize("text", ["", "{\"status\": \"interr", "[1, 2]"])
def test_a_damaged_run_json_is_an_error_naming_it(cut, scene_file, text, capsys):
    (cut / "run.json").write_text(text)
    assert heaplets("resume", cut) == 1
    line = one_error_line(capsys.readouterr().err)
    assert line.startswith(f"heaplets: error: {cut / 'run.json'}: not a readable run status (")
    assert line.endswith("replace the run with `heaplets run --force`")
    assert heaplets("run", scene_file, "-o", cut) == 1
    assert f"{cut / 'run.json'}: not a readable run status" in capsys.readouterr().err
    assert heaplets("run", scene_file, "-o", cut, "--force", "--taps", 2) == 0
    assert json.loads((cut / "run.json").read_text())["status"] == "completed"


# ---------------------------------------------------------------- the API names the parameter
@pytest.mark.parametrize("args, kwargs, message", [
    (((8, 8), None), {}, "model = None is not allowed; give a ModelParams or a non-empty list of them"),
    (((8, 8), "A"), {}, "model = 'A' is not allowed; give a ModelParams or a non-empty list of them"),
    (((8, 8), th.ModelParams(tapping_intensity=1.0)), {"seed": "a"},
     "seed = 'a' is not allowed; give an integer in [0, 2**32) or a list of them"),
    (((8, 8), th.ModelParams(tapping_intensity=1.0)), {"seed": [1, 2.5]},
     "seed = [1, 2.5] is not allowed; give an integer in [0, 2**32) or a list of them"),
])
def test_simulation_arguments_are_named(args, kwargs, message):
    with pytest.raises(ValueError) as e:
        th.Simulation(*args, **kwargs)
    assert str(e.value).startswith(message)


def test_from_state_names_what_is_missing_or_wrong():
    with pytest.raises(ValueError) as e:
        th.Simulation.from_state({"heights": 1})
    assert str(e.value) == ("state is missing 'k', 'seeds', 'models', 'solver', 'batched'; a state holds heights, "
                            "k, seeds, models, solver, batched (from Simulation.state() or read_checkpoint)")
    good = th.Simulation((8, 8), th.ModelParams(tapping_intensity=12.0), seed=3).state()
    for change, message in [({"heights": np.zeros((8, 8))}, "state['heights'] has shape (8, 8); it must be (R, N, M)"),
                            ({"models": [{"tapping_intensity": 1.0, "colour": 2}]}, "state['models'] or state['solver']: "),
                            ({"seeds": np.array([1, 2])}, "state['seeds'] = array([1, 2]) must hold one integer per replica"),
                            ({"models": []}, "state['models'] has 0 entries for 1 replicas"),
                            ({"k": -5}, "state['k'] = -5 is out of range; allowed: integers in [0, inf)"),
                            ({"k": "abc"}, "state['k'] must be an integer, got 'abc'")]:
        with pytest.raises(ValueError) as e:
            th.Simulation.from_state({**good, **change})
        assert str(e.value).startswith(message)
    np.testing.assert_array_equal(th.Simulation.from_state(good).heights(), good["heights"][0])
    other = "f64" if good["precision"] == "f32" else "f32"
    with pytest.warns(UserWarning) as said:
        th.Simulation.from_state({**good, "precision": other})
    assert [str(w.message) for w in said] == [
        f"the state is in {other} and the backend in {good['precision']}: its heights are converted, and the taps "
        f"from k = 1 on are not those of a run in {other} (th.init(precision={other!r}) continues it as it was)"]


def test_run_checks_its_recorders_progress_and_stop_before_any_tap(tmp_path):
    from taichi_heaplets.recorders import Metrics
    sim = th.Simulation((8, 8), th.ModelParams(tapping_intensity=12.0), seed=3)
    before = sim.heights()
    metrics = Metrics(tmp_path / "m.csv")
    for kwargs, message in [
            ({"recorders": [metrics, 42]}, "recorders[1] = 42 is not a recorder: it has none of the run loop's hooks "
                                           "(initialize, due, handle, stop, end, finalize)"),
            ({"recorders": metrics}, f"recorders must be a list of recorders, got {metrics!r}; give [Metrics(...)]"),
            ({"recorders": 5}, "recorders must be a list of recorders, got 5"),
            ({"stop": 3}, "stop must be a function stop(sim, record) -> bool, got 3"),
            ({"progress": 3}, "progress must have update(record) and close(), or be a recorder; got 3")]:
        with pytest.raises(ValueError) as e:
            sim.run(2, **kwargs)
        assert str(e.value) == message
    assert sim.k == 0 and not (tmp_path / "m.csv").exists()
    np.testing.assert_array_equal(sim.heights(), before)


def test_resume_from_a_checkpoint_needs_no_initial_file(tmp_path):
    """A run started from an initial .npy resumes from its checkpoint after the file has
    been moved away, and gives the run never interrupted (the file is needed only for a
    run with no checkpoint, which then says so)."""
    rng = np.random.default_rng(3)
    np.save(tmp_path / "start.npy", rng.uniform(0, 5, (16, 16)).astype(np.float32))
    text = ('[lattice]\nsize = 16\n[model]\ntapping_intensity = 9.0\n[run]\nseed = 2\ntaps = 6\n'
            '[initial]\nkind = "file"\npath = "start.npy"\n[record.metrics]\nevery = 1\n')
    scene = tmp_path / "scene.toml"
    scene.write_text(text)
    assert heaplets("run", scene, "-o", tmp_path / "whole") == 0
    assert heaplets("run", scene, "-o", tmp_path / "cut", "--taps", "3") == 0
    assert heaplets("run", scene, "-o", tmp_path / "fresh", "--taps", "3") == 0
    (tmp_path / "fresh" / CHECKPOINT).unlink()          # a resume from the start, which needs the file
    (tmp_path / "start.npy").rename(tmp_path / "moved.npy")
    assert heaplets("resume", tmp_path / "cut", "--taps", "6") == 0
    a, b = read_metrics(tmp_path / "whole" / "metrics.csv"), read_metrics(tmp_path / "cut" / "metrics.csv")
    np.testing.assert_array_equal(a["V"], b["V"])
    np.testing.assert_array_equal(a["iterations"], b["iterations"])
    assert heaplets("resume", tmp_path / "fresh", "--taps", "6") == 1       # from the start: the file is gone
    assert heaplets("resume", tmp_path / "fresh", "--taps", "6", "--set",
                    f'initial.path="{tmp_path / "moved.npy"}"') == 0       # and --set says where it went
    np.testing.assert_array_equal(read_metrics(tmp_path / "fresh" / "metrics.csv")["V"], a["V"])


# ---------------------------------------------------------------- folders a kill left behind
def test_a_folder_left_by_a_run_killed_as_it_began_is_taken_by_the_same_run(scene_file, whole, tmp_path, capsys):
    """A kill between making the folder and writing run.json leaves the run's scene.toml (or
    its temporary file) alone: resume says to start that run again, and the same run takes
    the folder. A folder holding a scene.toml of the user's is never taken."""
    from taichi_heaplets.scene import load_scene as load
    early = tmp_path / "early"
    early.mkdir()
    (early / "scene.toml").write_text(load(scene_file).to_toml())
    (early / ".scene.tmp4242.toml").write_text("half")
    assert heaplets("resume", early) == 1
    assert one_error_line(capsys.readouterr().err) == (
        f"heaplets: error: {early} is not a run folder (no run.json) (it holds only a scene.toml, as a run stopped "
        "as it began leaves it: the same `heaplets run` starts that run again)")
    (early / "scene.toml").unlink()             # killed in the middle of writing it
    assert heaplets("resume", early) == 1
    assert one_error_line(capsys.readouterr().err).endswith(
        "(it holds only a scene.toml half-written, as a run stopped as it began leaves it: the same `heaplets run` "
        "starts that run again)")
    assert heaplets("run", scene_file, "-o", early, "-q") == 0
    same_result(whole, early)
    assert not (early / ".scene.tmp4242.toml").exists()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "scene.toml").write_text("# my notes\n" + scene_file.read_text())
    for extra in ((), ("--force",)):
        assert heaplets("run", mine / "scene.toml", "-o", mine, "-q", *extra) == 1
        assert one_error_line(capsys.readouterr().err) == (f"heaplets: error: {mine} exists and is not a run "
                                                           "folder; choose another output folder")
    assert (mine / "scene.toml").read_text().startswith("# my notes")
    (mine / "scene.toml").unlink()
    (mine / ".notes.tmp2.bak").write_text("mine")           # a temporary file of the user's, not of a start
    assert heaplets("run", scene_file, "-o", mine, "-q") == 1 and (mine / ".notes.tmp2.bak").exists()


def test_a_replacement_stopped_part_way_never_claims_the_run_it_replaced(cut, scene_file, whole, monkeypatch, capsys):
    """run --force marks run.json "replacing" before it deletes anything: a kill in the middle
    leaves a folder that resume refuses, and that run --force takes again."""
    import shutil as _shutil
    from taichi_heaplets import runner

    def killed(path, *args, **kwargs):
        raise KeyboardInterrupt             # stands for the kill, after run.json was marked
    monkeypatch.setattr(_shutil, "rmtree", killed)
    with pytest.raises(KeyboardInterrupt):
        start_run(load_scene(scene_file), cut, force=True)
    assert json.loads((cut / "run.json").read_text()) == {"status": runner.REPLACING}
    assert (cut / "snapshots").is_dir()                       # half cleared
    monkeypatch.undo()
    assert heaplets("resume", cut) == 1
    assert one_error_line(capsys.readouterr().err) == (
        f"heaplets: error: {cut}: its run was being replaced (heaplets run --force) when that stopped, and its "
        "files are gone in part; start the new run again with `heaplets run --force`")
    assert heaplets("run", scene_file, "-o", cut, "-q") == 1
    assert one_error_line(capsys.readouterr().err) == (
        f"heaplets: error: {cut}: a replacement of its run (heaplets run --force) stopped part way, and its files "
        "are gone in part; give --force again to replace it")
    assert heaplets("run", scene_file, "-o", cut, "-q", "--force") == 0
    same_result(whole, cut)


def test_a_killed_run_is_told_from_a_running_one(cut, scene_file, capsys):
    """A run.json that says running on this host, whose process has gone: the refusal says
    that the run was stopped without ending; while its process lives, or where it ran on
    another host, it says only what run.json says."""
    import socket
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    status = json.loads((cut / "run.json").read_text())
    for pid, host, said in ((int(gone.stdout), socket.gethostname(), f"its run.json says running at k = 5, but its "
                             f"process {int(gone.stdout)} has gone: it was stopped without ending"),
                            (os.getpid(), socket.gethostname(), "running at k = 5"),
                            (int(gone.stdout), "elsewhere", "running at k = 5")):
        (cut / "run.json").write_text(json.dumps({**status, "status": "running", "pid": pid, "host": host}))
        assert heaplets("run", scene_file, "-o", cut) == 1
        assert one_error_line(capsys.readouterr().err) == (
            f"heaplets: error: {cut} already holds a run ({said}); choose another output folder, replace it with "
            f"--force, or continue it with `heaplets resume {cut}`")


def test_the_commands_it_suggests_are_quoted_for_the_shell(scene_file, tmp_path, capsys):
    out = tmp_path / "dir with spaces" / "run ö 1"
    assert heaplets("run", scene_file, "-o", out, "-q", "--taps", 1) == 0
    capsys.readouterr()
    assert heaplets("run", scene_file, "-o", out, "-q") == 1
    assert one_error_line(capsys.readouterr().err).endswith(f"continue it with `heaplets resume '{out}'`")


def test_a_folder_that_cannot_be_made_is_one_error_line(scene_file, tmp_path, monkeypatch, capsys):
    def refused(self, *args, **kwargs):
        raise PermissionError(errno.EPERM, "Operation not permitted", str(self))
    monkeypatch.setattr(Path, "mkdir", refused)
    out = tmp_path / "ro" / "run"
    assert heaplets("run", scene_file, "-o", out) == 1
    assert one_error_line(capsys.readouterr().err) == (
        f"heaplets: error: {out}: cannot make the run folder there: Operation not permitted ({out.parent}); choose "
        "another output folder")


def test_a_folder_name_too_long_is_said_once_and_leaves_no_folder_behind(scene_file, tmp_path, capsys):
    """A name past the file system's limit (a long scene name makes the default run folder's):
    the error names the folder once, and the folders made above it on the way are removed."""
    out = tmp_path / "runs" / "deeper" / ("a" * 300)
    assert heaplets("run", scene_file, "-o", out) == 1
    assert one_error_line(capsys.readouterr().err) == (
        f"heaplets: error: {out}: cannot make the run folder there: File name too long; choose another output folder")
    assert not (tmp_path / "runs").exists()
    (tmp_path / "keep").mkdir()         # reached through '..': a folder that was there stays
    through = tmp_path / "new" / ".." / "keep" / ("a" * 300)
    assert heaplets("run", scene_file, "-o", through) == 1
    capsys.readouterr()
    assert (tmp_path / "keep").is_dir() and not (tmp_path / "new").exists()


def test_run_json_takes_every_checkpoints_tap(scene_file, tmp_path):
    """Checkpoints come every checkpoint_every seconds, and run.json's k takes each (snapshots'
    taps at most every STATUS_EVERY seconds): here a checkpoint at every tap, so when tap k's
    recorders run, run.json says k - 1."""
    scene_file.write_text(scene_file.read_text().replace("every = 3", "every = 100")
                          .replace("progress = false", "progress = false\ncheckpoint_every = 1e-9"))
    out, seen = tmp_path / "run", []

    class ReadStatus:
        def due(self, k):
            return True

        def handle(self, sim, record):
            seen.append((sim.k, json.loads((out / "run.json").read_text())["k"]))
    start_run(load_scene(scene_file), out, extra_recorders=[ReadStatus()])
    assert seen[1:] == [(k, k - 1) for k in range(2, 9)]
