"""heaplets plot DIR [-o FILE]: the figure of a run folder or of a sweep folder."""
from __future__ import annotations

import argparse
from pathlib import Path

from . import as_usage, check_output, path_arg


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("plot", help="draw the figure of a run folder or a sweep folder",
                       description="Draw the figure of a folder. A run folder (heaplets run): DIR/metrics.png, "
                                   "V(k) and l(k) on log-log axes with the power-law fit of V (z ± its error bar), "
                                   "and the relaxation's iterations per tap, from its metrics table. A sweep folder "
                                   "(heaplets sweep): DIR/sweep.png, the mean V(k) of each parameter point with a "
                                   "band of ± one standard deviation over its runs, and z ± its error bar against "
                                   "the varied parameter (from summary.csv).")
    p.add_argument("directory", type=Path, metavar="DIR", help="a run folder or a sweep folder")
    p.add_argument("-o", "--output", type=path_arg, metavar="FILE",
                   help="where to write the figure (.png, .pdf or .svg; default DIR/metrics.png for a run, "
                        "DIR/sweep.png for a sweep)")
    p.set_defaults(func=main)
    return p


def main(args) -> int:
    from ..plots import check_figure_path, plot_folder
    if args.output is not None:
        check_output("-o", args.output, folder=False)
        as_usage(check_figure_path, args.output)
    path = plot_folder(args.directory, args.output)
    print(f"wrote {path}")
    return 0
