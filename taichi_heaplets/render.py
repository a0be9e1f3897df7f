"""Frames from the height field: colour indices through a lookup table, no pyplot.

A frame is a uint8 image of colour indices: 0..253 map the field through a colormap
(``colormap_lut``), 254 and 255 are black and white for the tap counter and the colour
bar. MP4 frames are ``lut[index]`` (RGB); GIF frames are palette images with the same
table, so both show exactly the same colours. A ``style = "relief"`` frame is RGB: the
colormap's colour of each site, lit by a hill shading of the heights (``hillshade``).
matplotlib (for the colormap tables), Pillow and the ffmpeg of imageio-ffmpeg are used
only when a frame or a movie is made; the figures (panel.png, metrics.png) are drawn
in ``plots``.
"""
from __future__ import annotations

import contextlib
import functools
import logging
import math
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .params import check_int, check_range
from .recorders.files import atomic_path, file_in_the_way

log = logging.getLogger("taichi_heaplets")

NCOLORS = 254             # colour levels of the field
BLACK, WHITE = 254, 255   # palette entries of the tap counter
AUTO_FRAME = 512          # "auto" scale: small lattices are enlarged to about this many pixels
MAX_FRAME = 2048          # larger lattices are averaged down to at most this many pixels
PLAYABLE_FRAME = 4096     # frames wider or taller are written with a warning
FRAME_LIMIT = 8192        # and frames wider or taller than this are refused
MOVIE_FORMATS = (".mp4", ".gif")
SHADINGS = ("flat", "relief")
COLORBAR_LABEL = "n (grains per site)"
LIGHT_AZIMUTH = 315.0     # relief: the light comes from the upper left (north-west), in degrees
LIGHT_ALTITUDE = 45.0     # ... at this angle above the horizon


# ---------------------------------------------------------------- colours
@functools.lru_cache(maxsize=None)
def colormap_lut(name: str) -> np.ndarray:
    """The (256, 3) uint8 palette of a matplotlib colormap: 254 levels, then black, white."""
    from .signals import held
    with held():                # a Ctrl-C in matplotlib's C extensions crashed the interpreter at exit
        import matplotlib
    try:
        cmap = matplotlib.colormaps[name]
    except KeyError:
        raise ValueError(f"colormap = {name!r} is not a matplotlib colormap; "
                         "e.g. 'viridis', 'magma', 'cividis', 'gray', 'terrain'") from None
    rgb = cmap(np.linspace(0.0, 1.0, NCOLORS))[:, :3]
    lut = np.zeros((256, 3), dtype=np.uint8)
    lut[:NCOLORS] = np.round(rgb * 255).astype(np.uint8)
    lut[WHITE] = 255
    return lut


def color_range(field: np.ndarray, vrange) -> tuple[float, float]:
    """(lo, hi) of the colour scale: ``vrange`` itself, or the field's min and max
    for ``"per_frame"``."""
    if isinstance(vrange, str):
        return float(field.min()), float(field.max())
    return float(vrange[0]), float(vrange[1])


