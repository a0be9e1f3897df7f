"""The heaplets command: run folders, help, info, movies from snapshots, and interruption:
Ctrl-C / SIGTERM write a checkpoint, `heaplets resume` gives the uninterrupted result."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import numpy as np
import pytest

from taichi_heaplets import cli, schema

from helpers import SignalAt, heaplets, python_child, tiny_scene, write_scene
from taichi_heaplets.recorders import list_snapshots, read_checkpoint, read_metrics
from taichi_heaplets.runner import CHECKPOINT, resume_run, start_run
from taichi_heaplets.scene import load_scene

SCENE = tiny_scene(size=16, taps=8, snapshots_every=3, extra="""
[[record.movie]]
file = "tiny.mp4"
every = 1
[[record.movie]]
file = "tiny.gif"
every = 2
range = [0, 12]
[record.stills]
at = [4, 8]
panel = true
""")


@pytest.fixture
def scene_file(tmp_path):
    return write_scene(tmp_path, SCENE)




def assert_same_run(a: Path, b: Path, movies: bool = True):
    """Two run folders hold the same result: metrics (but the timings), snapshots, the final
    field, the movie frames, the movies and stills."""
    ma, mb = read_metrics(a / "metrics.csv"), read_metrics(b / "metrics.csv")
    assert list(ma) == list(mb)
    for key in ma:
        if key != "seconds":
            np.testing.assert_array_equal(ma[key], mb[key], err_msg=key)
    sa, sb = list_snapshots(a / "snapshots"), list_snapshots(b / "snapshots")
    assert [k for k, _ in sa] == [k for k, _ in sb]
    for (_, pa), (_, pb) in zip(sa, sb):
        np.testing.assert_array_equal(read_checkpoint(pa)[0]["heights"], read_checkpoint(pb)[0]["heights"])
    ca, cb = read_checkpoint(a / CHECKPOINT)[0], read_checkpoint(b / CHECKPOINT)[0]
    assert ca["k"] == cb["k"]
    np.testing.assert_array_equal(ca["heights"], cb["heights"])
    if movies:
        fa = sorted(p.relative_to(a) for p in (a / "frames").rglob("*.npy"))
        assert fa == sorted(p.relative_to(b) for p in (b / "frames").rglob("*.npy"))
        for rel in fa:
            np.testing.assert_array_equal(np.load(a / rel), np.load(b / rel))
        for name in ("tiny.mp4", "tiny.gif", "stills/panel.png", "stills/k0000004.png"):
            assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert not [p for p in b.rglob(".*tmp*")], "temporary files left behind"


# ---------------------------------------------------------------- commands
@pytest.mark.parametrize("name", [name for name, _ in cli.COMMANDS])
def test_each_command_has_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        heaplets(name, "--help")
    assert e.value.code == 0
    assert f"usage: heaplets {name}" in capsys.readouterr().out


def test_top_level_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as e:
        heaplets("--help")
    out = capsys.readouterr().out
    assert e.value.code == 0 and all(name in out for name, _ in cli.COMMANDS)


def test_a_command_is_added_by_one_registry_entry(monkeypatch, capsys):
    mod = types.ModuleType("fake_example")

    def add_parser(sub):
        p = sub.add_parser("example", help="an example command")
        p.add_argument("--size", type=int, default=4)
        p.set_defaults(func=lambda args: print(f"example {args.size}") or 0)
    mod.add_parser = add_parser
    monkeypatch.setitem(sys.modules, "fake_example", mod)
    monkeypatch.setattr(cli, "COMMANDS", [*cli.COMMANDS, ("example", "fake_example")])
    assert heaplets("example", "--size", 9) == 0
    assert "example 9" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["run", "s.toml", "--bogus"], "run: unrecognized arguments: --bogus (see `heaplets run --help`)"),
    (["run", "s.toml", "--taps", "x"], "run: argument --taps: invalid int value: 'x' (see `heaplets run --help`)"),
    (["resume"], "resume: the following arguments are required: RUN_DIR (see `heaplets resume --help`)"),
    (["sweep", "s.toml", "--serial", "--scheduler", "tcp://h:1"],
     "sweep: argument --scheduler: not allowed with argument --serial (see `heaplets sweep --help`)"),
    (["nope"], "argument COMMAND: invalid choice: 'nope' (choose from "
               + ", ".join(repr(n) for n, _ in cli.COMMANDS) + ") (see `heaplets --help`)"),
])
def test_command_line_errors_are_one_line(capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        heaplets(*argv)
    assert e.value.code == 2 and capsys.readouterr().err == f"heaplets: error: {message}\n"


def test_console_script_and_module_entry_point():
    script = Path(sys.executable).with_name("heaplets")
    out = subprocess.run([str(script) if script.exists() else "heaplets", "info", "--json"],
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "ENABLE_TAICHI_HEADER_PRINT": "true"})     # the banner asked for
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)               # stdout holds the JSON alone (Taichi's banner: stderr)
    assert info["taichi"].startswith("1.") and "cpu" in info["archs"] and info["auto picks"] in info["archs"]
    mod = subprocess.run([sys.executable, "-m", "taichi_heaplets", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert mod.returncode == 0 and "usage: heaplets" in mod.stdout


def test_info_prints_versions_and_archs(capsys):
    assert heaplets("info") == 0
    out = capsys.readouterr().out
    for word in ("taichi_heaplets", "taichi", "numpy", "archs", "auto picks", "ffmpeg"):
        assert word in out
    assert f"realisation      {schema.REALISATION}\n" in out        # the draws a run's fields follow


def test_bad_scene_fails_before_any_work(scene_file, tmp_path, capsys):
    scene_file.write_text(scene_file.read_text().replace("fps", "fsp").replace("every = 2", "every = 2\nfsp = 3"))
    out = tmp_path / "never"
    assert heaplets("run", scene_file, "-o", out) == 2
    err = capsys.readouterr().err
    assert "[record.movie[1]] unknown key 'fsp'" in err and "did you mean 'fps'" in err
    assert not out.exists()
    assert heaplets("run", scene_file, "-o", out, "--set", "model.tapping_intensity=-3") == 2
    assert "tapping_intensity (A) = -3 is out of range" in capsys.readouterr().err


# ---------------------------------------------------------------- a run folder
@pytest.mark.ffmpeg
def test_run_writes_one_folder(scene_file, tmp_path, capsys):
    out = tmp_path / "run"
    assert heaplets("run", scene_file, "-o", out, "--taps", 6, "--set", "record.stills.at=[3, 6]") == 0
    assert "completed at tap k = 6" in capsys.readouterr().out
    names = {p.name for p in out.iterdir()}
    assert names == {"scene.toml", "run.json", "run.log", "metrics.csv", "snapshots", "checkpoint.npz", "frames",
                     "tiny.mp4", "tiny.gif", "stills", "metrics.png"}
    as_run = load_scene(out / "scene.toml")
    assert as_run.taps == 6 and as_run.recorders_of("stills")[0].schedule.at == (3, 6)
    status = json.loads((out / "run.json").read_text())
    assert status["status"] == "completed" and status["k"] == 6 and status["backend"]["arch"] in ("x64", "arm64", os.environ.get("TI_ARCH"))
    assert "completed at tap k = 6" in (out / "run.log").read_text()
    assert read_metrics(out / "metrics.csv")["k"].tolist() == list(range(7))
    assert [k for k, _ in list_snapshots(out / "snapshots")] == [0, 3, 6]
    assert sorted(p.name for p in (out / "stills").iterdir()) == ["k0000003.png", "k0000006.png", "panel.png"]
    assert not list(out.rglob(".*tmp*"))


def test_run_refuses_an_occupied_folder_unless_forced(scene_file, tmp_path, capsys):
    out = tmp_path / "run"
    assert heaplets("run", scene_file, "-o", out, "--taps", 1) == 0
    assert heaplets("run", scene_file, "-o", out, "--taps", 1) == 1
    err = capsys.readouterr().err
    assert "already holds a run" in err and "--force" in err and "heaplets resume" in err
    assert heaplets("run", scene_file, "-o", out, "--taps", 2, "--force") == 0
    assert json.loads((out / "run.json").read_text())["k"] == 2
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    assert heaplets("run", scene_file, "-o", other, "--force") == 1
    assert "is not a run folder" in capsys.readouterr().err and (other / "keep.txt").exists()
    assert heaplets("resume", tmp_path / "nowhere") == 1
    assert capsys.readouterr().err == (f"heaplets: error: {tmp_path / 'nowhere'}: no such folder; give a run "
                                       "folder (heaplets run)\n")


@pytest.mark.parametrize("command", ["resume", "movie"])
def test_a_file_or_nothing_where_a_run_folder_goes(tmp_path, capsys, command):
    """resume and movie name what they were given, as plot does: no such folder, or a file
    and the folder it is in."""
    given = tmp_path / "metrics.csv"
    given.write_text("k,V\n")
    extra = ["-o", str(tmp_path / "m.gif")] if command == "movie" else []
    assert heaplets(command, given, *extra) == 1
    assert capsys.readouterr().err == (f"heaplets: error: {given}: a file, not a folder; give a run folder "
                                       f"(heaplets run) (the file is in {tmp_path})\n")
    assert heaplets(command, tmp_path / "nowhere", *extra) == 1
    assert capsys.readouterr().err == (f"heaplets: error: {tmp_path / 'nowhere'}: no such folder; give a run "
                                       "folder (heaplets run)\n")


@pytest.mark.ffmpeg
def test_movie_from_snapshots(scene_file, tmp_path, capsys):
    out = tmp_path / "run"
    assert heaplets("run", scene_file, "-o", out, "--set", "record.snapshots.every=1", "--taps", 4) == 0
    assert heaplets("movie", out, "-o", tmp_path / "again.gif", "--range", 0, 10, "--no-tap-counter") == 0
    assert "(5 frames, from the snapshots)" in capsys.readouterr().out
    from PIL import Image
    with Image.open(tmp_path / "again.gif") as im:
        assert im.n_frames == 5 and im.size[0] % 2 == 0
    assert heaplets("movie", out, "-o", tmp_path / "again.mp4", "--colormap", "magma", "--fps", 4) == 0
    assert (tmp_path / "again.mp4").stat().st_size > 0
    assert heaplets("movie", out, "-o", tmp_path / "relief.gif", "--style", "relief", "--colorbar") == 0
    with Image.open(tmp_path / "relief.gif") as im, Image.open(tmp_path / "again.gif") as flat:
        assert im.n_frames == 5 and im.size[0] > flat.size[0]          # the colour bar widens the frame
    from taichi_heaplets import render
    from taichi_heaplets.commands import movie
    assert movie.SHADINGS == render.SHADINGS
    assert heaplets("movie", out, "-o", tmp_path / "bad.avi") == 2
    assert "'.avi' is not allowed" in capsys.readouterr().err


@pytest.mark.parametrize("options, message", [
    (["--quality", 99], "--quality 99 is out of range; allowed: [1, 10]"),
    (["--quality", 0.5], "--quality 0.5 is out of range; allowed: [1, 10]"),
    (["--fps", 0], "--fps 0 is out of range; allowed: (0, 120]"),
    (["--fps", -1], "--fps -1 is out of range; allowed: (0, 120]"),
    (["--fps", "nan"], "--fps nan is out of range; allowed: (0, 120]"),
    (["--scale", 0], "--scale 0 is out of range; allowed: integers in [1, 64]"),
    (["--replica", -1], "--replica -1 is out of range; allowed: integers in [0, 65536]"),
    (["--range", 3, 3], "--range 3 3 is not allowed; give LO HI, finite, with LO < HI"),
])
def test_movie_options_are_checked_before_any_work(tmp_path, capsys, options, message):
    (tmp_path / "run").mkdir()
    assert heaplets("movie", tmp_path / "run", "-o", tmp_path / "m.gif", *options) == 2     # a bad command line
    assert capsys.readouterr().err == f"heaplets: error: {message}\n"
    assert not (tmp_path / "m.gif").exists()


def test_movie_replica_out_of_the_runs_range(tmp_path, capsys):
    scene = write_scene(tmp_path, tiny_scene(size=8, taps=1, snapshots_every=1))
    assert heaplets("run", scene, "-o", tmp_path / "run", "-q") == 0
    assert heaplets("movie", tmp_path / "run", "-o", tmp_path / "m.gif", "--replica", 1) == 2
    assert capsys.readouterr().err == ("heaplets: error: --replica 1 is out of range; allowed: integers in [0, 0] "
                                       "(the run's replicas)\n")


def test_movie_of_a_sweep_folder_says_what_it_is(tmp_path, capsys):
    folder = tmp_path / "sweep"
    folder.mkdir()
    (folder / "sweep.json").write_text("{}")
    assert heaplets("movie", folder, "-o", tmp_path / "m.gif") == 1
    err = capsys.readouterr().err
    assert err.startswith(f"heaplets: error: {folder} is a sweep folder, whose runs record their metrics only")
    assert not (tmp_path / "m.gif").exists()


def test_movie_range_and_per_frame_exclude_each_other_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        heaplets("movie", tmp_path, "-o", tmp_path / "m.gif", "--range", 0, 5, "--per-frame")
    assert e.value.code == 2
    assert capsys.readouterr().err == ("heaplets: error: movie: argument --per-frame: not allowed with argument "
                                       "--range (see `heaplets movie --help`)\n")


def test_movie_help_states_the_defaults_it_uses(capsys):
    with pytest.raises(SystemExit):
        heaplets("movie", "--help")
    text = " ".join(capsys.readouterr().out.split())
    from taichi_heaplets.commands import movie
    assert (movie.DEFAULT_FPS, movie.DEFAULT_QUALITY) == (10.0, 7.0)
    assert "(default: the scene's first movie's, else 10)" in text and "else 7; a GIF has none)" in text


@pytest.mark.ffmpeg
def test_movie_from_the_kept_frames_of_a_run_without_snapshots(tmp_path, capsys):
    scene = write_scene(tmp_path, tiny_scene(size=16, taps=4, snapshots_every=1, extra="""
        [[record.movie]]
        file = "run.gif"
        every = 1
        fps = 5
        """).replace("[record.snapshots]\nevery = 1\n", ""))
    out = tmp_path / "run"
    assert heaplets("run", scene, "-o", out) == 0
    assert not (out / "snapshots").exists() and len(list((out / "frames" / "run_gif").glob("k*.npy"))) == 5
    capsys.readouterr()
    assert heaplets("movie", out, "-o", tmp_path / "again.gif") == 0
    assert f"(5 frames, from {out / 'frames' / 'run_gif'})" in capsys.readouterr().out
    assert (tmp_path / "again.gif").read_bytes() == (out / "run.gif").read_bytes()      # the same movie
    assert heaplets("movie", out, "-o", tmp_path / "gray.gif", "--colormap", "gray", "--no-tap-counter",
                    "--fps", 20) == 0
    from PIL import Image
    with Image.open(tmp_path / "gray.gif") as im:
        assert im.n_frames == 5 and im.info["duration"] == 50
    # replica 0 of a run of one lattice is what its frames hold
    assert heaplets("movie", out, "-o", tmp_path / "zero.gif", "--replica", 0) == 0
    assert (tmp_path / "zero.gif").read_bytes() == (out / "run.gif").read_bytes()
    for option in (["--range", 0, 9], ["--per-frame"], ["--colorbar"], ["--style", "relief"]):
        assert heaplets("movie", out, "-o", tmp_path / "no.gif", *option) == 1
        err = capsys.readouterr().err
        assert err.startswith(f"heaplets: error: {out} has no snapshots, and its movie frames") and \
            f"{option[0] if option[0] != '--style' else '--style relief'} cannot apply to them" in err and \
            err.count("\n") == 1
    assert not (tmp_path / "no.gif").exists()
    shutil.rmtree(out / "frames")
    assert heaplets("movie", out, "-o", tmp_path / "no.gif") == 1
    assert "no snapshots and no kept movie frames" in capsys.readouterr().err


# ---------------------------------------------------------------- interruption
@pytest.mark.ffmpeg
def test_ctrl_c_writes_a_checkpoint_and_resume_gives_the_same_result(scene_file, tmp_path, capsys):
    scene = load_scene(scene_file)
    whole = start_run(scene, tmp_path / "whole")
    assert whole.status == "completed" and whole.k == 8

    before = signal.getsignal(signal.SIGINT)        # the default, or SIG_IGN in a background job
    cut = start_run(scene, tmp_path / "cut", extra_recorders=[SignalAt(5)])
    assert (cut.status, cut.k, cut.exit_code) == ("interrupted", 5, 128 + signal.SIGINT)
    assert read_checkpoint(tmp_path / "cut" / CHECKPOINT)[0]["k"] == 5
    assert json.loads((tmp_path / "cut" / "run.json").read_text())["status"] == "interrupted"
    assert signal.getsignal(signal.SIGINT) is before                            # handlers restored
    assert (tmp_path / "cut" / "tiny.mp4").is_file()                            # the movie so far

    status = (tmp_path / "cut" / "run.json").read_text()
    assert heaplets("resume", tmp_path / "cut", "--taps", 3) == 2           # a total below the tap reached
    assert ("--taps 3: the run has reached k = 5, and the taps are a new total (not the taps to add); give "
            "5 or more") in capsys.readouterr().err
    assert (tmp_path / "cut" / "run.json").read_text() == status
    assert heaplets("resume", tmp_path / "cut", "-q") == 0
    assert "completed at tap k = 8 (3 taps" in capsys.readouterr().out
    assert_same_run(tmp_path / "whole", tmp_path / "cut")
    assert heaplets("resume", tmp_path / "cut") == 0                            # nothing left to do
    assert "nothing to do" in capsys.readouterr().err
    assert heaplets("resume", tmp_path / "cut", "--taps", 8) == 0               # the same total: the same
    assert "nothing to do" in capsys.readouterr().err
    assert heaplets("resume", tmp_path / "cut", "--taps", 3) == 2               # ended at 8: 9 goes on
    assert "give 9 or more" in capsys.readouterr().err


def test_a_run_interrupted_before_its_first_checkpoint_says_it_has_none(scene_file, tmp_path, capsys):
    """A Ctrl-C before the first tap's checkpoint: the report says there is none yet, and
    the resume begins the run again."""
    from taichi_heaplets import commands
    from taichi_heaplets.runner import RunResult
    folder = tmp_path / "early"
    assert heaplets("run", scene_file, "-o", folder, "--taps", 1, "-q") == 0
    (folder / CHECKPOINT).unlink()
    capsys.readouterr()
    assert commands.report(RunResult(folder, "interrupted", "interrupted", 0, 0, 0.1, signum=signal.SIGINT)) == 130
    assert capsys.readouterr().out.splitlines()[1] == (
        f"no checkpoint yet (the run begins again from its initial state); continue with: heaplets resume {folder}")


def abort_while_encoding(monkeypatch, checkpoint: Path, signals: int) -> list:
    """Make the movie's encoding send this process ``signals`` SIGINTs (the last one a second
    Ctrl-C, which aborts), and note the checkpoint's tap at that moment (None: none yet)."""
    from taichi_heaplets import render
    found = []

    def encode(*args, **kwargs):
        monkeypatch.undo()                  # the resumed run encodes for real
        found.append(read_checkpoint(checkpoint)[0]["k"] if checkpoint.exists() else None)
        for _ in range(signals):
            os.kill(os.getpid(), signal.SIGINT)
        raise AssertionError("the second signal did not abort the run")

    monkeypatch.setattr(render, "write_movie", encode)
    return found


