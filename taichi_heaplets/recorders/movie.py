"""Movies and still images of the field.

``Movie`` keeps the colour indices of each scheduled tap (N x M bytes, under
``frames_dir`` when given, so an interrupted run continues its movie exactly) and
encodes them at the end of the run: MP4 (H.264, yuv420p) or GIF, by the file's suffix.
``Stills`` writes one PNG per scheduled tap, and optionally all of them side by side.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .. import render
from .base import Recorder, host_field
from .files import write_npy
from .schedule import Schedule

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


class Movie(Recorder):
    """A movie of the field at scheduled taps.

    path        the movie file: ``.mp4`` (H.264, yuv420p, even frame size) or ``.gif``.
    style       a render.FrameStyle (colormap, fixed or per-frame range, tap counter, scale).
    fps         frames per second; quality: 1..10 (the H.264 quality of imageio-ffmpeg).
    frames_dir  where the frames are kept until the movie is encoded (None: in memory).
    """

    def __init__(self, path, schedule: Schedule, style: render.FrameStyle | None = None, *, fps: float = 10,
                 quality: float = 7, frames_dir=None, start: bool = True):
        super().__init__(schedule, start=start)
        self.path = Path(path)
        render.check_movie_path(self.path)
        self.style = style or render.FrameStyle()
        self.fps = fps
        self.quality = quality
        self.frames_dir = Path(frames_dir) if frames_dir is not None else None
        self._memory: list[tuple[int, np.ndarray]] = []
        self._lattice: tuple[int, int] | None = None
        self.written: Path | None = None

    def open(self, sim) -> None:
        self.style.check()
        self._lattice = sim.lattice
        if self.frames_dir is not None:
            self.frames_dir.mkdir(parents=True, exist_ok=True)

    def handle(self, sim, record) -> None:
        levels = render.field_levels(host_field(sim, self.style.replica), self.style)
        if self.frames_dir is None:
            self._memory.append((sim.k, levels))
        else:
            write_npy(self.frames_dir / f"k{sim.k:07d}.npy", levels)

    def frames(self) -> list[tuple[int, np.ndarray]]:
        """(k, colour indices before enlarging) of every frame so far."""
        if self.frames_dir is None:
            return list(self._memory)
        return [(k, np.load(p)) for k, p in _listed(self.frames_dir, "npy")]

    def finalize(self, sim) -> None:
        frames = self.frames()
        if not frames:
            return
        composed = (render.compose(levels, k, self.style, self._lattice) for k, levels in frames)
        self.written = render.write_movie(self.path, composed, self.style.lut, self.fps, self.quality)

    def resume_at(self, k: int) -> None:
        super().resume_at(k)
        if self.frames_dir is not None:
            for kk, p in _listed(self.frames_dir, "npy"):
                if kk > k:
                    p.unlink()

    def outputs(self) -> list[str]:
        return [str(self.path)]


class Stills(Recorder):
    """PNG images of the field at scheduled taps: ``directory/k0000012.png``.

    panel   also write ``directory/panel.png``: every still side by side (like the
            paper's figures), rewritten at the end of each run.
    """

    def __init__(self, directory, schedule: Schedule, style: render.FrameStyle | None = None, *,
                 panel: bool = False, start: bool = True):
        super().__init__(schedule, start=start)
        self.directory = Path(directory)
        self.style = style or render.FrameStyle()
        self.panel = panel

    def open(self, sim) -> None:
        self.style.check()
        self.directory.mkdir(parents=True, exist_ok=True)

    def handle(self, sim, record) -> None:
        img = render.frame(host_field(sim, self.style.replica), sim.k, self.style)
        render.write_png(self.directory / f"k{sim.k:07d}.png", render.to_rgb(img, self.style.lut))

    def stills(self) -> list[tuple[int, Path]]:
        return _listed(self.directory, "png")

    def finalize(self, sim) -> None:
        stills = self.stills()
        if self.panel and stills:
            render.write_png(self.directory / "panel.png", render.panel([render.read_png(p) for _, p in stills]))

    def resume_at(self, k: int) -> None:
        super().resume_at(k)
        for kk, p in self.stills():
            if kk > k:
                p.unlink()

    def outputs(self) -> list[str]:
        return [str(self.directory)]


def movie_from_snapshots(run_dir, path, style: render.FrameStyle | None = None, *, fps: float = 10,
                         quality: float = 7) -> tuple[int, Path]:
    """Encode the snapshots of a run folder (``RUN_DIR/snapshots/*.npz``) as a movie.
    Returns (number of frames, path written)."""
    from .snapshots import list_snapshots
    style = style or render.FrameStyle()
    snaps = list_snapshots(Path(run_dir) / "snapshots")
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
