"""Recorders: schedules, the metrics table, snapshots as checkpoints, frames and movies,
atomic writes, host copies only where a recorder is due, lazy imports."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import taichi_heaplets as th
from taichi_heaplets import render
from taichi_heaplets.recorders import (Metrics, Movie, Progress, Schedule, Snapshots, Stills, at, every,
                                       geometric, read_checkpoint, read_metrics, write_checkpoint)
from taichi_heaplets.recorders.files import atomic_path, write_text
from taichi_heaplets.runner import Saturation
from taichi_heaplets.schema import MEASURES
from helpers import python_child

MODEL = th.ModelParams(tapping_intensity=12.0)


def small_sim(shape=(16, 16), seed=3, **kw):
    return th.Simulation(shape, MODEL, seed=seed, **kw)


# ---------------------------------------------------------------- schedules
def test_schedule_kinds():
    assert every(3).taps(10) == [0, 3, 6, 9]
    assert at(30, 5, 10, 20, 5).taps(100) == [5, 10, 20, 30]
    assert at([30, 5, 10]).taps(100) == [5, 10, 30]          # one list, as a scene's at = [...]
    assert at(range(10, 31, 10)).taps(100) == [10, 20, 30]
    assert geometric(1, 2).taps(40) == [1, 2, 4, 8, 16, 32]
    assert geometric(1, 1.5).taps(10) == [1, 2, 3, 5, 8]        # round(1.5**i), repeats dropped
    union = Schedule(every=10, at=(3,), geometric=(1, 4))
    assert union.taps(20) == [0, 1, 3, 4, 10, 16, 20]


@settings(max_examples=60, deadline=None)
@given(every_=st.one_of(st.none(), st.integers(1, 9)), at_=st.lists(st.integers(0, 60), max_size=5),
       start=st.floats(1, 5), factor=st.one_of(st.none(), st.floats(1.05, 4)), first=st.integers(0, 30))
def test_schedule_due_agrees_with_taps(every_, at_, start, factor, first):
    geo = (start, factor) if factor is not None else None
    if every_ is None and not at_ and geo is None:
        return
    s = Schedule(every=every_, at=tuple(at_), geometric=geo)
    listed = s.taps(80, first=first)
    assert listed == sorted(set(listed))
    assert listed == [k for k in range(first, 81) if s.due(k)]
    assert Schedule.from_spec(s.to_spec()) == s


@pytest.mark.parametrize("spec, message", [
    ({}, "needs at least one of every"),
    ({"every": 0}, "every = 0 is out of range"),
    ({"every": 1.5}, "every must be an integer"),
    ({"at": [3, -1]}, "at[1] = -1 is out of range"),
    ({"at": 5}, "give a list of taps"),
    ({"geometric": {"start": 1, "factor": 1}}, "geometric.factor = 1 is out of range; allowed: (1, inf)"),
    ({"geometric": {"start": 1}}, "geometric needs factor"),
    ({"geometric": {"factor": 2, "base": 3}}, "unknown key 'base'"),
    ({"geometric": 2}, "give a table"),
])
def test_schedule_errors_name_key_and_value(spec, message):
    with pytest.raises(ValueError, match=None) as e:
        Schedule.from_spec(spec)
    assert message in str(e.value)


# ---------------------------------------------------------------- metrics
def test_metrics_rows_match_the_run_history(tmp_path):
    sim = small_sim()
    m = Metrics(tmp_path / "m.csv", every(2))
    hist = sim.run(5, [m])
    table = read_metrics(tmp_path / "m.csv")
    assert list(table) == list(MEASURES)
    assert table["k"].tolist() == [0, 2, 4]
    for key in ("mass", "l", "V", "max_slope", "unstable_fraction", "peaks", "iterations"):
        np.testing.assert_array_equal(table[key][1:], hist[key][[1, 3]], err_msg=key)
    assert np.isnan(table["unstable_fraction"][0]) and table["iterations"][0] > 0   # k = 0: no tap yet
    np.testing.assert_allclose(table["V"], table["l"] ** 3, rtol=1e-12)


def test_a_second_run_continues_the_same_recorders(tmp_path):
    sim = small_sim()
    recs = [Metrics(tmp_path / "m.csv"), Movie(tmp_path / "m.gif", every(1))]
    sim.run(2, recs)
    sim.run(2, recs)
    assert read_metrics(tmp_path / "m.csv")["k"].tolist() == [0, 1, 2, 3, 4]
    assert [k for k, _ in recs[1].frames()] == [0, 1, 2, 3, 4]


def test_metrics_of_a_batch_have_a_row_per_replica(tmp_path):
    sim = th.Simulation((12, 12), [MODEL, MODEL.replace(tapping_intensity=6.0)], seed=[1, 2])
    sim.run(2, [Metrics(tmp_path / "m.csv")])
    table = read_metrics(tmp_path / "m.csv")
    assert table["k"].tolist() == [0, 0, 1, 1, 2, 2] and table["replica"].tolist() == [0, 1] * 3
    assert not np.array_equal(table["mass"][0::2], table["mass"][1::2])


def test_metrics_resume_drops_rows_past_the_checkpoint(tmp_path):
    sim = small_sim()
    sim.run(4, [Metrics(tmp_path / "m.csv")])
    again = Metrics(tmp_path / "m.csv")
    again.resume_at(2)
    again.initialize(sim)
    again.finalize(sim)
    assert read_metrics(tmp_path / "m.csv")["k"].tolist() == [0, 1, 2]


# ---------------------------------------------------------------- snapshots
def test_snapshot_is_a_checkpoint_that_continues_bit_for_bit(tmp_path):
    a = small_sim(seed=7)
    a.run(4, [Snapshots(tmp_path, at(4), scene="name = 'x'")])
    state, scene, extra = read_checkpoint(tmp_path / "k0000004.npz")
    assert state["k"] == 4 and state["seeds"].tolist() == [7] and scene == "name = 'x'" and extra == {}
    with np.load(tmp_path / "k0000004.npz") as f:
        assert {"heights", "k", "seeds", "scene", "rng"} <= set(f.files)
        assert "counter-based" in str(f["rng"])
    b = th.Simulation.from_state(state)
    np.testing.assert_array_equal(b.heights(), a.heights())
    a.run(4)
    b.run(4)
    assert b.k == a.k == 8
    np.testing.assert_array_equal(b.heights(), a.heights())


def test_checkpoint_keeps_extra_state(tmp_path):
    sim = small_sim()
    write_checkpoint(tmp_path / "c.npz", sim.state(), "", {"stops": {"saturation": {"values": [[1.0]]}}})
    assert read_checkpoint(tmp_path / "c.npz")[2] == {"stops": {"saturation": {"values": [[1.0]]}}}


# ---------------------------------------------------------------- host copies
class CopyCounter:
    """Counts the device-to-host copies of the field (Simulation.state and .heights) by tap."""

    def __init__(self, monkeypatch):
        self.taps: list[int] = []
        for name in ("state", "heights"):
            original = getattr(th.Simulation, name)

            def counted(sim, *a, _original=original, **kw):
                self.taps.append(sim.k)
                return _original(sim, *a, **kw)
            monkeypatch.setattr(th.Simulation, name, counted)


def test_field_is_copied_only_on_taps_where_a_recorder_is_due(tmp_path, monkeypatch):
    sim = small_sim()
    counter = CopyCounter(monkeypatch)
    recs = [Metrics(tmp_path / "m.csv"), Snapshots(tmp_path / "s", at(2, 5)),
            Movie(tmp_path / "m.gif", at(3, 5)), Stills(tmp_path / "st", at(5))]
    sim.run(6, recs)
    assert counter.taps == [2, 3, 5]     # once per tap, however many recorders are due on it


def test_metrics_only_copies_no_field(tmp_path, monkeypatch):
    sim = small_sim()
    counter = CopyCounter(monkeypatch)
    sim.run(4, [Metrics(tmp_path / "m.csv")])
    assert counter.taps == []


def test_metrics_only_run_imports_no_plotting_or_video(tmp_path):
    """A metrics-only scene, run end to end in a fresh interpreter, leaves matplotlib,
    imageio, imageio_ffmpeg and Pillow unimported."""
    scene = tmp_path / "metrics.toml"
    scene.write_text(textwrap.dedent("""
        [lattice]
        size = 12
        [model]
        tapping_intensity = 12.0
        [backend]
        arch = "cpu"
        [run]
        taps = 3
        progress = false
        [record.metrics]
        every = 1
        [record.snapshots]
        at = [3]
    """))
    code = textwrap.dedent(f"""
        import sys, json
        from taichi_heaplets.scene import load_scene
        from taichi_heaplets.runner import start_run
        result = start_run(load_scene({str(scene)!r}), {str(tmp_path / 'run')!r})
        heavy = sorted(m for m in sys.modules if m.split('.')[0] in
                       ('matplotlib', 'imageio', 'imageio_ffmpeg', 'PIL', 'tqdm'))
        print(json.dumps({{"status": result.status, "heavy": heavy}}))
    """)
    out = python_child(code)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report == {"status": "completed", "heavy": []}
    assert (tmp_path / "run" / "metrics.csv").is_file() and (tmp_path / "run" / "snapshots" / "k0000003.npz").is_file()


# ---------------------------------------------------------------- frames
def test_color_indices_span_the_levels_and_clip():
    f = np.linspace(2.0, 7.0, 50).reshape(5, 10)
    idx = render.color_indices(f, *render.color_range(f, "per_frame"))
    assert idx.dtype == np.uint8 and idx.min() == 0 and idx.max() == render.NCOLORS - 1
    assert (np.diff(idx.ravel().astype(int)) >= 0).all()
    fixed = render.color_indices(f, 0.0, 4.0)
    assert (fixed[f >= 4.0] == render.NCOLORS - 1).all() and fixed.min() > 0
    flat = render.color_indices(np.full((3, 3), 2.0), 2.0, 2.0)      # no range: the middle colour
    assert (np.abs(flat - (render.NCOLORS - 1) / 2) <= 0.5).all()


def test_lut_has_the_colormap_then_black_and_white():
    lut = render.colormap_lut("viridis")
    assert lut.shape == (256, 3) and lut.dtype == np.uint8
    assert lut[render.BLACK].tolist() == [0, 0, 0] and lut[render.WHITE].tolist() == [255, 255, 255]
    assert len({tuple(c) for c in lut[:render.NCOLORS]}) > 200
    with pytest.raises(ValueError, match="'no_such_map' is not a matplotlib colormap"):
        render.colormap_lut("no_such_map")


@pytest.mark.parametrize("shape, scale", [((15, 9), "auto"), ((15, 9), 1), ((7, 20), 3), ((4100, 6), "auto")])
def test_frames_have_even_size(shape, scale):
    field = np.random.default_rng(0).uniform(0, 5, shape)
    img = render.frame(field, 12, render.FrameStyle(scale=scale))
    assert img.shape[0] % 2 == 0 and img.shape[1] % 2 == 0
    if scale == "auto":
        assert max(img.shape) <= render.MAX_FRAME + 1


def test_tap_counter_is_drawn_in_the_corner_only(rng):
    field = rng.uniform(0, 5, (32, 32))
    plain = render.frame(field, 7, render.FrameStyle(tap_counter=False))
    label = render.frame(field, 7, render.FrameStyle(tap_counter=True))
    changed = np.argwhere(plain != label)
    assert len(changed) > 0
    assert changed[:, 0].max() < plain.shape[0] // 8 and changed[:, 1].max() < plain.shape[1] // 4
    assert set(np.unique(label[plain != label])) <= {render.BLACK, render.WHITE}
    assert render.WHITE in label and render.WHITE not in plain


def test_shrink_keeps_the_mean():
    f = np.random.default_rng(1).uniform(0, 5, (64, 64))
    s = render.shrink_field(f, 4)
    assert s.shape == (16, 16) and s.mean() == pytest.approx(f.mean())


def test_gif_frames_are_exactly_the_palette_colours(tmp_path):
    from PIL import Image, ImageSequence
    style = render.FrameStyle(scale=2)
    lut = style.lut
    frames = [render.frame(np.random.default_rng(i).uniform(0, 5, (10, 12)), i, style) for i in range(3)]
    render.write_movie(tmp_path / "m.gif", frames, lut, fps=5)
    with Image.open(tmp_path / "m.gif") as im:
        got = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
    assert len(got) == 3
    for g, f in zip(got, frames):
        np.testing.assert_array_equal(g, lut[f])


def test_mp4_is_h264_yuv420p_with_every_frame(tmp_path):
    ffmpeg = render.ffmpeg_exe()
    if ffmpeg is None:
        pytest.skip("no ffmpeg")
    style = render.FrameStyle()
    frames = [render.frame(np.random.default_rng(i).uniform(0, 5, (15, 15)), i, style) for i in range(6)]
    render.write_movie(tmp_path / "m.mp4", frames, style.lut, fps=6)
    probe = subprocess.run([ffmpeg, "-hide_banner", "-i", str(tmp_path / "m.mp4"), "-f", "null", "-"],
                           capture_output=True, text=True).stderr
    assert "h264" in probe and "yuv420p" in probe and f"{frames[0].shape[1]}x{frames[0].shape[0]}" in probe
    assert "frame=    6" in probe or "frame=6" in probe.replace(" ", "")
    assert not list(tmp_path.glob(".*"))      # no temporary file left


@pytest.mark.parametrize("kwargs, message", [
    ({"fps": 0}, "fps = 0 is out of range; allowed: (0, 120]"),
    ({"fps": -5}, "fps = -5 is out of range; allowed: (0, 120]"),
    ({"fps": "10"}, "fps = '10' is not allowed: it is a string; give a number (without quotes)"),
    ({"quality": 50}, "quality = 50 is out of range; allowed: [1, 10]"),
    ({"quality": "high"}, "quality = 'high' is not allowed: it is a string; give a number"),        # no number in quotes
])
def test_a_movie_checks_its_fps_and_quality_before_any_tap(tmp_path, kwargs, message):
    """As a scene's [record.movie] does: a bad fps or quality is refused when the recorder is
    made, not by the encoder after the run."""
    from taichi_heaplets.recorders.movie import movie_from_snapshots
    with pytest.raises(ValueError) as e:
        Movie(tmp_path / "m.gif", every(1), **kwargs)
    assert str(e.value) == message
    with pytest.raises(ValueError) as e:
        movie_from_snapshots(tmp_path, tmp_path / "m.gif", **kwargs)
    assert str(e.value) == message


def test_movie_recorder_keeps_frames_and_resumes(tmp_path):
    sim = small_sim()
    movie = Movie(tmp_path / "m.gif", every(1), frames_dir=tmp_path / "frames")
    sim.run(4, [movie])
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == [f"k{k:07d}.npy" for k in range(5)]
    again = Movie(tmp_path / "m.gif", every(1), frames_dir=tmp_path / "frames")
    again.resume_at(2)
    assert [k for k, _ in again.frames()] == [0, 1, 2]


def test_stills_and_panel(tmp_path):
    """Each still is the frame of its tap (its own range by default); panel.png is a figure
    of all of them, redrawn from the fields kept in fields_dir."""
    sim = small_sim()
    style = render.FrameStyle(scale=4)
    stills = Stills(tmp_path / "stills", at(1, 3), style, panel=True, fields_dir=tmp_path / "fields")
    sim.run(1, [stills])
    one_field = sim.heights().copy()
    sim.run(2, [stills])
    one = render.read_png(tmp_path / "stills" / "k0000001.png")
    assert one.shape == (64, 64, 3)
    np.testing.assert_array_equal(one, render.to_rgb(render.frame(one_field, 1, style), style.lut))
    assert sorted(p.name for p in (tmp_path / "fields").iterdir()) == ["k0000001.npy", "k0000003.npy"]
    np.testing.assert_allclose(np.load(tmp_path / "fields" / "k0000001.npy"), one_field, rtol=1e-6)
    panel = render.read_png(tmp_path / "stills" / "panel.png")
    assert panel.shape[1] > 2 * 64 and panel.shape[0] > 64          # a figure: titles and a colour bar
    # titled with the A of the replica shown and the lattice (after a scene's name, if given)
    title = f"A = {sim.model.tapping_intensity:g}, 16 x 16"
    assert stills.panel_title(sim) == title
    assert Stills(tmp_path / "s2", at(1), style, panel=True, title="demo").panel_title(sim) == "demo: " + title
    from taichi_heaplets import plots
    fig = plots.draw_panel(stills.fields(), style, sim.lattice, title)
    assert fig._suptitle.get_text() == title
    assert plots.draw_panel(stills.fields(), style, sim.lattice)._suptitle is None
    again = Stills(tmp_path / "stills", at(1, 3), style, panel=True, fields_dir=tmp_path / "fields")
    again.resume_at(1)          # a resume from k = 1 drops the still and the field of k = 3
    assert [k for k, _ in again.stills()] == [1] and [k for k, _ in again.fields()] == [1]


def _fake_ffmpeg(tmp_path, monkeypatch, script: str) -> None:
    exe = tmp_path / "ffmpeg"
    exe.write_text("#!/bin/sh\n" + script)
    exe.chmod(0o755)
    monkeypatch.setenv("IMAGEIO_FFMPEG_EXE", str(exe))
    monkeypatch.setattr(render, "ffmpeg_exe", lambda: str(exe))


@pytest.mark.parametrize("script, said", [
    # a full disk: ffmpeg reads every frame, has written part of the file, fails at the end
    ('for last; do :; done\ncat > "$last"\necho "Error writing trailer: No space left on device" >&2\nexit 1\n',
     "exit status 1: Error writing trailer: No space left on device"),
    # killed after the last frame (e.g. by a file-size limit)
    ('for last; do :; done\ncat > "$last"\nkill -9 $$\n', "killed by signal 9"),
    # stops reading part-way (the frames meet a closed pipe)
    ('for last; do :; done\nhead -c 1000 > "$last"\necho "Conversion failed!" >&2\nexit 1\n',
     "exit status 1: Conversion failed!"),
])
def test_failed_mp4_leaves_nothing_under_its_name(tmp_path, monkeypatch, script, said):
    """The movie is renamed into place only when ffmpeg ends without error: a failed
    encoding leaves no (corrupt) file under the final name, keeps an older movie there,
    and says what ffmpeg said."""
    style = render.FrameStyle(scale=2)
    frames = [render.frame(np.random.default_rng(i).uniform(0, 5, (16, 16)), i, style) for i in range(40)]
    _fake_ffmpeg(tmp_path, monkeypatch, script)
    out = tmp_path / "movies" / "m.mp4"
    with pytest.raises(OSError, match=f"m.mp4: ffmpeg failed \\({said}\\); the movie was not written"):
        render.write_movie(out, frames, style.lut, fps=6)
    assert list((tmp_path / "movies").iterdir()) == []
    out.write_bytes(b"an older movie")
    with pytest.raises(OSError):
        render.write_movie(out, frames, style.lut, fps=6)
    assert out.read_bytes() == b"an older movie" and sorted(p.name for p in out.parent.iterdir()) == ["m.mp4"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE as a full disk")
def test_real_ffmpeg_on_a_full_disk_leaves_no_movie(tmp_path):
    """The real ffmpeg under a file-size limit (a stand-in for a full disk): it cannot
    finish the file; the write raises, naming it, and no movie is left under its name."""
    if render.ffmpeg_exe() is None:
        pytest.skip("no ffmpeg")
    code = textwrap.dedent(f"""
        import resource, numpy as np
        from taichi_heaplets import render
        resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
        style = render.FrameStyle()
        frames = [render.frame(np.random.default_rng(i).uniform(0, 5, (32, 32)), i, style) for i in range(30)]
        try:
            render.write_movie({str(tmp_path / "m.mp4")!r}, frames, style.lut, fps=6)
            print("written")
        except OSError as e:
            print("error:", e)
    """)
    out = python_child(code)
    said = out.stdout.strip().splitlines()[-1]
    assert said.startswith(f"error: {tmp_path / 'm.mp4'}: ffmpeg failed ("), said
    assert said.endswith("the movie was not written (a full disk? " + f"{tmp_path} needs room for it)")
    assert list(tmp_path.iterdir()) == []


def test_movie_recorder_failure_leaves_no_movie(tmp_path, monkeypatch):
    """A run whose movie cannot be encoded raises OSError and leaves no movie file; the
    frames stay, so the movie can be encoded again."""
    _fake_ffmpeg(tmp_path, monkeypatch, 'for last; do :; done\necho junk > "$last"\nexit 1\n')
    sim = small_sim()
    movie = Movie(tmp_path / "run" / "m.mp4", every(1), frames_dir=tmp_path / "run" / "frames")
    with pytest.raises(OSError, match="ffmpeg failed"):
        sim.run(3, [movie])
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == ["frames"]
    assert len(list((tmp_path / "run" / "frames").iterdir())) == 4


def test_failed_gif_leaves_nothing_under_its_name(tmp_path, monkeypatch):
    from PIL import Image
    style = render.FrameStyle(scale=2)
    frames = [render.frame(np.random.default_rng(i).uniform(0, 5, (16, 16)), i, style) for i in range(3)]
    real = Image.Image.save

    def full_disk(self, fp, *a, **kw):
        real(self, fp, *a, **kw)         # the file is there, then the disk fills up
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(Image.Image, "save", full_disk)
    with pytest.raises(OSError, match="No space left on device"):
        render.write_movie(tmp_path / "m.gif", frames, style.lut, fps=5)
    assert list(tmp_path.iterdir()) == []


def test_mp4_bytes_are_those_of_imageio_ffmpeg(tmp_path):
    """The movie's ffmpeg command is the one imageio-ffmpeg builds for these settings: the
    same bytes as a movie written through imageio_ffmpeg.write_frames."""
    if render.ffmpeg_exe() is None:
        pytest.skip("no ffmpeg")
    import imageio_ffmpeg
    style = render.FrameStyle()
    frames = [render.frame(np.random.default_rng(i).uniform(0, 5, (12, 14)), i, style) for i in range(5)]
    render.write_movie(tmp_path / "ours.mp4", frames, style.lut, fps=12, quality=7)
    H, W = frames[0].shape
    w = imageio_ffmpeg.write_frames(str(tmp_path / "theirs.mp4"), (W, H), fps=12.0, codec="libx264",
                                    pix_fmt_in="rgb24", pix_fmt_out="yuv420p", quality=7.0, macro_block_size=2,
                                    ffmpeg_log_level="error")
    w.send(None)
    for f in frames:
        w.send(np.ascontiguousarray(style.lut[f]))
    w.close()
    assert (tmp_path / "ours.mp4").read_bytes() == (tmp_path / "theirs.mp4").read_bytes()


# ---------------------------------------------------------------- files and progress
def test_atomic_write_leaves_old_file_when_interrupted(tmp_path):
    target = tmp_path / "out.txt"
    write_text(target, "complete\n")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(target) as tmp:
            tmp.write_text("half-writ")
            raise KeyboardInterrupt
    assert target.read_text() == "complete\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_progress_is_quiet_off_a_terminal_and_reports_rate_when_asked(capsys):
    record = {"V": np.array([3.0]), "iterations": np.array([10])}
    off = Progress(total=5)           # pytest's stderr is not a terminal
    assert not off.enabled
    off.update(record)
    off.close()
    assert capsys.readouterr().err == ""
    on = Progress(total=5, enabled=True)
    for _ in range(5):
        on.update(record)
    on.close()
    err = capsys.readouterr().err
    assert "5/5" in err and "tap/s" in err and "V=3" in err


def test_a_movie_shows_a_bar_of_its_frames_as_they_are_encoded_only_when_asked(tmp_path, capsys):
    for progress in (False, True):
        movie = Movie(tmp_path / f"m{int(progress)}.gif", every(1), progress=progress)
        small_sim().run(3, [movie])
        err = capsys.readouterr().err
        assert movie.written == tmp_path / f"m{int(progress)}.gif" and movie.written.is_file()
        if progress:
            assert "encoding m1.gif" in err and "4/4" in err and "frame" in err     # k = 0 and three taps
        else:
            assert err == ""


def test_saturation_needs_two_flat_windows_past_after():
    class S:
        k = 0
    rule, sim = Saturation(window=3, tolerance=0.01, after=8), S()
    stopped_at = None
    for k, v in enumerate([1, 2, 4, 8, 9, 10, 10, 10, 10, 10, 10, 10, 10], start=1):
        sim.k = k
        if rule(sim, {"V": np.array([float(v)])}):
            stopped_at = k
            break
    assert stopped_at == 11     # the first tap past 8 with six values at 10
    fresh = Saturation(window=3, tolerance=0.01, after=8)
    fresh.load(json.loads(json.dumps(rule.state())))
    assert fresh.values == rule.values