@pytest.mark.ffmpeg
@pytest.mark.parametrize("first_at, signals", [(5, 1), (None, 2)])
def test_the_checkpoint_is_written_before_the_movie_so_a_second_ctrl_c_loses_nothing(scene_file, tmp_path, capsys,
                                                                                 monkeypatch, first_at, signals):
    """A first Ctrl-C at tap 5 (or none: every tap done), then a second one while the movie
    is encoded: the checkpoint of the last tap is on disk by then, and the resumed run
    gives the uninterrupted run's files, its movie included."""
    scene = load_scene(scene_file)
    start_run(scene, tmp_path / "whole")
    found = abort_while_encoding(monkeypatch, tmp_path / "cut" / CHECKPOINT, signals)
    with pytest.raises(KeyboardInterrupt):
        start_run(scene, tmp_path / "cut", extra_recorders=[SignalAt(first_at)] if first_at else [])
    k = first_at or 8
    assert found == [k]
    assert json.loads((tmp_path / "cut" / "run.json").read_text())["reason"] == "aborted"
    assert not (tmp_path / "cut" / "tiny.mp4").exists()
    capsys.readouterr()
    assert heaplets("resume", tmp_path / "cut", "-q") == 0
    assert f"completed at tap k = 8 ({8 - k} taps" in capsys.readouterr().out
    assert_same_run(tmp_path / "whole", tmp_path / "cut")


