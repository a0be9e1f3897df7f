"""heaplets movie RUN_DIR -o FILE: a movie from the snapshots of a run."""
from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("movie", help="make a movie from the snapshots of a run",
                       description="Encode the snapshots of a run folder as a movie: MP4 (H.264, yuv420p) "
                                   "or GIF, by the suffix of FILE. The style defaults to that of the scene's "
                                   "first movie; the options below override it.")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run folder")
    p.add_argument("-o", "--output", type=Path, required=True, metavar="FILE", help="the movie (.mp4 or .gif)")
    p.add_argument("--colormap", help="a matplotlib colormap name (e.g. viridis, magma, gray)")
    p.add_argument("--range", nargs=2, type=float, metavar=("LO", "HI"), help="a fixed colour range")
    p.add_argument("--per-frame", action="store_true", help="each frame spans its own min..max")
    p.add_argument("--fps", type=float, help="frames per second (default 10)")
    p.add_argument("--quality", type=float, help="H.264 quality, 1..10 (default 7)")
    p.add_argument("--scale", type=int, help="pixels per site (default: about 512 pixels a side)")
    p.add_argument("--replica", type=int, help="which replica of a batch")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--tap-counter", dest="tap_counter", action="store_true", default=None,
                   help="draw k = ... into each frame")
    g.add_argument("--no-tap-counter", dest="tap_counter", action="store_false")
    p.set_defaults(func=main)
    return p


def main(args) -> int:
    from dataclasses import replace

    from ..recorders.movie import movie_from_snapshots
    from ..render import FrameStyle
    from ..runner import SCENE_FILE
    from ..scene import load_scene

    style, fps, quality = FrameStyle(), 10.0, 7.0
    scene_file = args.run_dir / SCENE_FILE
    if scene_file.is_file():
        movies = load_scene(scene_file).recorders_of("movie")
        if movies:
            style, fps, quality = movies[0].options["style"], movies[0].options["fps"], movies[0].options["quality"]
    changes = {"colormap": args.colormap, "tap_counter": args.tap_counter, "scale": args.scale,
               "replica": args.replica, "range": tuple(args.range) if args.range else None}
    if args.per_frame:
        changes["range"] = "per_frame"
    style = replace(style, **{k: v for k, v in changes.items() if v is not None})
    style.check()
    n, path = movie_from_snapshots(args.run_dir, args.output, style, fps=args.fps or fps,
                                   quality=args.quality or quality)
    print(f"wrote {path} ({n} frames)")
    return 0
