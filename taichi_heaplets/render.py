"""Frames from the height field: colour indices through a lookup table, no pyplot.

A frame is a uint8 image of colour indices: 0..253 map the field through a colormap
(``colormap_lut``), 254 and 255 are black and white for the tap counter. MP4 frames
are ``lut[index]`` (RGB); GIF frames are palette images with the same table, so both
show exactly the same colours. matplotlib (for the colormap tables), Pillow and
imageio-ffmpeg are imported only when a frame or a movie is made.
"""
from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from .params import check_int, check_range
from .recorders.files import atomic_path

log = logging.getLogger("taichi_heaplets")

NCOLORS = 254             # colour levels of the field
BLACK, WHITE = 254, 255   # palette entries of the tap counter
AUTO_FRAME = 512          # "auto" scale: small lattices are enlarged to about this many pixels
MAX_FRAME = 2048          # larger lattices are averaged down to at most this many pixels
MOVIE_FORMATS = (".mp4", ".gif")


# ---------------------------------------------------------------- colours
@functools.lru_cache(maxsize=None)
def colormap_lut(name: str) -> np.ndarray:
    """The (256, 3) uint8 palette of a matplotlib colormap: 254 levels, then black, white."""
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
    """

    colormap: str = "viridis"
    range: str | tuple[float, float] = "per_frame"
    tap_counter: bool = True
    scale: str | int = "auto"
    replica: int = 0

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

    def check(self) -> None:
        """Check what needs the optional libraries (the colormap name)."""
        colormap_lut(self.colormap)

    def to_spec(self) -> dict:
        return {"colormap": self.colormap, "range": self.range if isinstance(self.range, str) else list(self.range),
                "tap_counter": self.tap_counter, "scale": self.scale, "replica": self.replica}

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


def compose(levels: np.ndarray, k: int | None, style: FrameStyle, shape: tuple[int, int] | None = None
            ) -> np.ndarray:
    """Enlarge the colour indices, make the size even (for H.264) and draw the tap counter.
    ``shape`` is the lattice's shape (for the scale); by default that of ``levels``."""
    enlarge, _ = pixel_scale(shape or levels.shape, style.scale)
    img = np.repeat(np.repeat(levels, enlarge, axis=0), enlarge, axis=1)
    img = np.pad(img, ((0, img.shape[0] % 2), (0, img.shape[1] % 2)), mode="wrap")
    if style.tap_counter and k is not None:
        draw_label(img, f"k = {k}")
    return np.ascontiguousarray(img)


def frame(field: np.ndarray, k: int | None, style: FrameStyle) -> np.ndarray:
    """The colour-index frame of a field (N, M) at tap k."""
    return compose(field_levels(field, style), k, style, field.shape)


def to_rgb(index_image: np.ndarray, lut: np.ndarray) -> np.ndarray:
    return lut[index_image]


def panel(images: list[np.ndarray], gap: int = 8) -> np.ndarray:
    """RGB images (H, W, 3) side by side on white, separated by ``gap`` pixels."""
    h = max(im.shape[0] for im in images)
    parts = []
    for i, im in enumerate(images):
        if i:
            parts.append(np.full((h, gap, 3), 255, dtype=np.uint8))
        parts.append(np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0)), constant_values=255))
    return np.concatenate(parts, axis=1)


# ---------------------------------------------------------------- the tap counter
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
    "=": ("00000", "00000", "11111", "00000", "11111", "00000", "00000"),
    " ": ("000", "000", "000", "000", "000", "000", "000"),
}


