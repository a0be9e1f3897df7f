"""Frame styles: the colour bar, relief shading, and panel.png on one colour range."""
from __future__ import annotations

import textwrap

import numpy as np
import pytest

from taichi_heaplets import render
from taichi_heaplets.params import ModelParams
from taichi_heaplets.recorders import Movie, Stills, at, every
from taichi_heaplets.scene import SceneError, parse_scene


def cone(shape=(32, 32), centre=(16, 16), height=8.0, slope=0.5):
    i, j = np.indices(shape)
    r = np.hypot(i - centre[0], j - centre[1])
    return np.maximum(height - slope * r, 0.0) + 1.0


class FakeSim:
    """Enough of a Simulation for the still and movie recorders: k, lattice, replicas,
    models (the panel's title), state()."""

    def __init__(self, field):
        self.k, self.field = 0, np.asarray(field, dtype=np.float32)
        self.lattice = self.field.shape
        self.replicas, self.models = 1, [ModelParams(tapping_intensity=12.0)]

    def state(self):
        return {"heights": self.field[None], "k": self.k}


# ---------------------------------------------------------------- the colour bar
def test_colorbar_widens_the_frame_and_leaves_the_field_as_it_was(rng):
    field = rng.uniform(0, 5, (32, 32))
    plain = render.frame(field, 7, render.FrameStyle())
    bar = render.frame(field, 7, render.FrameStyle(colorbar=True))
    H, W = plain.shape
    assert bar.shape[0] == H and bar.shape[1] > W and bar.shape[1] % 2 == 0
    np.testing.assert_array_equal(bar[:, :W], plain)          # the field and the counter are untouched
    strip = bar[:, W:]
    # the bar: every level once, from the top (hi) to the bottom (lo), in one column
    col = strip[:, strip.shape[1] // 10 + 3].astype(int)
    levels = col[col < render.NCOLORS]
    assert levels[0] == render.NCOLORS - 1 and levels[-1] == 0 and (np.diff(levels) <= 0).all()
    assert len(np.unique(levels)) > 200
    assert render.BLACK in strip and render.WHITE in strip    # frame, ticks and labels on white


def test_colorbar_width_is_the_same_for_every_range():
    """Frames of a movie must keep one size while a per-frame range changes."""
    style = render.FrameStyle(colorbar=True)
    widths = {render.frame(f, 1, style).shape[1]
              for f in (np.linspace(0, 1e-3, 256).reshape(16, 16), np.linspace(-7, 12345, 256).reshape(16, 16),
                        np.full((16, 16), 3.0), np.linspace(0.5, 2.5, 256).reshape(16, 16))}
    assert len(widths) == 1


def test_colorbar_labels_change_with_the_range(rng):
    field = rng.uniform(0, 5, (32, 32))
    a = render.frame(field, None, render.FrameStyle(colorbar=True))
    b = render.frame(field * 10, None, render.FrameStyle(colorbar=True))
    W = render.frame(field, None, render.FrameStyle()).shape[1]
    np.testing.assert_array_equal(a[:, :W], b[:, :W])       # same colours: the range is per frame
    assert (a[:, W:] != b[:, W:]).any()                       # ... but the labels differ


@pytest.mark.parametrize("lo, hi, ticks, digits", [
    (0.0, 13.43, [0, 2.5, 5, 7.5, 10, 12.5], 1),
    (1.2, 4.9, [2, 3, 4], 0),
    (0.0, 0.05, [0, 0.01, 0.02, 0.03, 0.04, 0.05], 2),
    (-3.0, 3.0, [-2, 0, 2], 0),
])
def test_nice_ticks_are_round_and_inside_the_range(lo, hi, ticks, digits):
    got, d = render.nice_ticks(lo, hi)
    assert all(lo - 1e-12 <= v <= hi + 1e-12 for v in got) and 2 <= len(got) <= 6
    np.testing.assert_allclose(got, ticks)
    assert d == digits
    labels = render.tick_text(got, d)
    assert "-0" not in [t.rstrip("0").rstrip(".") for t in labels if float(t) == 0]
    assert all(len(t) <= render.LABEL_CHARS for t in labels)


def test_the_tap_counter_shrinks_to_fit_a_narrow_frame():
    """A tall strip (a 128 x 16 lattice at scale 4: 512 x 64 pixels) had no tap counter: its
    glyphs, sized by the height, were wider than the frame. They shrink until it fits."""
    strip = np.zeros((512, 64), np.uint8)
    render.draw_label(strip, "k = 48", fg=1, bg=2)
    assert (strip == 1).any() and (strip[:, 40:] == 0).all()     # drawn, at glyph size 1, in the corner
    wide = np.zeros((512, 512), np.uint8)
    render.draw_label(wide, "k = 48", fg=1, bg=2)
    assert (wide != 0).sum() > 4 * (strip != 0).sum()            # a frame wide enough keeps the large glyphs
    tiny = np.zeros((8, 8), np.uint8)
    render.draw_label(tiny, "k = 48", fg=1, bg=2)
    assert not tiny.any()


@pytest.mark.parametrize("value, label", [(2.5, "2.5"), (2.0, "2"), (0.125, "0.125"), (3.14159265, "3.1416")])
def test_a_flat_fields_one_tick_is_its_value(value, label):
    """A flat layer's colour bar has one tick, its value, with the decimals it needs (2.5
    was labelled "2")."""
    got, d = render.nice_ticks(value, value)
    assert got == [value] and render.tick_text(got, d) == [label]


# ---------------------------------------------------------------- relief
def test_relief_is_lit_from_the_upper_left():
    field = cone()
    flat = render.FrameStyle(tap_counter=False, scale=1)
    relief = render.FrameStyle(tap_counter=False, scale=1, style="relief")
    a = render.to_rgb(render.frame(field, None, flat), flat.lut)
    b = render.frame(field, None, relief)
    assert b.ndim == 3 and b.shape == a.shape and b.dtype == np.uint8
    assert (a != b).any()
    brightness = b.astype(float).sum(axis=2) - a.astype(float).sum(axis=2)    # shading alone
    west, east = brightness[16, 10:14].mean(), brightness[16, 19:23].mean()
    north, south = brightness[10:14, 16].mean(), brightness[19:23, 16].mean()
    assert west > 0 > east and north > 0 > south
    # flat ground (outside the cone) keeps the colormap's colour
    np.testing.assert_array_equal(b[0, 0], a[0, 0])


def test_hillshade_of_flat_ground_and_of_slopes():
    assert np.allclose(render.hillshade(np.full((8, 8), 3.0)), np.sin(np.radians(render.LIGHT_ALTITUDE)))
    ramp = np.tile(np.arange(8.0), (8, 1)) * 0.5            # rising to the right: faces the west
    lit = render.hillshade(ramp)[:, 2:6]
    assert (lit > np.sin(np.radians(render.LIGHT_ALTITUDE))).all()
    assert (render.hillshade(-ramp)[:, 2:6] < np.sin(np.radians(render.LIGHT_ALTITUDE))).all()


def test_relief_movie_and_gif(tmp_path):
    style = render.FrameStyle(style="relief", colorbar=True, scale=2)
    sim = FakeSim(cone())
    movie = Movie(tmp_path / "m.gif", every(1), style, frames_dir=tmp_path / "frames", fps=5, start=False)
    movie.initialize(sim)
    for k in (0, 1, 2):
        sim.k, sim.field = k, sim.field * 1.1
        movie.handle(sim, {})
    kept = np.load(tmp_path / "frames" / "k0000001.npy")
    assert kept.dtype == np.float32 and kept.shape == (32, 32)      # the field, for shading and labels
    movie.finalize(sim)
    from PIL import Image, ImageSequence
    with Image.open(tmp_path / "m.gif") as im:
        got = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
    want = render.compose(np.load(tmp_path / "frames" / "k0000002.npy"), 2, style, (32, 32))
    assert len(got) == 3 and got[2].shape == want.shape
    assert np.abs(got[2].astype(int) - want.astype(int)).mean() < 3       # a 256-colour GIF of the RGB frame


def test_default_frames_keep_colour_indices(tmp_path):
    """The default style still keeps one byte per site: movies and their bytes are as before."""
    sim = FakeSim(cone())
    movie = Movie(tmp_path / "m.gif", every(1), frames_dir=tmp_path / "frames", start=False)
    movie.initialize(sim)
    movie.handle(sim, {})
    kept = np.load(tmp_path / "frames" / "k0000000.npy")
    assert kept.dtype == np.uint8
    np.testing.assert_array_equal(kept, render.field_levels(sim.field, render.FrameStyle()))


# ---------------------------------------------------------------- panel.png
def test_panel_shares_one_range_and_has_a_colorbar(tmp_path):
    from taichi_heaplets import plots
    low = np.full((16, 16), 1.0)
    low[12, 12] = 2.0
    high = np.full((16, 16), 5.0)
    high[12, 12] = 6.0
    style = render.FrameStyle(scale=2)
    sim = FakeSim(low)
    stills = Stills(tmp_path / "stills", at(1, 2), style, panel=True, fields_dir=tmp_path / "fields", start=False)
    stills.initialize(sim)
    for k, f in ((1, low), (2, high)):
        sim.k, sim.field = k, f.astype(np.float32)
        stills.handle(sim, {})
    stills.finalize(sim)
    assert (tmp_path / "stills" / "panel.png").is_file()
    # each still alone spans its own range: both have the lowest and the highest colour
    for k in (1, 2):
        png = render.read_png(tmp_path / "stills" / f"k{k:07d}.png")
        assert (png == style.lut[0]).all(axis=2).any() and (png == style.lut[render.NCOLORS - 1]).all(axis=2).any()
    fields = stills.fields()
    images, (lo, hi) = plots.panel_images(fields, style, (16, 16))
    assert (lo, hi) == (1.0, 6.0)
    colour = lambda n: style.lut[render.color_indices(np.array(n), lo, hi)]    # noqa: E731
    assert (images[0][10, 10] == colour(1.0)).all() and (images[1][10, 10] == colour(5.0)).all()
    assert not (images[0][10, 10] == images[1][10, 10]).all()
    fig = plots.draw_panel(fields, style, (16, 16))
    bars = [ax for ax in fig.axes if ax.get_ylabel() == "n (grains per site)"]
    assert len(bars) == 1 and bars[0].get_ylim() == pytest.approx((1.0, 6.0))
    assert [ax.get_title() for ax in fig.axes if ax.images and ax not in bars] == ["k = 1", "k = 2"]


def test_panel_takes_a_fixed_range_from_the_style():
    from taichi_heaplets import plots
    style = render.FrameStyle(range=(0.0, 10.0))
    assert plots.shared_range([np.full((4, 4), 3.0)], style) == (0.0, 10.0)
    assert plots.shared_range([np.full((4, 4), 3.0)], render.FrameStyle()) == (2.5, 3.5)


# ---------------------------------------------------------------- scene keys
def _scene(extra: str) -> str:
    return textwrap.dedent("""
        [lattice]
        size = 16
        [model]
        tapping_intensity = 12.0
        [run]
        taps = 2
        [[record.movie]]
        file = "m.mp4"
        every = 1
    """) + textwrap.dedent(extra)


def test_scene_style_keys_are_checked_and_written_back():
    import tomllib
    s = parse_scene(tomllib.loads(_scene('colorbar = true\nstyle = "relief"\n')), "s.toml")
    style = s.recorders_of("movie")[0].options["style"]
    assert style.colorbar is True and style.style == "relief"
    again = parse_scene(tomllib.loads(s.to_toml()), "s.toml")
    assert again.recorders_of("movie")[0].options["style"] == style
    default = parse_scene(tomllib.loads(_scene("")), "s.toml").recorders_of("movie")[0].options["style"]
    assert default.colorbar is False and default.style == "flat"
    with pytest.raises(SceneError, match=r"\[record.movie\[0\]\].*style = 'bumpy' is not allowed; choose one of "
                                         r"\"flat\", \"relief\""):
        parse_scene(tomllib.loads(_scene('style = "bumpy"\n')), "s.toml")
    with pytest.raises(SceneError, match=r"colorbar = 'yes' is not allowed; give true or false"):
        parse_scene(tomllib.loads(_scene('colorbar = "yes"\n')), "s.toml")


def test_a_long_panel_wraps_into_even_rows():
    from taichi_heaplets import plots
    style = render.FrameStyle(scale=1)
    widths = {}
    for n, shape in [(4, (1, 4)), (6, (1, 6)), (7, (2, 4)), (21, (4, 6))]:
        fields = [(k, np.full((8, 8), float(k))) for k in range(1, n + 1)]
        fig = plots.draw_panel(fields, style, (8, 8))
        stills = [ax for ax in fig.axes if ax.images]
        assert [ax.get_title() for ax in stills] == [f"k = {k}" for k in range(1, n + 1)]
        rows = {round(ax.get_position().y0, 3) for ax in stills}
        cols = {round(ax.get_position().x0, 3) for ax in stills}
        assert (len(rows), len(cols)) == shape
        widths[n] = fig.get_size_inches()[0]
    assert widths[21] == widths[6] and widths[7] == widths[4]


def test_frames_past_the_limit_are_refused_by_scale_and_large_ones_warned_of(caplog):
    assert render.frame_size((100, 60), render.FrameStyle(scale=3)) == (300, 180)
    assert render.frame_size((101, 7), render.FrameStyle(scale=1)) == (102, 8)         # even, for H.264
    assert render.frame_size((4096, 4096), render.FrameStyle()) == (2048, 2048)         # averaged down
    with pytest.raises(ValueError, match=r"scale = 40: the frames of a 250 x 250 lattice would be 10000 x 10000 "
                                         r"pixels, more than 8192 a side; give a smaller scale \(at most 32\)"):
        render.frame_size((250, 250), render.FrameStyle(scale=40))
    with pytest.raises(ValueError, match="scale = 40: the frames"):
        render.frame(np.zeros((250, 250)), 1, render.FrameStyle(scale=40))
    with caplog.at_level("WARNING", logger="taichi_heaplets"):
        assert render.frame_size((160, 160), render.FrameStyle(scale=30)) == (4800, 4800)
    assert "frames of 4800 x 4800 pixels (scale = 30): most players show H.264 movies up to 4096" in caplog.text


def test_a_movie_whose_frames_would_pass_the_limit_is_refused_with_its_table(tmp_path, capsys):
    from helpers import heaplets, tiny_scene, write_scene
    from taichi_heaplets import Simulation
    scene = write_scene(tmp_path, tiny_scene(size=300, taps=2, snapshots_every=1,
                                             extra='[[record.movie]]\nfile = "a.gif"\nevery = 1\nscale = 30\n'))
    assert heaplets("run", scene, "-o", tmp_path / "run", "-q") == 2
    assert capsys.readouterr().err == (f"heaplets: error: {scene}: [record.movie[0]] scale = 30: the frames of a 300 x "
                                       "300 lattice would be 9000 x 9000 pixels, more than 8192 a side; give a "
                                       "smaller scale (at most 27), or \"auto\"\n")
    assert not (tmp_path / "run").exists()
    sim = Simulation(300, ModelParams(tapping_intensity=12.0), seed=1)            # the recorders alone
    for recorder, name in ((Movie(tmp_path / "b.gif", every(1), render.FrameStyle(scale=30)), "b.gif"),
                           (Stills(tmp_path / "st", every(1), render.FrameStyle(scale=30)), "st")):
        with pytest.raises(ValueError, match=f"^{name}: scale = 30: the frames"):
            recorder.open(sim)
