"""heaplets info: versions, the backends present and the one "auto" picks."""
from __future__ import annotations

import argparse
import contextlib
import os
import sys


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help="show versions and the backends present",
                       description="Show the versions of taichi_heaplets, Taichi, numpy and Python, the "
                                   "archs this machine offers, the one `--arch auto` picks, and the ffmpeg "
                                   "used for MP4 movies. Taichi is not started.")
    p.add_argument("--json", action="store_true",
                   help="print the same as JSON (stdout holds the JSON alone; Taichi's banner goes to stderr)")
    p.set_defaults(func=main)
    return p


def collect() -> dict:
    import os

    from .. import backend
    from ..render import ffmpeg_exe
    return {**backend.versions(), "archs": backend.available_archs(), "auto picks": backend.auto_arch(),
            "TI_ARCH": os.environ.get("TI_ARCH"), "ffmpeg": ffmpeg_exe()}


@contextlib.contextmanager
def stdout_to_stderr():
    """Send what is printed to stdout (Python's and the C library's, e.g. Taichi's banner
    on import) to stderr instead, so that stdout holds only what the command prints."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:                 # no stdout to redirect
        saved = None
    try:
        if saved is not None:
            os.dup2(2, 1)
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stdout.flush()
        if saved is not None:
            os.dup2(saved, 1)
            os.close(saved)


def main(args) -> int:
    if args.json:
        import json
        with stdout_to_stderr():
            info = collect()
        print(json.dumps(info, indent=2))
        return 0
    info = collect()
    width = max(map(len, info))
    for key, value in info.items():
        if isinstance(value, list):
            value = ", ".join(value)
        if key == "TI_ARCH" and value is None:
            continue
        if key == "ffmpeg" and value is None:
            value = "not found (MP4 movies fall back to GIF; pip install imageio-ffmpeg)"
        print(f"{key:<{width}}  {value}")
    return 0
