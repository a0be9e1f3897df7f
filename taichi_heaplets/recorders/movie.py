"""Movies, still images and the metrics figure of a run.

``Movie`` keeps the colour indices of each scheduled tap (N x M bytes; the field itself,
as float32, for a relief style or a colour bar), under ``frames_dir`` when given, so an
interrupted run continues its movie exactly, and encodes them at the end of the run:
MP4 (H.264, yuv420p) or GIF, by the file's suffix. ``Stills`` writes one PNG per
scheduled tap, and optionally ``panel.png``: all of them side by side on one colour
range, with a colour bar. ``MetricsFigure`` draws ``metrics.png`` (V(k), l(k), the
iterations per tap) at the end of each run.
"""
from __future__ import annotations

import logging
import re
from dataclasses import fields
from pathlib import Path

import numpy as np

from .. import render
from ..params import MOVIE_FPS_RANGE, MOVIE_QUALITY_RANGE
from .base import Recorder, host_field
from .files import write_npy
from .metrics import Metrics
from .progress import counted
from .registry import (BuildContext, Option, RecorderKind, RecorderSpec, boolean, check_range, filename, frames_name,
                       number, register)
from .schedule import Schedule

log = logging.getLogger("taichi_heaplets")

_FRAME = re.compile(r"^k(\d+)\.(npy|png)$")


def _listed(directory: Path, suffix: str) -> list[tuple[int, Path]]:
    if not directory.is_dir():
        return []
    out = []
    for p in directory.iterdir():
        m = _FRAME.match(p.name)
        if m and m.group(2) == suffix:
            out.append((int(m.group(1)), p))
    return sorted(out)