@pytest.mark.ffmpeg
def test_a_second_ctrl_c_says_how_the_run_goes_on(scene_file, tmp_path, capsys, monkeypatch):
    """`heaplets run` stopped by a second Ctrl-C (here while its movie is encoded) exits 130
    and says the command that goes on, which does."""
    out = tmp_path / "cut"
    abort_while_encoding(monkeypatch, out / CHECKPOINT, 2)
    capsys.readouterr()
    assert heaplets("run", scene_file, "-o", out, "-q") == 130
    assert capsys.readouterr().err.splitlines()[-1] == (
        f"heaplets: aborted (run.json says interrupted at k = 8); continue with: heaplets resume {out}, "
        "from the newest state on disk")
    assert heaplets("resume", out, "-q") == 0
    assert "completed at tap k = 8 (0 taps" in capsys.readouterr().out


def test_a_run_force_stopped_before_it_replaced_the_folder_does_not_point_at_the_earlier_run(scene_file, tmp_path,
                                                                                            capsys, monkeypatch):
    """A Ctrl-C before `run --force` has replaced its folder leaves the earlier run's run.json
    (here one aborted itself): the message gives no resume of that other run."""
    from taichi_heaplets import runner
    out = tmp_path / "r"
    assert heaplets("run", scene_file, "-o", out, "--taps", 2, "-q") == 0
    dead = subprocess.Popen([sys.executable, "-c", "pass"])       # the earlier run's process, ended
    dead.wait()
    status = json.loads((out / "run.json").read_text())
    status.update(status="interrupted", reason="aborted", pid=dead.pid)
    (out / "run.json").write_text(json.dumps(status))

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "preflight", stopped)
    capsys.readouterr()
    assert heaplets("run", scene_file, "-o", out, "--force", "-q") == 130
    assert capsys.readouterr().err.splitlines()[-1] == "heaplets: aborted"
    assert heaplets("resume", out, "-q") == 130            # the folder's own run: resume again
    assert capsys.readouterr().err.splitlines()[-1] == (
        f"heaplets: aborted (run.json says interrupted at k = 2); continue with: heaplets resume {out}, from the "
        "newest state on disk")


