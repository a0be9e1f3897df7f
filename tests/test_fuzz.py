"""Fuzzing the command: valid scenes and command lines, perturbed at random (hypothesis;
``HEAPLETS_FUZZ_EXAMPLES=500`` tries more cases than the default 40).

Every case ends in a run (exit 0) or in exactly one ``heaplets: error:`` line (exit 1
or 2), never in a traceback; a scene refused (exit 2) leaves no folder behind; and a run
folder that is already there is never damaged: a command that fails leaves every file
of it as it was. The command runs in this process (``cli.main``), on tiny lattices of a
few taps, so a case costs a fraction of a second."""
from __future__ import annotations

import contextlib
import hashlib
import io
import itertools
import os
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import taichi_heaplets as th
from taichi_heaplets import cli

SCENE = textwrap.dedent("""
    name = "fuzz"
    [lattice]
    size = 8
    [model]
    tapping_intensity = 12.0
    [backend]
    arch = "cpu"
    [run]
    seed = 3
    taps = 2
    wall_time = 30.0
    progress = false
    [record.metrics]
    every = 1
    [record.snapshots]
    every = 1
    [[record.movie]]
    file = "m.gif"
    every = 1
    [record.stills]
    at = [1, 2]
    panel = true
    """)
PROTECTED = ("taps = 2", "wall_time = 30.0", "progress = false")     # the run stays short and quiet

KEYS = ["lattice.size", "lattice.replicas", "model.tapping_intensity", "model.hop_scale", "model.screening",
        "model.angle_of_repose", "model.peak_rule", "model.peak_radius", "model.intensity_reading",
        "solver.dt_safety", "solver.slope_tolerance", "solver.check_interval", "solver.max_iterations",
        "backend.arch", "backend.precision", "backend.threads", "run.seed", "run.taps", "run.wall_time",
        "run.guard", "run.saturation", "initial.kind", "initial.background", "initial.radii", "initial.path",
        "initial.relax", "record.metrics.every", "record.snapshots.every", "record.snapshots.at",
        "record.movie.fps", "record.movie.file", "record.movie.range", "record.movie.colormap",
        "record.movie.scale", "record.movie.colorbar", "record.movie.style", "record.stills.at",
        "record.stills.panel", "record.stills.folder", "record.stills.geometric", "unknown.key", "model.nope"]
VALUES = ["0", "-1", "1", "2", "3", "12", "16", "0.5", "1e9", "nan", "inf", "-inf", "true", "false", '"x"',
          '"12"', "[]", "[8, 12]", "[0, 1]", "[1, 0]", "[0.1, 0.1]", "{}", "{start = 1, factor = 2}", "cpu",
          "f64", "two_heaps", "file", "random", "viridis", "relief", "per_frame", "[1, 2", "1 2", "12a",
          '"a.mp4"', '"../x.gif"', '"x.avi"', '"h.npy"', '"text.npy"', '"missing.npy"', "2147483648",
          "1e-12", "0.0001", "'unterminated"]
FLAG_VALUES = ["0", "-1", "1", "2", "3", "x", "nan", "1e9", "99", "cpu", "cuda", "f64", "f32"]


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def place(tmp_path_factory):
    """A folder with the scene, its input files and one finished run of it."""
    root = tmp_path_factory.mktemp("fuzz")
    (root / "scene.toml").write_text(SCENE)
    np.save(root / "h.npy", np.full((8, 8), 2.0))
    (root / "text.npy").write_text("1 2 3\n")
    assert cli.main(["run", str(root / "scene.toml"), "-o", str(root / "done"), "-q"]) == 0
    yield root, _digest(root / "done")
    th.init(arch="cpu", precision="f32")            # the session's backend again


def _heaplets(argv: list[str]) -> tuple[int, str]:
    """Run the command in this process; (exit code, stderr, stdout). An exception that escapes
    (a traceback) fails the test."""
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            code = cli.main(argv)
        except SystemExit as e:                     # argparse: usage errors
            code = e.code if isinstance(e.code, int) else 1
    return code, err.getvalue(), out.getvalue()


def _check_outcome(code: int, err: str, argv: list[str]) -> None:
    assert "Traceback" not in err, (argv, err)
    errors = [line for line in err.splitlines() if line.startswith("heaplets: error:")]
    if code == 0:
        assert errors == [], (argv, err)
    else:
        assert code in (1, 2) and len(errors) == 1 and err.rstrip("\n").endswith(errors[0]), (argv, code, err)


