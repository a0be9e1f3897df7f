"""heaplets info: versions, the backends present and the one "auto" picks."""
from __future__ import annotations

import argparse


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help="show versions and the backends present",
                       description="Show the versions of taichi_heaplets, Taichi, numpy and Python, the "
                                   "archs this machine offers, the one `--arch auto` picks, and the ffmpeg "
                                   "used for MP4 movies. Taichi is not started.")
    p.add_argument("--json", action="store_true", help="print the same as JSON")
    p.set_defaults(func=main)
    return p


def collect() -> dict:
    import os
    import platform

    import numpy as np
    import taichi as ti

    from .. import __version__, backend
    from ..render import ffmpeg_exe
    return {"taichi_heaplets": __version__, "taichi": ".".join(map(str, ti.__version__)),
            "numpy": np.__version__, "python": platform.python_version(),
            "archs": backend.available_archs(), "auto picks": backend.auto_arch(),
            "TI_ARCH": os.environ.get("TI_ARCH"), "ffmpeg": ffmpeg_exe()}


def main(args) -> int:
    info = collect()
    if args.json:
        import json
        print(json.dumps(info, indent=2))
        return 0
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