def _load_frame(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise ValueError(f"{path}: a damaged movie frame ({e})") from None


def check_fps(value, name: str = "fps") -> float:
    """A movie's frames per second, in (0, 120] (params.MOVIE_FPS_RANGE)."""
    return check_range(name, value, lo=MOVIE_FPS_RANGE[0], hi=MOVIE_FPS_RANGE[1], lo_open=True)


def check_quality(value, name: str = "quality") -> float:
    """A movie's H.264 quality, in [1, 10] (params.MOVIE_QUALITY_RANGE)."""
    return check_range(name, value, lo=MOVIE_QUALITY_RANGE[0], hi=MOVIE_QUALITY_RANGE[1])


def _framed(name: str, sim, style: render.FrameStyle, warn: bool) -> tuple[int, int]:
    """The lattice of ``sim``, once ``style``'s colormap and frame size are checked for it
    (``render.frame_size``; ValueError prefixed with the recorder's ``name``)."""
    style.check()
    try:
        render.frame_size(sim.lattice, style, warn=warn)
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None
    return sim.lattice


class Movie(Recorder):
    """A movie of the field at scheduled taps.

    path        the movie file: ``.mp4`` (H.264, yuv420p, even frame size) or ``.gif``.
    style       a render.FrameStyle (colormap, fixed or per-frame range, tap counter, scale,
                colour bar, flat or relief).
    fps         frames per second; quality: 1..10 (the H.264 quality of imageio-ffmpeg).
    frames_dir  where the frames are kept until the movie is encoded (None: in memory).
    progress    a bar of the frames encoded at the end of the run: True, False, or None
                (only when stderr is a terminal).
    """

    def __init__(self, path, schedule: Schedule, style: render.FrameStyle | None = None, *, fps: float = 10,
                 quality: float = 7, frames_dir=None, start: bool = True, progress: bool | None = False):
        super().__init__(schedule, start=start)
        self.path = Path(path)
        render.check_movie_path(self.path)
        self.style = style or render.FrameStyle()
        self.fps, self.quality = check_fps(fps), check_quality(quality)
        self.frames_dir = Path(frames_dir) if frames_dir is not None else None
        self.progress = progress
        self._memory: list[tuple[int, np.ndarray]] = []
        self._lattice: tuple[int, int] | None = None
        self.written: Path | None = None

    def open(self, sim) -> None:
        self._lattice = _framed(self.path.name, sim, self.style, warn=True)
        if self.frames_dir is not None:
            self.frames_dir.mkdir(parents=True, exist_ok=True)

    def handle(self, sim, record) -> None:
        data = render.frame_data(host_field(sim, self.style.replica), self.style)
        if self.frames_dir is None:
            self._memory.append((sim.k, data))
        else:
            write_npy(self.frames_dir / f"k{sim.k:07d}.npy", data)

    def frames(self) -> list[tuple[int, np.ndarray]]:
        """(k, ``render.frame_data``: colour indices or the field, before enlarging) of every frame so far."""
        if self.frames_dir is None:
            return list(self._memory)
        return [(k, _load_frame(p)) for k, p in _listed(self.frames_dir, "npy")]

    def finalize(self, sim) -> None:
        frames = self.frames()
        if not frames:
            return
        log.info("encoding %s: %d frames", self.path.name, len(frames))
        composed = (render.compose(levels, k, self.style, self._lattice) for k, levels in frames)
        composed = counted(composed, len(frames), f"encoding {self.path.name}", "frame", self.progress)
        self.written = render.write_movie(self.path, composed, self.style.lut, self.fps, self.quality)

    def resume_at(self, k: int) -> None:
        super().resume_at(k)
        if self.frames_dir is not None:
            for kk, p in _listed(self.frames_dir, "npy"):
                if kk > k:
                    p.unlink()

    def outputs(self) -> list[str]:
        return [str(self.written or self.path)]         # a .gif where no ffmpeg wrote the .mp4


class Stills(Recorder):
    """PNG images of the field at scheduled taps: ``directory/k0000012.png``.

    panel       also write ``directory/panel.png``: every still side by side (like the
                paper's figures) on one colour range (the style's fixed range, or the
                lowest to the highest n of all the stills) with a colour bar labelled
                n (grains per site), rewritten at the end of each run.
    fields_dir  where the panel's fields are kept (float32, at the stills' resolution)
                until it is drawn (None: in memory, for this recorder's runs only).
    title       the panel's title before the shown replica's A and the lattice (a scene's
                name; None: those alone).
    """

    def __init__(self, directory, schedule: Schedule, style: render.FrameStyle | None = None, *,
                 panel: bool = False, fields_dir=None, title: str | None = None, start: bool = True):
        super().__init__(schedule, start=start)
        self.directory = Path(directory)
        self.style = style or render.FrameStyle()
        self.panel = panel
        self.title = title
        self.fields_dir = Path(fields_dir) if fields_dir is not None else None
        self._memory: dict[int, np.ndarray] = {}
        self._lattice: tuple[int, int] | None = None

    def open(self, sim) -> None:
        self._lattice = _framed(self.directory.name, sim, self.style, warn=False)     # a still is no H.264 movie
        self.directory.mkdir(parents=True, exist_ok=True)
        if self.panel and self.fields_dir is not None:
            self.fields_dir.mkdir(parents=True, exist_ok=True)

    def handle(self, sim, record) -> None:
        field = host_field(sim, self.style.replica)
        img = render.frame(field, sim.k, self.style)
        render.write_png(self.directory / f"k{sim.k:07d}.png", render.to_rgb(img, self.style.lut))
        if self.panel:
            _, shrink = render.pixel_scale(field.shape, self.style.scale)
            kept = render.shrink_field(np.asarray(field, dtype=np.float64), shrink).astype(np.float32)
            if self.fields_dir is None:
                self._memory[sim.k] = kept
            else:
                write_npy(self.fields_dir / f"k{sim.k:07d}.npy", kept)

    def stills(self) -> list[tuple[int, Path]]:
        return _listed(self.directory, "png")

    def fields(self) -> list[tuple[int, np.ndarray]]:
        """(k, field at the stills' resolution) of every still of the panel so far."""
        if self.fields_dir is None:
            return sorted(self._memory.items())
        return [(k, np.load(p)) for k, p in _listed(self.fields_dir, "npy")]

    def finalize(self, sim) -> None:
        if not self.panel:
            return
        fields = self.fields()
        missing = sorted({k for k, _ in self.stills()} - {k for k, _ in fields})
        if missing:
            log.warning("%s: stills at k = %s have no field kept; panel.png leaves them out",
                        self.directory, ", ".join(map(str, missing)))
        if fields:
            from .. import plots
            plots.panel_figure(self.directory / "panel.png", fields, self.style, self._lattice or sim.lattice,
                               self.panel_title(sim))

    def panel_title(self, sim) -> str:
        """The panel's title: ``title`` (a scene's name), the shown replica's A, the lattice."""
        r = self.style.replica
        N, M = self._lattice or sim.lattice
        who = f"replica {r}, " if sim.replicas > 1 else ""
        return (f"{self.title}: " if self.title else "") + \
            f"{who}A = {sim.models[r].tapping_intensity:g}, {N} x {M}"

    def resume_at(self, k: int) -> None:
        super().resume_at(k)
        for kk, p in self.stills() + (_listed(self.fields_dir, "npy") if self.fields_dir else []):
            if kk > k:
                p.unlink()

    def outputs(self) -> list[str]:
        return [str(self.directory)]


def _has_taps(table: Path) -> bool:
    """Whether a metrics table has a row after the initial state (k > 0)."""
    import csv
    with open(table, newline="") as f:
        return any(row.get("k") not in (None, "", "0") for row in csv.DictReader(f))


class MetricsFigure(Recorder):
    """``metrics.png`` at the end of each run: V(k) and l(k) on log-log axes (with the
    power-law fit of V, ``analysis``) and the relaxation's iterations per tap, drawn from
    the metrics table ``table``.

    keep_table  write that table too, every tap (for a run whose scene records no metrics);
                otherwise another recorder (``Metrics``, listed first) writes it.
    A figure that cannot be drawn is a warning, not a failed run.
    """

    def __init__(self, path, table, *, keep_table: bool = False, title: str | None = None, start: bool = True):
        super().__init__(Schedule(every=1), start=start)
        self.path = Path(path)
        self.table = Path(table)
        self.title = title
        self._metrics = Metrics(self.table, start=start) if keep_table else None

    def initialize(self, sim) -> None:
        if self._metrics is not None:
            self._metrics.initialize(sim)

    def due(self, k: int) -> bool:
        return self._metrics is not None and self._metrics.due(k)

    def handle(self, sim, record) -> None:
        self._metrics.handle(sim, record)

    def flush(self) -> None:
        """Write the table it keeps, as every table is written before a checkpoint."""
        if self._metrics is not None:
            self._metrics.flush()

    def finalize(self, sim) -> None:
        if self._metrics is not None:
            self._metrics.finalize(sim)
        if not self.table.is_file():
            return
        if not _has_taps(self.table):      # the initial state alone: nothing on a log k axis
            log.info("%s is drawn once the run has taps to show", self.path)
            return
        try:
            from .. import plots
            plots.metrics_figure(self.table, self.path, title=self.title)
        except Exception as e:      # the figure is a view of the table: the run stands without it
            log.warning("%s was not drawn: %s: %s", self.path, type(e).__name__, e)

    def resume_at(self, k: int) -> None:
        super().resume_at(k)
        if self._metrics is not None:
            self._metrics.resume_at(k)

    def outputs(self) -> list[str]:
        return [str(self.path)]


def movie_from_snapshots(run_dir, path, style: render.FrameStyle | None = None, *, fps: float = 10,
                         quality: float = 7) -> tuple[int, Path]:
    """Encode the snapshots of a run folder (``RUN_DIR/snapshots/*.npz``) as a movie.
    Returns (number of frames, path written)."""
    from .snapshots import SNAPSHOTS_DIR, list_snapshots
    style = style or render.FrameStyle()
    fps, quality = check_fps(fps), check_quality(quality)
    snaps = list_snapshots(Path(run_dir) / SNAPSHOTS_DIR)
    if not snaps:
        raise ValueError(f"{run_dir}: no snapshots to make a movie from (the scene needs [record.snapshots])")

    def frames():
        for k, p in snaps:
            with np.load(p, allow_pickle=False) as f:
                heights = f["heights"]
            if not 0 <= style.replica < heights.shape[0]:
                raise ValueError(f"replica = {style.replica} is out of range; allowed: [0, {heights.shape[0] - 1}]")
            yield render.frame(heights[style.replica], k, style)

    written = render.write_movie(path, frames(), style.lut, fps, quality)
    return len(snaps), written


# ---------------------------------------------------------------- scene options
class StyleOption(Option):
    """The frame style of a movie or stills: every ``render.FrameStyle`` field is a key of
    the recorder's table (colormap, range, tap_counter, scale, replica, colorbar, style)."""

    def __init__(self):
        super().__init__(render.FrameStyle())

    def read(self, table, name: str, replicas: int | None) -> render.FrameStyle:
        keys = tuple(f.name for f in fields(render.FrameStyle))
        kwargs = {k: table.data[k] for k in keys if k in table.data}
        table.used.update(keys)
        try:
            if isinstance(kwargs.get("range"), list):
                for i, value in enumerate(kwargs["range"]):
                    number(f"range[{i}]", value)
            style = render.FrameStyle(**kwargs)
            style.check()
        except ValueError as e:
            table.fail(str(e))
        if style.replica >= (replicas or 1):
            table.fail(f"replica = {style.replica} is out of range; allowed: [0, {(replicas or 1) - 1}]")
        return style


def _movie(spec: RecorderSpec, context: BuildContext) -> Movie:
    o = spec.options
    return Movie(context.directory / o["file"], spec.schedule, o["style"], fps=o["fps"], quality=o["quality"],
                 frames_dir=context.frames / frames_name(o["file"]), start=context.start,
                 progress=context.progress)


def _stills(spec: RecorderSpec, context: BuildContext) -> Stills:
    o = spec.options
    return Stills(context.directory / o["folder"], spec.schedule, o["style"], panel=o["panel"],
                  fields_dir=context.frames / "stills" / o["folder"], title=context.title, start=context.start)


register(RecorderKind(
    "movie", _movie, rank=20, many=True, writes="file", pictures=True,
    options={"file": Option("movie.mp4", lambda n, v: filename(n, v, render.MOVIE_FORMATS)),
             "fps": Option(10.0, lambda n, v: check_fps(v, n)),
             "quality": Option(7.0, lambda n, v: check_quality(v, n)),
             "style": StyleOption()}))
register(RecorderKind(
    "stills", _stills, rank=30, many=True, writes="folder", pictures=True,
    options={"folder": Option("stills", filename), "panel": Option(False, boolean), "style": StyleOption()}))