VALID = [("lattice.size", "12"), ("lattice.size", "[8, 12]"), ("lattice.replicas", "2"),
         ("model.tapping_intensity", "[6.0, 16.0]"), ("model.tapping_intensity", "0"), ("model.hop_scale", "0.5"),
         ("model.peak_rule", '"window"'), ("model.peak_rule", '"ascent"'), ("model.peak_radius", "2"),
         ("model.intensity_reading", '"printed"'), ("solver.dt_safety", "0.5"), ("solver.check_interval", "3"),
         ("solver.max_iterations", "5"), ("backend.precision", "f64"), ("backend.threads", "1"),
         ("run.seed", "0"), ("run.taps", "3"), ("run.wall_time", "0.0001"), ("run.guard", "false"),
         ("run.saturation", "{window = 1, tolerance = 0.5}"), ("initial.kind", "two_heaps"),
         ("initial.kind", "file"), ("initial.path", '"h.npy"'), ("record.snapshots.at", "[0, 1]"),
         ("record.movie.fps", "5"), ("record.movie.range", "[0, 5]"), ("record.movie.colorbar", "true"),
         ("record.movie.style", "relief"), ("record.movie.colormap", "gray"), ("record.movie.scale", "2"),
         ("record.stills.geometric", "{start = 1, factor = 2}"), ("record.stills.at", "[0, 3]")]
overrides = st.lists(st.one_of(st.sampled_from(VALID), st.tuples(st.sampled_from(KEYS), st.sampled_from(VALUES))),
                     min_size=0, max_size=3)
flags = st.lists(st.one_of(
    st.tuples(st.sampled_from(["--taps", "--seed", "--threads", "--precision", "--arch"]),
              st.sampled_from(FLAG_VALUES)),
    st.tuples(st.just("--set"), st.tuples(st.sampled_from(KEYS), st.sampled_from(VALUES)).map("=".join)),
    st.just(("--bogus",))), max_size=2)
text_edits = st.lists(st.tuples(st.sampled_from(["drop", "repeat", "garble"]), st.integers(0, 200)), max_size=2)