def test_a_signal_while_the_kernels_load_is_held_and_then_acted_on(scene_file, tmp_path, capsys, monkeypatch):
    """Taichi 1.7.4 swallows a KeyboardInterrupt raised while it defines a kernel (a bare
    except:); cli.load_kernels holds SIGINT and SIGTERM over the import and acts on them
    after it: here an import that, as Taichi's does, swallows what its signal raises."""
    real = cli.importlib.import_module
    loaded = []

    def swallowing(signum):
        def load(name):
            if name != cli.KERNEL_MODULES[0]:
                return real(name)
            try:
                os.kill(os.getpid(), signum)
                time.sleep(0.05)            # the handler runs in here
            except:                         # noqa: E722 (Taichi's)
                pass
            loaded.append(name)
        return load

    monkeypatch.setattr(cli.importlib, "import_module", swallowing(signal.SIGINT))
    with pytest.raises(KeyboardInterrupt):
        cli.load_kernels()
    assert heaplets("run", scene_file, "-o", tmp_path / "never", "-q") == 130
    assert capsys.readouterr().err.splitlines()[-1] == "heaplets: aborted"
    assert not (tmp_path / "never").exists()
    got = []                # (the signal, and whether the import had ended when the handler ran)
    before = signal.signal(signal.SIGTERM, lambda signum, frame: got.append((signum, len(loaded))))
    try:
        loaded.clear()
        monkeypatch.setattr(cli.importlib, "import_module", swallowing(signal.SIGTERM))
        cli.load_kernels()
        assert got == [(signal.SIGTERM, 1)]     # the handler that was there, once the import is in
    finally:
        signal.signal(signal.SIGTERM, before)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.ffmpeg
