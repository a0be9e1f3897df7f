"""heaplets movie RUN_DIR -o FILE: a movie from the snapshots of a run, or from its kept frames."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..params import MOVIE_FPS_RANGE as FPS_RANGE, MOVIE_QUALITY_RANGE as QUALITY_RANGE
from . import UsageError, path_arg

SCALE_RANGE = (1, 64)
DEFAULT_FPS, DEFAULT_QUALITY = 10.0, 7.0
SHADINGS = ("flat", "relief")       # render.SHADINGS (render is imported when the command runs)


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("movie", help="make a movie from the snapshots (or the kept frames) of a run",
                       description="Encode the snapshots of a run folder as a movie: MP4 (H.264, yuv420p) "
                                   "or GIF, by the suffix of FILE. A run without snapshots that recorded a "
                                   "movie keeps its frames (frames/): the movie is then made from the frames "
                                   "of the scene's first movie, which hold one replica (--replica does not "
                                   "apply) and, unless that movie has a colour bar or relief, their colours "
                                   "(--range, --per-frame, --colorbar and --style relief do not apply). The "
                                   "style, fps and quality default to those of the scene's first movie; the "
                                   "options below override them.")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run folder")
    p.add_argument("-o", "--output", type=path_arg, required=True, metavar="FILE", help="the movie (.mp4 or .gif)")
    p.add_argument("--colormap", help="a matplotlib colormap name (e.g. viridis, magma, gray)")
    rng = p.add_mutually_exclusive_group()
    rng.add_argument("--range", nargs=2, type=float, metavar=("LO", "HI"),
                     help="a fixed colour range, LO < HI")
    rng.add_argument("--per-frame", action="store_true", help="each frame spans its own min..max")
    p.add_argument("--fps", type=float,
                   help=f"frames per second, in ({FPS_RANGE[0]:g}, {FPS_RANGE[1]:g}] (default: the scene's "
                        f"first movie's, else {DEFAULT_FPS:g})")
    p.add_argument("--quality", type=float,
                   help=f"H.264 quality, {QUALITY_RANGE[0]:g}..{QUALITY_RANGE[1]:g} (default: the scene's first "
                        f"movie's, else {DEFAULT_QUALITY:g}; a GIF has none)")
    p.add_argument("--scale", type=int,
                   help=f"pixels per site, {SCALE_RANGE[0]}..{SCALE_RANGE[1]} (default: the scene's first movie's, "
                        "else about 512 pixels a side)")
    p.add_argument("--replica", type=int, help="which replica of a batch (default: the scene's first movie's, else 0)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--tap-counter", dest="tap_counter", action="store_true", default=None,
                   help="draw k = ... into each frame (default: as the scene's first movie, else on)")
    g.add_argument("--no-tap-counter", dest="tap_counter", action="store_false")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--colorbar", dest="colorbar", action="store_true", default=None,
                   help="draw a colour bar of n (grains per site) at the right edge (default: as the scene's "
                        "first movie, else off)")
    g.add_argument("--no-colorbar", dest="colorbar", action="store_false")
    p.add_argument("--style", choices=SHADINGS,
                   help="flat (the colormap alone) or relief (hill-shaded heights) (default: the scene's first "
                        "movie's, else flat)")
    p.set_defaults(func=main)
    return p


def _check(name: str, value: float, lo: float, hi: float, lo_open: bool = False, integer: bool = False) -> None:
    if not math.isfinite(value) or value < lo or value > hi or (lo_open and value == lo):
        allowed = f"integers in [{lo}, {hi}]" if integer else f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise UsageError(f"{name} {value:g} is out of range; allowed: {allowed}")


def check_options(args) -> None:
    """Each option in its range, with the range in the message (UsageError: exit status 2)."""
    if args.fps is not None:
        _check("--fps", args.fps, *FPS_RANGE, lo_open=True)
    if args.quality is not None:
        _check("--quality", args.quality, *QUALITY_RANGE)
    if args.scale is not None:
        _check("--scale", args.scale, *SCALE_RANGE, integer=True)
    if args.replica is not None:
        _check("--replica", args.replica, 0, 2 ** 16, integer=True)
    if args.range is not None:
        lo, hi = args.range
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise UsageError(f"--range {lo:g} {hi:g} is not allowed; give LO HI, finite, with LO < HI")


def main(args) -> int:
    check_options(args)
    run_dir = args.run_dir
    from ..recorders.files import not_a_folder
    wrong = not_a_folder(run_dir, "a run folder (heaplets run)")
    if wrong:
        raise ValueError(wrong)
    from ..sweep.results import MANIFEST
    if (run_dir / MANIFEST).is_file():
        raise ValueError(f"{run_dir} is a sweep folder, whose runs record their metrics only; for a movie of "
                         "one of them, run its scene (the \"scene\" of runs/ID.json) with `heaplets run` and "
                         "a [record.movie]")
    from ..render import check_movie_path
    from . import as_usage, check_output
    check_output("-o", args.output, folder=False)
    as_usage(check_movie_path, args.output)

    from dataclasses import replace

    from ..recorders.registry import frames_name
    from ..recorders.snapshots import list_snapshots
    from ..render import FrameStyle
    from ..runner import FRAMES, SCENE_FILE, SNAPSHOTS
    from ..scene import load_scene

    style, fps, quality, frames_dir, shape, scene = FrameStyle(), DEFAULT_FPS, DEFAULT_QUALITY, None, None, None
    scene_file = run_dir / SCENE_FILE
    if scene_file.is_file():
        scene = load_scene(scene_file, warn=False, read_initial=False)     # the initial file may be gone
        shape = scene.shape
        if args.replica is not None and args.replica >= (scene.replicas or 1):
            raise UsageError(f"--replica {args.replica} is out of range; allowed: integers in "
                             f"[0, {(scene.replicas or 1) - 1}] (the run's replicas)")
        movies = scene.recorders_of("movie")
        if movies:
            o = movies[0].options
            style, fps, quality = o["style"], o["fps"], o["quality"]
            frames_dir = run_dir / FRAMES / frames_name(o["file"])
    changes = {"colormap": args.colormap, "tap_counter": args.tap_counter, "scale": args.scale,
               "replica": args.replica, "range": tuple(args.range) if args.range else None,
               "colorbar": args.colorbar, "style": args.style}
    if args.per_frame:
        changes["range"] = "per_frame"
    style = replace(style, **{k: v for k, v in changes.items() if v is not None})
    as_usage(style.check)
    fps = args.fps if args.fps is not None else fps
    quality = args.quality if args.quality is not None else quality

    snapshots = list_snapshots(run_dir / SNAPSHOTS)
    if snapshots:
        from ..recorders.movie import movie_from_snapshots
        from ..recorders.snapshots import DAMAGE, read_checkpoint
        try:
            n, path = movie_from_snapshots(run_dir, args.output, style, fps=fps, quality=quality)
        except DAMAGE:
            for _, snap in snapshots:                   # name the damaged snapshot
                read_checkpoint(snap)
            raise                                       # none is: the error is another
        print(f"wrote {path} ({n} frames, from the snapshots)")
        return 0
    frames = _frames(frames_dir)
    if not frames:
        if scene is not None and (scene.recorders_of("snapshots") or scene.recorders_of("movie")):
            from ..plots import _status
            raise ValueError(f"{run_dir}: no snapshots and no kept movie frames yet to make a movie from "
                             f"({_status(run_dir)}); `heaplets resume` goes on with the run")
        raise ValueError(f"{run_dir}: no snapshots and no kept movie frames to make a movie from (the scene "
                         "needs [record.snapshots] or a [[record.movie]])")
    from .. import render
    fixed = frames[0][1].dtype == "uint8"        # colour indices: the colour range is in the frames
    one_lattice = scene is None or not scene.replicas       # whose frames hold replica 0, as --replica 0 asks
    given = {"--range": args.range is not None, "--per-frame": args.per_frame,
             "--replica": args.replica is not None and not (args.replica == 0 and one_lattice),
             "--colorbar": bool(args.colorbar), "--style relief": args.style == "relief"}
    refused = [name for name, on in given.items() if on and (fixed or name == "--replica")]
    if refused:
        raise ValueError(f"{run_dir} has no snapshots, and its movie frames ({frames_dir}) are already "
                         f"{'coloured' if fixed else 'of one replica'}: {' and '.join(refused)} cannot apply "
                         "to them; leave them out, or record snapshots ([record.snapshots]) to choose them")
    composed = (render.compose(data, k, style, shape) for k, data in frames)
    path = render.write_movie(args.output, composed, style.lut, fps, quality)
    print(f"wrote {path} ({len(frames)} frames, from {frames_dir})")
    return 0


def _frames(frames_dir: Path | None) -> list:
    """(k, frame data) of the frames a movie recorder kept in ``frames_dir``."""
    import re

    import numpy as np
    if frames_dir is None or not frames_dir.is_dir():
        return []
    out = []
    for p in sorted(frames_dir.iterdir()):
        m = re.fullmatch(r"k(\d+)\.npy", p.name)
        if m:
            try:
                out.append((int(m.group(1)), np.load(p, allow_pickle=False)))
            except (ValueError, OSError, EOFError) as e:
                raise ValueError(f"{p}: a damaged movie frame ({e}); remove it to make the movie without it") \
                    from None
    return sorted(out, key=lambda x: x[0])