def color_indices(field: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Map the field linearly onto the levels 0..NCOLORS-1 (clipped outside [lo, hi])."""
    f = np.asarray(field, dtype=np.float64)
    if hi > lo:
        x = (f - lo) * ((NCOLORS - 1) / (hi - lo))
    else:
        x = np.full(f.shape, (NCOLORS - 1) / 2)
    return np.clip(np.floor(x + 0.5), 0, NCOLORS - 1).astype(np.uint8)


# ---------------------------------------------------------------- style
@dataclass(frozen=True)
class FrameStyle:
    """How the field becomes a frame.

    colormap     a matplotlib colormap name.
    range        "per_frame" (each frame spans its own min..max) or (lo, hi) fixed.
    tap_counter  draw "k = ..." into the top-left corner.
    scale        "auto" (enlarge small lattices to about 512 pixels) or an integer
                 pixel size of one site; lattices over 2048 sites are averaged down.
    replica      which replica of a batch is shown.
    colorbar     draw a colour bar with its range (n, grains per site) at the right edge.
    style        "flat" (the colormap alone) or "relief" (the colormap lit by a hill
                 shading of the heights, light from the upper left: heaps look like heaps).
    """

    colormap: str = "viridis"
    range: str | tuple[float, float] = "per_frame"
    tap_counter: bool = True
    scale: str | int = "auto"
    replica: int = 0
    colorbar: bool = False
    style: str = "flat"

    def __post_init__(self):
        if not isinstance(self.colormap, str):
            raise ValueError(f"colormap = {self.colormap!r} is not allowed; give a matplotlib colormap name")
        if isinstance(self.range, str):
            if self.range != "per_frame":
                raise ValueError(f"range = {self.range!r} is not allowed; give \"per_frame\" or [lo, hi]")
        else:
            try:
                lo, hi = self.range
            except (TypeError, ValueError):
                raise ValueError(f"range = {self.range!r} is not allowed; give \"per_frame\" or [lo, hi]") from None
            lo = check_range("range[0]", lo)
            hi = check_range("range[1]", hi)
            if not hi > lo:
                raise ValueError(f"range = {list(self.range)!r} is not allowed; give [lo, hi] with hi > lo")
            object.__setattr__(self, "range", (lo, hi))
        if not isinstance(self.tap_counter, bool):
            raise ValueError(f"tap_counter = {self.tap_counter!r} is not allowed; give true or false")
        if self.scale != "auto":
            object.__setattr__(self, "scale", check_int("scale", self.scale, lo=1, hi=64))
        object.__setattr__(self, "replica", check_int("replica", self.replica, lo=0))
        if not isinstance(self.colorbar, bool):
            raise ValueError(f"colorbar = {self.colorbar!r} is not allowed; give true or false")
        if self.style not in SHADINGS:
            raise ValueError(f"style = {self.style!r} is not allowed; choose one of "
                             + ", ".join(f'"{x}"' for x in SHADINGS))

    @property
    def needs_field(self) -> bool:
        """True when a frame needs the field itself, not only its colour indices (relief
        shading, or a colour bar labelled with the frame's range)."""
        return self.style == "relief" or self.colorbar

    def check(self) -> None:
        """Check what needs the optional libraries (the colormap name)."""
        colormap_lut(self.colormap)

    def to_spec(self) -> dict:
        return {"colormap": self.colormap, "range": self.range if isinstance(self.range, str) else list(self.range),
                "tap_counter": self.tap_counter, "scale": self.scale, "replica": self.replica,
                "colorbar": self.colorbar, "style": self.style}

    @property
    def lut(self) -> np.ndarray:
        return colormap_lut(self.colormap)


def pixel_scale(shape: tuple[int, int], scale: str | int) -> tuple[int, int]:
    """(enlarge, shrink): pixels per site, and sites averaged into one pixel."""
    side = max(shape)
    shrink = max(1, math.ceil(side / MAX_FRAME))
    if scale == "auto":
        return (max(1, AUTO_FRAME // side) if shrink == 1 else 1), shrink
    return int(scale), shrink


def frame_size(shape: tuple[int, int], style: "FrameStyle", warn: bool = True) -> tuple[int, int]:
    """(height, width) in pixels of the frames of a lattice ``shape`` in ``style`` (before
    the colour bar). ValueError, naming the scale, where a side would pass FRAME_LIMIT
    pixels (a frame of 2048 sites a side at scale 64 would be 16 GiB); where ``warn``, a
    warning in the log where it passes PLAYABLE_FRAME (what most H.264 players show)."""
    enlarge, shrink = pixel_scale(shape, style.scale)
    h, w = (-(-n // shrink) * enlarge for n in shape)
    h, w = h + h % 2, w + w % 2
    if max(h, w) > FRAME_LIMIT:
        raise ValueError(f"scale = {style.scale!r}: the frames of a {shape[0]} x {shape[1]} lattice would be {w} x {h} "
                         f"pixels, more than {FRAME_LIMIT} a side; give a smaller scale (at most "
                         f"{max(1, FRAME_LIMIT * shrink // max(shape))}), or \"auto\"")
    if warn and max(h, w) > PLAYABLE_FRAME:
        log.warning("frames of %d x %d pixels (scale = %r): most players show H.264 movies up to %d pixels a side",
                    w, h, style.scale, PLAYABLE_FRAME)
    return h, w


def shrink_field(field: np.ndarray, factor: int) -> np.ndarray:
    """Average factor x factor blocks (the lattice is periodic: it is wrapped to a multiple)."""
    if factor == 1:
        return field
    N, M = field.shape
    a = np.pad(field, ((0, -N % factor), (0, -M % factor)), mode="wrap")
    return a.reshape(a.shape[0] // factor, factor, a.shape[1] // factor, factor).mean(axis=(1, 3))


def field_levels(field: np.ndarray, style: FrameStyle) -> np.ndarray:
    """The colour indices of one field (N, M) in this style, before enlarging."""
    _, shrink = pixel_scale(field.shape, style.scale)
    f = shrink_field(np.asarray(field, dtype=np.float64), shrink)
    return color_indices(f, *color_range(f, style.range))


def frame_data(field: np.ndarray, style: FrameStyle) -> np.ndarray:
    """What a movie keeps of one field until it is encoded (``compose`` makes the frame):
    the colour indices (uint8) or, when the style needs the field itself (relief, colour
    bar), the field averaged down to the frame's resolution (float32)."""
    if not style.needs_field:
        return field_levels(field, style)
    _, shrink = pixel_scale(field.shape, style.scale)
    return shrink_field(np.asarray(field, dtype=np.float64), shrink).astype(np.float32)


def hillshade(field: np.ndarray, spacing: float = 1.0, azimuth: float = LIGHT_AZIMUTH,
              altitude: float = LIGHT_ALTITUDE) -> np.ndarray:
    """The lit fraction of a periodic height field, in [0, 1]: the cosine between the
    surface normal and the direction of the light (``azimuth`` degrees clockwise from the
    top of the image, ``altitude`` degrees above the horizon). Heights and ``spacing``
    (the distance between sites) are in the same unit, so slopes are drawn at their true
    angle; a flat surface gets sin(altitude)."""
    h = np.asarray(field, dtype=np.float64)
    east = (np.roll(h, -1, axis=1) - np.roll(h, 1, axis=1)) / (2 * spacing)     # dh/dx, x to the right
    south = (np.roll(h, -1, axis=0) - np.roll(h, 1, axis=0)) / (2 * spacing)    # dh/dy, y downwards
    az, alt = math.radians(azimuth), math.radians(altitude)
    lx, ly, lz = math.cos(alt) * math.sin(az), -math.cos(alt) * math.cos(az), math.sin(alt)
    lit = (-east * lx - south * ly + lz) / np.sqrt(1.0 + east ** 2 + south ** 2)
    return np.clip(lit, 0.0, 1.0)


def shade_rgb(rgb: np.ndarray, lit: np.ndarray, altitude: float = LIGHT_ALTITUDE) -> np.ndarray:
    """Blend colours (..., 3) with the hill shading ``lit`` (...): slopes facing the light
    are lightened towards white, slopes facing away darkened, flat ground keeps its colour."""
    flat = math.sin(math.radians(altitude))
    lit = np.asarray(lit, dtype=np.float64)[..., None]
    c = rgb.astype(np.float64)
    up = c + (255.0 - c) * (0.5 * np.clip((lit - flat) / (1.0 - flat), 0.0, 1.0))
    down = c * (1.0 - 0.6 * np.clip((flat - lit) / flat, 0.0, 1.0))
    return np.clip(np.round(np.where(lit >= flat, up, down)), 0, 255).astype(np.uint8)


def compose(data: np.ndarray, k: int | None, style: FrameStyle, shape: tuple[int, int] | None = None,
            vrange: tuple[float, float] | None = None) -> np.ndarray:
    """Make the frame: enlarge, make the size even (for H.264), shade (relief), draw the
    tap counter and the colour bar. ``data`` is what ``frame_data`` keeps: colour indices
    (uint8) or the field (float). ``shape`` is the lattice's shape (for the scale); by
    default that of ``data``. ``vrange`` overrides the style's colour range (a panel's
    shared range). Returns colour indices (H, W), or RGB (H, W, 3) for relief."""
    shape = shape or data.shape
    enlarge, shrink = pixel_scale(shape, style.scale)
    if max(data.shape) * enlarge > FRAME_LIMIT:
        frame_size(shape, style)                    # raises, naming the scale
    if data.dtype == np.uint8:
        levels, lohi, lit = data, None, None          # colour indices: no field to label or shade
    else:
        lohi = vrange or color_range(data, style.range)
        levels = color_indices(data, *lohi)
        lit = hillshade(data, spacing=shrink) if style.style == "relief" else None

    def big(a):
        a = np.repeat(np.repeat(a, enlarge, axis=0), enlarge, axis=1)
        return np.pad(a, ((0, a.shape[0] % 2), (0, a.shape[1] % 2)), mode="wrap")

    img = big(levels)
    lut = style.lut if lit is not None else None
    if lit is not None:
        img = shade_rgb(lut[img], big(lit))
    if style.tap_counter and k is not None:
        if lut is None:
            draw_label(img, f"k = {k}")
        else:
            draw_label(img, f"k = {k}", fg=lut[WHITE], bg=lut[BLACK])
    if style.colorbar:
        bar = colorbar_strip(img.shape[0], lohi)
        img = np.concatenate([img, bar if lut is None else lut[bar]], axis=1)
    return np.ascontiguousarray(img)


def frame(field: np.ndarray, k: int | None, style: FrameStyle,
          vrange: tuple[float, float] | None = None) -> np.ndarray:
    """The frame of a field (N, M) at tap k: colour indices, or RGB for relief.
    ``vrange`` overrides the style's colour range."""
    data = frame_data(field, style)
    if vrange is not None and data.dtype == np.uint8:
        _, shrink = pixel_scale(field.shape, style.scale)
        data = color_indices(shrink_field(np.asarray(field, dtype=np.float64), shrink), *vrange)
    return compose(data, k, style, field.shape, vrange)


def to_rgb(image: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """The RGB image of a frame: ``lut[index]`` for colour indices; RGB frames as they are."""
    return image if image.ndim == 3 else lut[image]


# ---------------------------------------------------------------- the tap counter and the colour bar
_GLYPHS = {
    "0": ("01110", "10001", "10011", "10101", "11001", "10001", "01110"),
    "1": ("00100", "01100", "00100", "00100", "00100", "00100", "01110"),
    "2": ("01110", "10001", "00001", "00010", "00100", "01000", "11111"),
    "3": ("11111", "00010", "00100", "00010", "00001", "10001", "01110"),
    "4": ("00010", "00110", "01010", "10010", "11111", "00010", "00010"),
    "5": ("11111", "10000", "11110", "00001", "00001", "10001", "01110"),
    "6": ("00110", "01000", "10000", "11110", "10001", "10001", "01110"),
    "7": ("11111", "00001", "00010", "00100", "01000", "01000", "01000"),
    "8": ("01110", "10001", "10001", "01110", "10001", "10001", "01110"),
    "9": ("01110", "10001", "10001", "01111", "00001", "00010", "01100"),
    "k": ("10000", "10000", "10010", "10100", "11000", "10100", "10010"),
    "n": ("00000", "00000", "10110", "11001", "10001", "10001", "10001"),
    "=": ("00000", "00000", "11111", "00000", "11111", "00000", "00000"),
    "-": ("000", "000", "000", "111", "000", "000", "000"),
    ".": ("00", "00", "00", "00", "00", "11", "11"),
    " ": ("000", "000", "000", "000", "000", "000", "000"),
}


def text_scale(height: int) -> int:
    """The pixel size of one glyph cell for a frame ``height`` pixels high (glyphs about 1/24 of it)."""
    return max(1, height // (24 * 7))


def text_width(text: str, s: int) -> int:
    return (sum(len(_GLYPHS[ch][0]) + 1 for ch in text) - 1) * s if text else 0


def draw_text(img: np.ndarray, text: str, y0: int, x0: int, s: int, fg) -> None:
    """Draw ``text`` with its top-left corner at (y0, x0), glyph cells ``s`` pixels, in place."""
    x = x0
    for ch in text:
        g = np.array([[c == "1" for c in row] for row in _GLYPHS[ch]])
        cells = np.kron(g, np.ones((s, s), dtype=bool))
        region = img[y0:y0 + cells.shape[0], x:x + cells.shape[1]]
        region[cells[:region.shape[0], :region.shape[1]]] = fg
        x += (g.shape[1] + 1) * s


def draw_label(img: np.ndarray, text: str, fg=WHITE, bg=BLACK) -> None:
    """Draw ``text`` (digits, "k", "=", " ") in the top-left corner, on a dark box, in place.
    The glyphs are 5x7 pixel cells enlarged to about 1/24 of the frame height, or less
    where the frame is too narrow for that (a strip); nothing where not even 1 fits.
    ``fg`` and ``bg`` are colour indices, or RGB colours for an RGB frame."""
    def fits(s: int) -> bool:
        return s + (7 + 2) * s <= img.shape[0] and s + text_width(text, s) + 2 * s <= img.shape[1]
    s = text_scale(img.shape[0])
    while s > 1 and not fits(s):
        s -= 1
    if not fits(s):
        return          # the frame is too small to hold it
    box_h, box_w = (7 + 2) * s, text_width(text, s) + 2 * s
    y0 = x0 = s
    img[y0:y0 + box_h, x0:x0 + box_w] = bg
    draw_text(img, text, y0 + s, x0 + s, s, fg)


LABEL_CHARS = 6           # the colour bar's labels: at most this many characters ("-12.34", "0.0125")


def nice_ticks(lo: float, hi: float, most: int = 6) -> tuple[list[float], int]:
    """Round values within [lo, hi] for a colour bar: the multiples of a step of 1, 2, 2.5
    or 5 times a power of ten, at most ``most`` of them; and the decimals their labels need."""
    span = hi - lo
    if not span > 0 or not math.isfinite(span):     # a flat field: its one value, with the decimals it needs
        digits = next((d for d in range(7) if math.isfinite(lo) and abs(round(lo, d) - lo) <= 1e-6 * max(1.0, abs(lo))),
                      0)
        return [lo], digits
    for e in range(math.floor(math.log10(span)) - 2, math.floor(math.log10(span)) + 2):
        for m in (1, 2, 2.5, 5):
            step = m * 10.0 ** e
            first, last = math.ceil(lo / step - 1e-9), math.floor(hi / step + 1e-9)
            if last - first + 1 <= most:
                digits = max(0, -e + (1 if m == 2.5 else 0))
                return [i * step for i in range(first, last + 1)], digits
    return [lo, hi], 0


def tick_text(values, digits: int) -> list[str]:
    """Labels of colour-bar ticks with ``digits`` decimals (fewer if one would be longer
    than LABEL_CHARS characters); no "-0"."""
    while True:
        out = []
        for v in values:
            t = f"{v:.{digits}f}"
            out.append(f"{0:.{digits}f}" if float(t) == 0 else t)
        if digits == 0 or max(len(t) for t in out) <= LABEL_CHARS:
            return out
        digits -= 1


def colorbar_strip(height: int, lohi: tuple[float, float] | None, ticks: int = 6) -> np.ndarray:
    """A colour bar as colour indices (height, width), on white: the levels from the top
    (hi) to the bottom (lo), framed in black, with at most ``ticks`` round values of the
    range ``lohi`` marked and labelled (no labels when it is None) and "n" (grains per
    site) above it. Its width
    depends on ``height`` only, and is even."""
    s = text_scale(height)
    pad = max(2, height // 64)
    top, bottom = pad + 9 * s + pad, pad + 4 * s          # room for "n" above and half a label below
    bar_w = max(6, height // 24)
    y0, y1 = top, height - bottom                          # rows of the bar
    values: list[float] = []
    labels: list[str] = []
    if lohi is not None:
        lo, hi = lohi
        values, digits = nice_ticks(lo, hi, ticks)
        labels = tick_text(values, digits)
    label_w = text_width("0" * LABEL_CHARS, s)          # the same width whatever the range
    width = pad + bar_w + 2 * s + s + label_w + pad
    width += width % 2
    strip = np.full((height, width), WHITE, dtype=np.uint8)
    if y1 - y0 < 8:
        return strip                                       # no room for a bar
    x0, x1 = pad, pad + bar_w
    rows = np.arange(y0, y1)
    lv = np.round((y1 - 1 - rows) * ((NCOLORS - 1) / max(1, y1 - 1 - y0))).astype(np.uint8)
    strip[y0:y1, x0:x1] = lv[:, None]
    strip[y0 - 1, x0 - 1:x1 + 1] = BLACK
    strip[y1, x0 - 1:x1 + 1] = BLACK
    strip[y0 - 1:y1 + 1, x0 - 1] = BLACK
    strip[y0 - 1:y1 + 1, x1] = BLACK
    draw_text(strip, "n", pad, x0, s, BLACK)
    for v, t in zip(values, labels):
        y = round(y1 - 1 - (y1 - 1 - y0) * ((v - lo) / (hi - lo) if hi > lo else 0.5))
        strip[y:y + max(1, s // 2), x1:x1 + 2 * s] = BLACK
        draw_text(strip, t, max(0, y - (7 * s) // 2), x1 + 3 * s, s, BLACK)
    return strip


# ---------------------------------------------------------------- files
def _pil_image():
    """Pillow's Image module, imported with signals held (``signals.held``)."""
    from .signals import held
    with held():
        from PIL import Image
    return Image


def write_png(path, rgb: np.ndarray) -> None:
    """Write an RGB image (H, W, 3) as a PNG, atomically."""
    Image = _pil_image()
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(rgb)).save(tmp, format="PNG")


def read_png(path) -> np.ndarray:
    """An RGB PNG as a (H, W, 3) uint8 array."""
    Image = _pil_image()
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def ffmpeg_exe() -> str | None:
    """The ffmpeg that imageio-ffmpeg uses (bundled, or IMAGEIO_FFMPEG_EXE), or None."""
    try:
        import imageio_ffmpeg
        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return None


def check_suffix(path, kind: str, allowed) -> None:
    """A ValueError naming ``path`` unless its suffix is one of ``allowed`` (``kind``: "movie", "figure")."""
    suffix = Path(path).suffix.lower()
    if suffix not in allowed:
        raise ValueError(f"{kind} file {str(path)!r}: the suffix {suffix or '(none)'!r} is not allowed; "
                         f"choose one of {', '.join(allowed)}")


def check_movie_path(path) -> None:
    check_suffix(path, "movie", MOVIE_FORMATS)
    blocked = file_in_the_way(Path(path).parent)
    if blocked is not None:
        raise ValueError(f"{path}: cannot write the movie there: {blocked} is a file, not a folder")


def write_movie(path, frames: Iterable[np.ndarray], lut: np.ndarray, fps: float = 10,
                quality: float = 7) -> Path:
    """Encode frames (colour indices, or RGB for relief; all of one even width and height)
    as MP4 (H.264, yuv420p, through the ffmpeg of imageio-ffmpeg) or GIF (palette frames,
    through Pillow). The movie is written under a temporary name next to ``path`` and
    renamed onto ``path`` only once the encoder has finished without error, so a failed
    encoding (a full disk, a killed ffmpeg) leaves no movie under its final name, and an
    older movie there stays as it was. Without an ffmpeg an MP4 falls back to a GIF next
    to it (with a warning). Returns the path written."""
    path = Path(path)
    check_movie_path(path)
    if path.suffix.lower() == ".mp4":
        exe = ffmpeg_exe()
        if exe is None:
            gif = path.with_suffix(".gif")
            log.warning("no ffmpeg found (imageio-ffmpeg bundles one: pip install imageio-ffmpeg, or set "
                        "IMAGEIO_FFMPEG_EXE); writing %s instead of %s", gif, path)
            return write_movie(gif, frames, lut, fps, quality)
        _write_mp4(path, iter(frames), lut, fps, quality, exe)
    else:
        _write_gif(path, iter(frames), lut, fps)
    return path


class MovieError(OSError):
    """A movie that could not be encoded (an OSError); the message names the file and says
    what the encoder said."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def ffmpeg_command(exe: str, size: tuple[int, int], fps: float, quality: float, out) -> list[str]:
    """The ffmpeg command that encodes raw RGB frames from stdin as H.264 (yuv420p):
    the command of ``imageio_ffmpeg.write_frames`` for these settings, so movies are the
    same bytes as before. ``quality`` 1..10 maps to the crf 51 * (1 - quality / 10)."""
    crf = int((1 - quality / 10.0) * 51)
    return [exe, "-y", "-f", "rawvideo", "-vcodec", "rawvideo", "-s", f"{size[0]:d}x{size[1]:d}",
            "-pix_fmt", "rgb24", "-r", str(Fraction(fps).limit_denominator()), "-i", "-", "-an",
            "-vcodec", "libx264", "-pix_fmt", "yuv420p", "-crf", str(crf), "-v", "error", str(out)]


def _write_mp4(path: Path, frames: Iterator[np.ndarray], lut, fps, quality, exe: str) -> None:
    first = next(frames, None)
    if first is None:
        raise ValueError(f"{path}: no frames to write")
    H, W = first.shape[:2]
    if H % 2 or W % 2:
        raise ValueError(f"{path}: frame size {W}x{H} must be even for H.264 with yuv420p")
    with atomic_path(path) as tmp, tempfile.TemporaryFile() as errors:
        # ffmpeg in its own session: a Ctrl-C at the terminal reaches the run, which then
        # stops ffmpeg itself; its messages go to a file (no pipe to fill up)
        kw = {"creationflags": 0x00000200} if sys.platform.startswith("win") else {"start_new_session": True}
        proc = subprocess.Popen(ffmpeg_command(exe, (W, H), fps, quality, tmp), stdin=subprocess.PIPE,
                                stdout=subprocess.DEVNULL, stderr=errors, **kw)
        try:
            try:
                proc.stdin.write(np.ascontiguousarray(to_rgb(first, lut)).tobytes())
                for img in frames:
                    if img.shape[:2] != (H, W):
                        raise ValueError(f"{path}: frame size {img.shape[1]}x{img.shape[0]} differs from {W}x{H}")
                    proc.stdin.write(np.ascontiguousarray(to_rgb(img, lut)).tobytes())
                proc.stdin.close()
            except (BrokenPipeError, ConnectionResetError):
                pass                # ffmpeg stopped early: its exit status and message say why
            rc = proc.wait()
        except BaseException:
            proc.kill()
            proc.wait()
            raise
        finally:
            with contextlib.suppress(OSError):
                proc.stdin.close()
        if rc != 0:
            errors.seek(0)
            said = [ln.strip() for ln in errors.read().decode("utf-8", "replace").splitlines() if ln.strip()]
            why = f"exit status {rc}" if rc > 0 else f"killed by signal {-rc}"
            raise MovieError(f"{path}: ffmpeg failed ({why}" + (f": {said[-1]}" if said else "")
                          + f"); the movie was not written (a full disk? {path.parent} needs room for it)")


def _rgb_palette_image(img: np.ndarray):
    """A palette image of an RGB frame (a relief frame in a GIF): Pillow's median cut, no dithering."""
    Image = _pil_image()
    return Image.fromarray(np.ascontiguousarray(img)).quantize(256, method=Image.Quantize.MEDIANCUT,
                                                                  dither=Image.Dither.NONE)


def _write_gif(path: Path, frames: Iterator[np.ndarray], lut, fps) -> None:
    Image = _pil_image()
    palette = lut.reshape(-1).tolist()
    images = []
    for img in frames:
        if img.ndim == 3:
            images.append(_rgb_palette_image(img))
            continue
        im = Image.fromarray(img)
        im.putpalette(palette)
        images.append(im)
    if not images:
        raise ValueError(f"{path}: no frames to write")
    with atomic_path(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], loop=0,
                       duration=max(20, round(1000 / fps)), optimize=False)