def _edit(text: str, edits) -> str:
    lines = text.splitlines()
    for what, i in edits:
        free = [j for j, line in enumerate(lines) if line.strip() not in PROTECTED]
        j = free[i % len(free)]
        if what == "drop":
            del lines[j]
        elif what == "repeat":
            lines.insert(j, lines[j])
        else:
            lines[j] = lines[j][: i % (len(lines[j]) + 1)] + "=]\"" [i % 3] + lines[j][i % (len(lines[j]) + 1):]
    return "\n".join(lines) + "\n"


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "flip":
        i = len(data) // 2
        data = data[:i] + bytes([data[i] ^ 0x5A]) + data[i + 1:]
    path.write_bytes({"truncate": data[: len(data) // 2], "empty": b""}.get(how, data))


def _short(pairs) -> bool:
    """Keep each run a few taps long."""
    for key, value in pairs:
        if key == "run.taps" and value not in ("0", "1", "2", "3"):
            try:
                if int(value) > 3:
                    return False
            except ValueError:
                pass
    return True


SWEEP = textwrap.dedent("""
    name = "fz"
    [base]
    lattice.size = 8
    run.taps = 2
    backend.arch = "cpu"
    [axes]
    A = [8.0, 12.0]
    [tasks]
    threads = 1
    """)
AXES = ["A", "size", "runs", "seeds", "xi", "model.hop_scale", "initial.background", "solver.dt_safety",
        "run.taps", "run.seed", "lattice.replicas", "backend.threads", "record.metrics.every", "bogus"]
axes = st.lists(st.tuples(st.sampled_from(AXES), st.sampled_from(VALUES)), max_size=2)

counter = itertools.count()


@settings(max_examples=int(os.environ.get("HEAPLETS_FUZZ_EXAMPLES", 40)), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(command=st.sampled_from(["run", "run", "run-existing", "resume", "movie", "sweep"]), sets=overrides,
       sweep_axes=axes,
       extra=flags, edits=text_edits, movie_opts=st.lists(st.sampled_from(
           [("--fps", "0"), ("--fps", "5"), ("--quality", "99"), ("--quality", "3"), ("--scale", "0"),
            ("--scale", "2"), ("--range", "0", "5"), ("--range", "5", "0"), ("--per-frame",), ("--replica", "1"),
            ("--colormap", "nope"), ("--colormap", "gray"), ("--no-tap-counter",)]), max_size=3),
       movie_name=st.sampled_from(["m.gif", "m.mp4", "m.avi", "m"]),
       damage=st.one_of(st.none(), st.tuples(st.sampled_from(["run.json", "checkpoint.npz", "scene.toml",
                                                               "snapshots/k0000002.npz", "snapshots/k0000000.npz",
                                                               "frames/m_gif/k0000001.npy", "metrics.csv"]),
                                             st.sampled_from(["truncate", "empty", "flip"]))))
def test_every_case_is_a_run_or_one_error_line(place, command, sets, sweep_axes, extra, edits, movie_opts,
                                               movie_name, damage):
    root, done_digest = place
    flat_extra = [x for f in extra for x in f]
    flagged = [("run.taps", f[1]) if f[0] == "--taps" else tuple(f[1].split("=", 1)) for f in extra
               if f[0] in ("--taps", "--set")]         # --set run.taps=N as well: a sweep takes it too
    if not _short(sets) or not _short(flagged):
        return
    n = next(counter)
    case = root / f"case{n}"
    case.mkdir()
    set_args = [x for k, v in sets for x in ("--set", f"{k}={v}")]
    if command in ("run", "run-existing"):
        scene = case / "scene.toml"
        scene.write_text(_edit(SCENE, edits))
        for name in ("h.npy", "text.npy"):
            shutil.copy(root / name, case / name)
        out = root / "done" if command == "run-existing" else case / "out"
        argv = ["run", str(scene), "-o", str(out), "-q", *set_args, *flat_extra]
    elif command in ("resume", "movie"):
        out = case / "run"                          # a copy of the finished run, perhaps with a damaged file
        shutil.copytree(root / "done", out)
        if damage is not None:
            _damage(out / damage[0], damage[1])
        done_digest = _digest(out)
        if command == "resume":
            argv = ["resume", str(out), "-q", *set_args,
                    *[x for f in extra if f[0] not in ("--seed", "--precision") for x in f]]
        else:
            argv = ["movie", str(out), "-o", str(case / movie_name), *[x for o in movie_opts for x in o]]
    elif command == "sweep":
        if any(k in ("runs", "run.taps") and v not in ("0", "1", "2", "3") and v.lstrip("-").isdigit()
               for k, v in sweep_axes):
            return                                  # a few runs of a few taps only
        text = SWEEP.replace("[tasks]", "".join(f"{k} = {v}\n" for k, v in sweep_axes) + "[tasks]")
        (case / "sweep.toml").write_text(text)
        out = case / "out"
        argv = ["sweep", str(case / "sweep.toml"), "-o", str(out), "--serial", "-q",
                *[x for f in extra if f[0] in ("--set", "--bogus", "--threads") for x in f]]
    code, err, stdout = _heaplets(argv)
    event(f"{command}: exit {code}")
    if command == "sweep" and code == 1 and "failed runs (" in stdout:
        code = 0                                    # a sweep whose runs failed in their worker: a run
    if os.environ.get("HEAPLETS_FUZZ_LOG"):                 # every case and its messages, to read
        with open(os.environ["HEAPLETS_FUZZ_LOG"], "a", encoding="utf-8") as f:
            f.write(f"{code} {' '.join(argv)}\n{err}\n")
    _check_outcome(code, err, argv)
    if command in ("run-existing", "movie") or (command == "resume" and code != 0):
        assert _digest(out) == done_digest, (argv, err)          # the run folder there is as it was
    if command in ("run", "sweep") and code == 2:
        assert not out.exists(), (argv, err)                      # a refused scene or sweep writes nothing
    if command == "sweep" and code == 0:
        assert (out / "results.csv").is_file() and (out / "summary.csv").is_file(), (argv, stdout)
    if code == 0 and command in ("run", "resume"):
        status = __import__("json").loads((out / "run.json").read_text())["status"]
        assert status in ("completed", "stopped"), (argv, status)
    shutil.rmtree(case, ignore_errors=True)


DAMAGED = ["run.json", "checkpoint.npz", "scene.toml", "snapshots/k0000002.npz", "frames/m_gif/k0000001.npy",
           "metrics.csv"]


@pytest.mark.parametrize("name", DAMAGED)
@pytest.mark.parametrize("how", ["truncate", "empty", "flip"])
def test_a_damaged_run_folder_gives_a_run_or_one_error_line(place, tmp_path, name, how):
    """Every file of a finished run damaged in turn: resume (to a later tap) and movie
    either work or end in one error line, and a command that fails changes nothing, or
    (a damage found only while the run goes on, e.g. in a kept movie frame) records the
    failure in run.json."""
    root, _ = place
    for argv in (["resume", "{run}", "--taps", "3", "-q"], ["movie", "{run}", "-o", str(tmp_path / "m.gif")]):
        run = tmp_path / "run"
        shutil.rmtree(run, ignore_errors=True)
        shutil.copytree(root / "done", run)
        _damage(run / name, how)
        before = _digest(run)
        argv = [a.replace("{run}", str(run)) for a in argv]
        code, err, _ = _heaplets(argv)
        if os.environ.get("HEAPLETS_FUZZ_LOG"):
            with open(os.environ["HEAPLETS_FUZZ_LOG"], "a", encoding="utf-8") as f:
                f.write(f"{code} {name} {how} {' '.join(argv)}\n{err}\n")
        _check_outcome(code, err, argv)
        if code != 0:
            assert name in err, (argv, err)                      # the error names the damaged file
        if code != 0 and _digest(run) != before:
            import json
            status = json.loads((run / "run.json").read_text())
            assert status["status"] == "failed" and status["error"].partition(": ")[2] in err, (argv, err, status)