def test_a_signal_during_the_last_tap_leaves_a_completed_run_that_still_exits_128_plus_signal(scene_file, tmp_path):
    done = start_run(load_scene(scene_file), tmp_path / "late", extra_recorders=[SignalAt(8, signal.SIGTERM)])
    assert (done.status, done.k, done.signum, done.exit_code) == ("completed", 8, signal.SIGTERM,
                                                                  128 + signal.SIGTERM)
    assert json.loads((tmp_path / "late" / "run.json").read_text())["status"] == "completed"


@pytest.mark.ffmpeg
def test_killed_run_resumes_from_its_last_snapshot(scene_file, tmp_path):
    scene = load_scene(scene_file)
    start_run(scene, tmp_path / "whole")
    start_run(scene, tmp_path / "cut", extra_recorders=[SignalAt(5, signal.SIGTERM)])
    # as if killed at once after tap 5: no checkpoint, run.json still says running (by a dead process)
    (tmp_path / "cut" / CHECKPOINT).unlink()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    status = json.loads((tmp_path / "cut" / "run.json").read_text())
    status.update(status="running", pid=dead.pid)
    (tmp_path / "cut" / "run.json").write_text(json.dumps(status))
    result = resume_run(tmp_path / "cut")
    assert result.status == "completed" and result.taps == 8 - 3     # from the snapshot at k = 3
    assert_same_run(tmp_path / "whole", tmp_path / "cut")


