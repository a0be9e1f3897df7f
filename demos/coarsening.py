"""Coarsening heaplets, live or headless, from the Python API.

    python demos/coarsening.py                       # a window (Taichi GUI), tap by tap
    python demos/coarsening.py --headless -o coarsening.mp4 --taps 48
    python demos/coarsening.py --arch cuda --size 512 --intensity 16.8 --headless -o big.gif

``CoarseningDemo.step()`` taps and relaxes once; ``render()`` gives the RGB frame
(the colour lookup table of ``taichi_heaplets.render``, with the tap counter);
headless, the whole run is one ``Simulation.run`` with a ``Frames`` callback. The
same run as a scene file is ``heaplets run assets/scenes/demo.toml``.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

import taichi_heaplets as th
from taichi_heaplets import render
from taichi_heaplets.runloop import Callback


class CoarseningDemo:
    """One lattice, tapped and relaxed step by step."""

    def __init__(self, size: int = 128, intensity: float = 12.0, seed: int = 1, colormap: str = "viridis"):
        self.sim = th.Simulation((size, size), th.ModelParams(tapping_intensity=intensity), seed=seed)
        self.style = render.FrameStyle(colormap=colormap)

    def step(self) -> dict:
        """One tap and its relaxation (a run of one tap); returns the measures."""
        h = self.sim.run(1)
        return {"k": int(h["k"][0]), "V": float(h["V"][0]), "iterations": int(h["iterations"][0])}

    def frame(self) -> np.ndarray:
        """The colour-index frame of the current field."""
        return render.frame(self.sim.heights(), self.sim.k, self.style)

    def render(self) -> np.ndarray:
        """The RGB frame (H, W, 3) of the current field."""
        return render.to_rgb(self.frame(), self.style.lut)


class Frames(Callback):
    """A run-loop callback: the demo's frame of the starting state and after every tap,
    and a line per tap on stderr."""

    def __init__(self, demo: CoarseningDemo):
        self.demo = demo
        self.frames = [demo.frame()]

    def handle(self, sim, record) -> None:
        self.frames.append(self.demo.frame())
        print(f"k = {sim.k:4d}  V = {float(record['V'][0]):9.2f}  iterations = {int(record['iterations'][0])}",
              file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--arch", default="auto", choices=("auto", "cpu", "gpu", "cuda", "vulkan"))
    p.add_argument("--size", type=int, default=128, help="lattice side N (N x N)")
    p.add_argument("--intensity", type=float, default=12.0, help="tapping intensity A")
    p.add_argument("--taps", "--num-frames", dest="taps", type=int, default=48)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--headless", action="store_true", help="no window: write the movie to --output")
    p.add_argument("-o", "--output", type=Path, default=Path("coarsening.mp4"), help="the movie (.mp4 or .gif)")
    args = p.parse_args(argv)
    if not args.headless and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                                       or os.environ.get("WAYLAND_DISPLAY")):
        p.error("no display to open a window on (DISPLAY is not set): add --headless to write the movie "
                f"to {args.output} instead")

    th.init(arch=args.arch)
    demo = CoarseningDemo(args.size, args.intensity, args.seed)
    if args.headless:
        frames = Frames(demo)
        demo.sim.run(args.taps, [frames])
        written = render.write_movie(args.output, frames.frames, demo.style.lut, fps=12)
        print(f"wrote {written} ({len(frames.frames)} frames)")
        return 0

    import taichi as ti
    first = demo.render()
    gui = ti.GUI("coarsening heaplets", res=(first.shape[1], first.shape[0]))
    image = first
    while gui.running and demo.sim.k < args.taps:
        gui.set_image(np.ascontiguousarray(np.rot90(image, -1)) / 255.0)   # the GUI's x is the column
        gui.show()
        demo.step()
        image = demo.render()
    return 0


if __name__ == "__main__":
    sys.exit(main())