def draw_label(img: np.ndarray, text: str, fg: int = WHITE, bg: int = BLACK) -> None:
    """Draw ``text`` (digits, "k", "=", " ") in the top-left corner, on a dark box, in place.
    The glyphs are 5x7 pixel cells enlarged to about 1/24 of the frame height."""
    s = max(1, img.shape[0] // (24 * 7))
    glyphs = [np.array([[c == "1" for c in row] for row in _GLYPHS[ch]]) for ch in text]
    width = sum(g.shape[1] + 1 for g in glyphs) - 1
    box_h, box_w = (7 + 2) * s, (width + 2) * s
    y0 = x0 = s
    if y0 + box_h > img.shape[0] or x0 + box_w > img.shape[1]:
        return          # the frame is too small to hold it
    img[y0:y0 + box_h, x0:x0 + box_w] = bg
    x = x0 + s
    for g in glyphs:
        big = np.kron(g, np.ones((s, s), dtype=bool))
        region = img[y0 + s:y0 + s + big.shape[0], x:x + big.shape[1]]
        region[big] = fg
        x += (g.shape[1] + 1) * s


# ---------------------------------------------------------------- files
def write_png(path, rgb: np.ndarray) -> None:
    """Write an RGB image (H, W, 3) as a PNG, atomically."""
    from PIL import Image
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(rgb)).save(tmp, format="PNG")


def read_png(path) -> np.ndarray:
    """An RGB PNG as a (H, W, 3) uint8 array."""
    from PIL import Image
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def ffmpeg_exe() -> str | None:
    """The ffmpeg that imageio-ffmpeg uses (bundled, or IMAGEIO_FFMPEG_EXE), or None."""
    try:
        import imageio_ffmpeg
        return imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError):
        return None


def check_movie_path(path) -> None:
    suffix = Path(path).suffix.lower()
    if suffix not in MOVIE_FORMATS:
        raise ValueError(f"movie file {str(path)!r}: the suffix {suffix or '(none)'!r} is not allowed; "
                         f"choose one of {', '.join(MOVIE_FORMATS)}")


def write_movie(path, frames: Iterable[np.ndarray], lut: np.ndarray, fps: float = 10,
                quality: float = 7) -> Path:
    """Encode colour-index frames (same size, even width and height) as MP4 (H.264,
    yuv420p, through imageio-ffmpeg) or GIF (palette frames, through Pillow), atomically.
    Without an ffmpeg an MP4 falls back to a GIF next to it (with a warning). Returns
    the path written."""
    path = Path(path)
    check_movie_path(path)
    if path.suffix.lower() == ".mp4":
        if ffmpeg_exe() is None:
            gif = path.with_suffix(".gif")
            log.warning("no ffmpeg found (imageio-ffmpeg bundles one: pip install imageio-ffmpeg, or set "
                        "IMAGEIO_FFMPEG_EXE); writing %s instead of %s", gif, path)
            return write_movie(gif, frames, lut, fps, quality)
        _write_mp4(path, iter(frames), lut, fps, quality)
    else:
        _write_gif(path, iter(frames), lut, fps)
    return path


def _write_mp4(path: Path, frames: Iterator[np.ndarray], lut, fps, quality) -> None:
    import imageio_ffmpeg
    first = next(frames, None)
    if first is None:
        raise ValueError(f"{path}: no frames to write")
    H, W = first.shape
    if H % 2 or W % 2:
        raise ValueError(f"{path}: frame size {W}x{H} must be even for H.264 with yuv420p")
    with atomic_path(path) as tmp:
        writer = imageio_ffmpeg.write_frames(str(tmp), (W, H), fps=fps, codec="libx264", pix_fmt_in="rgb24",
                                             pix_fmt_out="yuv420p", quality=quality, macro_block_size=2,
                                             ffmpeg_log_level="error")
        writer.send(None)
        try:
            writer.send(np.ascontiguousarray(lut[first]))
            for img in frames:
                if img.shape != (H, W):
                    raise ValueError(f"{path}: frame size {img.shape[1]}x{img.shape[0]} differs from {W}x{H}")
                writer.send(np.ascontiguousarray(lut[img]))
        finally:
            writer.close()


def _write_gif(path: Path, frames: Iterator[np.ndarray], lut, fps) -> None:
    from PIL import Image
    palette = lut.reshape(-1).tolist()
    images = []
    for img in frames:
        im = Image.fromarray(img)
        im.putpalette(palette)
        images.append(im)
    if not images:
        raise ValueError(f"{path}: no frames to write")
    with atomic_path(path) as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], loop=0,
                       duration=max(20, round(1000 / fps)), optimize=False)