@pytest.mark.ffmpeg
def test_sigterm_to_the_command_then_resume(tmp_path):
    """A real `heaplets run` process gets SIGTERM part-way, exits with 128 + 15 after
    writing a checkpoint; `heaplets resume` then matches an uninterrupted run."""
    scene = tmp_path / "long.toml"
    scene.write_text(textwrap.dedent(SCENE).replace("taps = 8", "taps = 100000").replace("every = 3", "every = 5"))
    cut = tmp_path / "cut"
    proc = subprocess.Popen([sys.executable, "-m", "taichi_heaplets", "run", str(scene), "-o", str(cut), "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if (cut / "metrics.csv").is_file() and len((cut / "metrics.csv").read_text().splitlines()) > 4:
                break
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, stderr
    assert "interrupted at tap k" in stdout and "heaplets resume" in stdout
    k = read_checkpoint(cut / CHECKPOINT)[0]["k"]
    assert k >= 4 and json.loads((cut / "run.json").read_text())["status"] == "interrupted"
    assert not list(cut.rglob(".*tmp*"))

    assert heaplets("resume", cut, "--taps", k + 3, "-q") == 0
    assert heaplets("run", scene, "-o", tmp_path / "whole", "--taps", k + 3, "-q") == 0
    assert_same_run(tmp_path / "whole", cut)


def test_a_resume_warns_of_unreached_recorders_only_when_it_changes_the_taps(tmp_path, capsys):
    scene = write_scene(tmp_path, tiny_scene(8, 3, 1, extra="[record.stills]\nat = [2, 50]\n"))
    assert heaplets("run", scene, "-o", tmp_path / "run", "--set", "run.wall_time=1e-6", "-q") == 0
    assert "at = [50] lies beyond the run's last tap (run.taps = 3)" in capsys.readouterr().err
    assert heaplets("resume", tmp_path / "run", "--set", "run.wall_time=1000", "-q") == 0
    out = capsys.readouterr()
    assert "completed at tap k = 3" in out.out and "lies beyond" not in out.err
    assert heaplets("resume", tmp_path / "run", "--taps", "4", "-q") == 0
    assert "at = [50] lies beyond the run's last tap (run.taps = 4)" in capsys.readouterr().err
    assert heaplets("resume", tmp_path / "run", "--taps", "4") == 0     # nothing left to do: says only that
    err = capsys.readouterr().err
    assert "nothing to do" in err and "lies beyond" not in err
    # a resume it refuses says why, and only that
    assert heaplets("resume", tmp_path / "run", "--taps", "5", "--set", "lattice.size=16", "-q") == 2
    err = capsys.readouterr().err
    assert "a resumed run keeps the [model], [lattice] and [initial] tables" in err and "lies beyond" not in err


def test_a_resume_goes_on_with_the_solver_it_is_given_and_refuses_another_seed(scene_file, tmp_path, capsys):
    """--set solver.KEY changes the relaxation from the checkpoint on (the taps after it
    are those of a run that changed its solver there); --set run.seed is refused, as the
    model is (the checkpoint holds the draws); the refusals are the command line's: 2."""
    import numpy as np
    assert heaplets("run", scene_file, "-o", tmp_path / "r", "--taps", 2, "-q") == 0
    assert heaplets("resume", tmp_path / "r", "--taps", 4, "--set", 'solver.scheme="explicit"', "-q") == 0
    assert load_scene(tmp_path / "r" / "scene.toml").solver.scheme == "explicit"
    scene = load_scene(scene_file)
    scene.init_backend()
    sim, kept = scene.build_simulation(), scene.build_simulation()
    sim.run(2)
    kept.run(2)
    sim.solver = sim.solver.replace(scheme="explicit")
    later, unchanged = sim.run(2), kept.run(2)
    got = read_metrics(tmp_path / "r" / "metrics.csv")
    np.testing.assert_array_equal(got["iterations"][-2:], later["iterations"])
    np.testing.assert_array_equal(got["V"][-2:], later["V"])
    assert not np.array_equal(got["V"][-2:], unchanged["V"])            # not the rkl1 run's taps
    before = (tmp_path / "r" / "scene.toml").read_text()
    kept = ("a resumed run keeps the [model], [lattice] and [initial] tables, the seed and the precision it "
            "started with")
    for given, named in (("run.seed=77", "run.seed"), ("run={seed = 5, taps = 5}", "run"),
                         ("backend.precision=f64", "backend.precision")):
        assert heaplets("resume", tmp_path / "r", "--taps", 5, "--set", given) == 2
        assert f"--set {named}: {kept}" in capsys.readouterr().err
    assert heaplets("resume", tmp_path / "r", "--taps", 5, "--set", "run.tapz=5") == 2
    assert "unknown key 'tapz'" in capsys.readouterr().err
    assert heaplets("resume", tmp_path / "r", "--taps", 5, "--set", "solver.dt_safety=5") == 2
    assert capsys.readouterr().err == (f"heaplets: error: {tmp_path / 'r' / 'scene.toml'}: override "
                                       "'solver.dt_safety': [solver] dt_safety = 5 is out of range; allowed: (0, 3]\n")
    assert (tmp_path / "r" / "scene.toml").read_text() == before


def test_stop_rules_end_a_run_and_resume_goes_on(scene_file, tmp_path, capsys):
    scene = load_scene(scene_file, {"run.wall_time": 1e-6, "run.taps": 6})
    result = start_run(scene, tmp_path / "run")
    assert (result.status, result.reason, result.k, result.exit_code) == ("stopped", "wall_time", 1, 0)
    assert heaplets("resume", tmp_path / "run", "--set", "run.wall_time=1000", "-q") == 0
    assert "completed at tap k = 6 (5 taps" in capsys.readouterr().out
    assert load_scene(tmp_path / "run" / "scene.toml").wall_time == 1000
    assert heaplets("resume", tmp_path / "run", "--set", "run.taps=7", "-q") == 0      # as --taps 7
    assert "completed at tap k = 7 (1 tap in" in capsys.readouterr().out
    flat = load_scene(scene_file, {"run.saturation": {"window": 1, "tolerance": 10.0}, "run.taps": 6})
    result = start_run(flat, tmp_path / "flat")
    assert (result.status, result.reason, result.k) == ("stopped", "saturation", 2)
    assert heaplets("resume", tmp_path / "flat") == 0                 # saturated: nothing to do
    assert "nothing to do" in capsys.readouterr().err
    before = (tmp_path / "flat" / "scene.toml").read_text()
    assert heaplets("resume", tmp_path / "flat", "--set", "model.tapping_intensity=3", "--taps", 5) == 2
    assert ("--set model.tapping_intensity: a resumed run keeps the [model], [lattice] and [initial] tables, "
            "the seed and the precision it started with" in capsys.readouterr().err)
    assert heaplets("resume", tmp_path / "flat", "--set", "lattice.size=24", "--taps", 5) == 2
    assert "--set lattice.size: a resumed run keeps" in capsys.readouterr().err
    assert (tmp_path / "flat" / "scene.toml").read_text() == before
    assert json.loads((tmp_path / "flat" / "run.json").read_text())["status"] == "stopped"
    size = load_scene(tmp_path / "flat" / "scene.toml").shape[0]          # the same value again is no change
    assert heaplets("resume", tmp_path / "flat", "--set", f"lattice.size={size}", "--taps", 3, "-q") == 0


# ---------------------------------------------------------------- packaging
DISTRIBUTION_OF = {"PIL": "pillow", "imageio_ffmpeg": "imageio-ffmpeg", "distributed": "dask", "dask": "dask"}


def _third_party_imports() -> set[str]:
    """The top-level modules outside the standard library that the package imports."""
    import ast
    found = set()
    for path in (Path(cli.__file__).parent).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                found.update(a.name.split(".")[0] for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                found.add(node.module.split(".")[0])
    stdlib = sys.stdlib_module_names | {"tomllib"}      # tomllib: Python 3.11's, imported there only
    return {m for m in found if m not in stdlib and m not in ("taichi_heaplets", "__future__")}


def test_the_declared_dependencies_are_what_the_package_imports():
    import re

    from taichi_heaplets.scene import tomllib
    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]

    def names(reqs):
        return {re.match(r"[A-Za-z0-9_.-]+", r).group(0).lower().replace("_", "-") for r in reqs}
    required = names(project["dependencies"])
    extras = {k: names(v) for k, v in project["optional-dependencies"].items()}
    imported = {DISTRIBUTION_OF.get(m, m).lower().replace("_", "-") for m in _third_party_imports()}
    optional = set().union(*(extras[k] for k in ("bench", "dist", "parquet")))
    assert imported - required - optional == set()              # nothing imported that is not declared
    assert required - imported == set()                         # nothing declared that is never imported
    assert extras["parquet"] == {"pyarrow"} and "pyarrow" in imported and "pillow" in required
    assert "imageio" not in required and any(r.startswith("tomli") and "python_version < '3.11'" in r
                                             for r in project["dependencies"])


def test_movie_of_a_run_whose_initial_file_has_gone(tmp_path, capsys):
    np.save(tmp_path / "start.npy", np.full((8, 8), 2.0))
    scene = write_scene(tmp_path, tiny_scene(size=8, taps=2, snapshots_every=1,
                                             extra='[initial]\nkind = "file"\npath = "start.npy"\n'))
    assert heaplets("run", scene, "-o", tmp_path / "run", "-q") == 0
    (tmp_path / "start.npy").unlink()
    assert heaplets("movie", tmp_path / "run", "-o", tmp_path / "m.gif") == 0
    assert "(3 frames, from the snapshots)" in capsys.readouterr().out


@pytest.mark.parametrize("damage", ["truncate", "empty", "flip"])
def test_movie_names_a_damaged_snapshot(scene_file, tmp_path, capsys, damage):
    out = tmp_path / "run"
    assert heaplets("run", scene_file, "-o", out, "--taps", 3, "-q") == 0
    snap = list_snapshots(out / "snapshots")[-1][1]
    data = snap.read_bytes()
    if damage == "flip":                        # a byte of the heights (the frames' entry) changed
        import zipfile
        with zipfile.ZipFile(snap) as z:
            info = z.getinfo("heights.npy")
        at = info.header_offset + 30 + len(info.filename) + info.compress_size // 2
        data = data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]
    snap.write_bytes({"truncate": data[: len(data) // 2], "empty": b""}.get(damage, data))
    capsys.readouterr()
    assert heaplets("movie", out, "-o", tmp_path / "m.gif") == 1
    err = capsys.readouterr().err
    assert err.startswith(f"heaplets: error: {snap}: not a readable checkpoint") and err.count("\n") == 1
    assert not (tmp_path / "m.gif").exists()


# ---------------------------------------------------------------- the README
README = Path(__file__).parents[1] / "README.md"


def test_the_readme_table_lists_every_command_with_all_its_flags():
    rows = {}
    for line in README.read_text(encoding="utf-8").splitlines():
        if line.startswith("| `heaplets "):
            usage = line.split("`")[1]
            rows[usage.split()[1]] = usage
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, __import__("argparse")._SubParsersAction))
    assert set(rows) == {name for name, _ in cli.COMMANDS}
    import re
    for name, p in sub.choices.items():
        written = set(re.findall(r"--?[a-z][a-z-]*", rows[name]))
        missing = sorted(max(a.option_strings, key=len) for a in p._actions
                         if a.option_strings and a.dest != "help" and not written & set(a.option_strings))
        assert missing == [], f"README's row of heaplets {name} lacks {missing}"


def test_the_readme_error_example_is_what_the_command_prints(tmp_path, capsys, monkeypatch):
    text = README.read_text(encoding="utf-8")
    example = text[text.index("`heaplets: error: demo.toml: "):].split("`")[1]
    scene = tmp_path / "demo.toml"
    scene.write_text((Path(__file__).parents[1] / "assets" / "scenes" / "demo.toml").read_text()
                     .replace("fps = 12", "fsp = 12"))
    monkeypatch.chdir(tmp_path)
    assert heaplets("run", "demo.toml", "-o", tmp_path / "never") == 2
    err = capsys.readouterr().err
    assert err.startswith(example.removesuffix("...")) and not (tmp_path / "never").exists()
    assert "`run.guard`" in text and "checkpoint_every" in text
    assert "the same metrics (but for the `seconds` column" in text


def test_run_shows_the_movies_encoding_with_its_progress_bar_and_not_with_quiet(tmp_path, scene_file, capfd):
    assert heaplets("run", scene_file, "-o", tmp_path / "shown", "--progress") == 0
    err = capfd.readouterr().err
    assert "encoding tiny.mp4" in err and "9/9" in err and "encoding tiny.gif" in err and "5/5" in err
    assert heaplets("run", scene_file, "-o", tmp_path / "quiet", "-q") == 0
    assert "encoding" not in capfd.readouterr().err
    assert_same_run(tmp_path / "shown", tmp_path / "quiet")


def test_a_run_lists_only_the_outputs_it_wrote(tmp_path):
    """Stills due only past the run's last tap leave their folder empty: the run's status
    does not list it; what was written, it lists."""
    scene = load_scene(write_scene(tmp_path, tiny_scene(size=16, taps=3, snapshots_every=1,
                                                        extra="[record.stills]\nat = [10, 20]\n")), warn=False)
    result = start_run(scene, tmp_path / "run")
    status = json.loads((tmp_path / "run" / "run.json").read_text())
    assert status["outputs"] == result.outputs
    assert str(tmp_path / "run" / "stills") not in result.outputs
    assert {str(tmp_path / "run" / "metrics.csv"), str(tmp_path / "run" / "snapshots")} <= set(result.outputs)
    assert all(Path(o).exists() for o in result.outputs)


def test_a_run_without_ffmpeg_lists_the_gif_it_wrote(tmp_path, monkeypatch):
    """An MP4 falls back to a GIF where no ffmpeg is found: the run lists the GIF."""
    from taichi_heaplets import render
    monkeypatch.setattr(render, "ffmpeg_exe", lambda: None)
    scene = load_scene(write_scene(tmp_path, tiny_scene(size=16, taps=2, snapshots_every=1,
                                                        extra="[record.movie]\nfile = \"m.mp4\"\nevery = 1\n")))
    result = start_run(scene, tmp_path / "run")
    assert (tmp_path / "run" / "m.gif").is_file() and not (tmp_path / "run" / "m.mp4").exists()
    assert str(tmp_path / "run" / "m.gif") in result.outputs


def test_a_runs_warnings_reach_the_console_and_run_log(scene_file, tmp_path, capsys):
    """RelaxationWarning (and the simulation's other warnings) under `heaplets run`: the
    first three of a class on the console, every one in run.log."""
    assert heaplets("run", scene_file, "-o", tmp_path / "r", "--taps", 5, "--set", "solver.max_iterations=3",
                    "-q") == 0
    err = capsys.readouterr().err
    said = [line for line in err.splitlines() if "RelaxationWarning: relaxation stopped at max_iterations = 3" in line]
    assert len(said) == 3 and said[-1].endswith("(any later ones go to run.log only)")
    logged = (tmp_path / "r" / "run.log").read_text()
    assert logged.count("RelaxationWarning: relaxation stopped at max_iterations = 3") == 6      # k = 0 .. 5


def test_a_listing_cut_short_by_its_reader_ends_quietly():
    """`heaplets sweep SWEEP --list | head -1`: stdout holds the listing alone (no Taichi
    banner), and a pipe closed by its reader ends the command with the status of SIGPIPE,
    no traceback or error line."""
    import subprocess
    import sys
    sweep = Path(__file__).resolve().parents[1] / "assets" / "sweeps" / "fig4.toml"
    command = [sys.executable, "-m", "taichi_heaplets", "sweep", str(sweep), "--list"]
    listed = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert listed.returncode == 0 and listed.stdout.splitlines()[0].startswith("A2_s1_"), listed.stdout[:200]
    child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    child.stdout.close()                            # before the command has written a line
    err = child.stderr.read()
    assert child.wait(timeout=120) == 141
    assert "Error" not in err and "heaplets: error" not in err, err


def test_a_script_that_set_up_no_logging_still_sees_a_runs_warnings(scene_file, tmp_path):
    """start_run from a script with no logging: the first three warnings of a class are
    shown as Python shows warnings, and every one is in run.log."""
    code = ("from taichi_heaplets.runner import start_run; from taichi_heaplets.scene import load_scene; "
            f"start_run(load_scene({str(scene_file)!r}, {{'solver.max_iterations': 3, 'run.taps': 4}}), "
            f"{str(tmp_path / 'r')!r})")
    err = python_child(code).stderr
    assert err.count("RelaxationWarning: relaxation stopped at max_iterations = 3") == 3, err
    assert (tmp_path / "r" / "run.log").read_text().count("RelaxationWarning: relaxation stopped") == 5


def test_a_broken_pipe_of_the_commands_own_is_an_error_not_a_closed_stdout(monkeypatch, capfd):
    """A BrokenPipeError from a pipe other than stdout (a child process that died) is an
    error with its message and status 1; only a stdout whose reader has gone ends quietly."""
    from taichi_heaplets import cli
    from taichi_heaplets.commands import info

    def broken(args):
        raise BrokenPipeError(32, "Broken pipe: the encoder's input")
    monkeypatch.setattr(info, "main", broken)
    assert not cli.stdout_closed()
    assert cli.main(["info"]) == 1
    err = capfd.readouterr().err
    assert "heaplets: error: [Errno 32] Broken pipe: the encoder's input" in err, err
    monkeypatch.setattr(sys, "stdout", None)         # started with stdout closed: nothing was printed to it
    assert not cli.stdout_closed()
