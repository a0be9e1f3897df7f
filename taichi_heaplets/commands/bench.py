"""heaplets bench: the kernels against NumPy, numba and the copy bandwidth (``taichi_heaplets.bench``)."""
from __future__ import annotations

import argparse
import math
import sys

from .. import bench
from ..params import PRECISIONS, SCHEMES, check_choice
from . import ARCH_CHOICES, UsageError, check_output, comma_list, int_in, nonnegative_int, positive_int, positive_ints


def scheme_list(text: str) -> list[str]:
    """--schemes LIST: relaxation schemes, comma-separated, each one of params.SCHEMES, once."""
    return comma_list(text, lambda x: check_choice("scheme", x, SCHEMES), ",".join(SCHEMES))


def scheme_state(text: str, least: int = 0) -> tuple[float, int]:
    """--scheme-state A,TAPS: an intensity A > 0 and a number of taps >= ``least`` (0)."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        A, taps = float(parts[0]), int(parts[1])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give the intensity and the taps, e.g. 14.4,25") from None
    if not (A > 0 and math.isfinite(A)) or taps < least:
        raise argparse.ArgumentTypeError(f"{text!r} is out of range; allowed: A in (0, inf), TAPS an integer "
                                         f">= {least}")
    return A, taps


def run_case(text: str) -> tuple[float, int]:
    """--run-case A,TAPS: an intensity A > 0 and a run of TAPS >= 1 taps."""
    return scheme_state(text, least=1)


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("bench", help="benchmark the kernels against NumPy, numba and the copy bandwidth",
                              description=bench.__doc__.replace("``", ""),
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=positive_ints, default=list(bench.DEFAULT_SIZES),
                   help="lattice sizes N, comma-separated (default: %(default)s)")
    p.add_argument("--arch", default="auto", choices=ARCH_CHOICES, help="the backend (default auto)")
    p.add_argument("--precision", default="f32", choices=PRECISIONS, help="the height field's type (default f32)")
    p.add_argument("--threads", type=positive_int, default=None, help="CPU threads (default: all cores)")
    p.add_argument("--tap-sizes", type=positive_ints, default=None,
                   help="sizes of the whole-tap benchmark (default: --sizes; a tap at 4096 takes about 10 s on 2 CPU cores)")
    p.add_argument("--check-interval", type=int_in(1, 256), default=16,
                   help="iterations fused per launch where each sweep is a loop of its own "
                        "(GPUs; CPU lattices without SIMD lanes; default 16)")
    p.add_argument("--reference-max", type=nonnegative_int, default=512,
                   help="largest N at which whole taps of the NumPy reference are timed (default 512)")
    p.add_argument("--schemes", type=scheme_list,
                   default=["explicit", "rkl2", "rkl1"],
                   help="relaxation schemes whose whole taps are timed side by side, the first the baseline "
                        "(default explicit,rkl2,rkl1; one name leaves the comparison out)")
    p.add_argument("--scheme-sizes", type=positive_ints, default=None,
                   help="sizes of the scheme comparison (default: the tap sizes up to 1024; each size first "
                        "runs 15 taps to grow heaps, about 8 s at 1024 and 150 s at 4096 on 2 CPU cores)")
    p.add_argument("--scheme-state", type=scheme_state, default=(bench.SCHEME_A, bench.SCHEME_AFTER),
                   metavar="A,TAPS",
                   help="the layer the schemes' taps start from: TAPS taps at intensity A from the paper's "
                        f"initial state (default {bench.SCHEME_A:g},{bench.SCHEME_AFTER}; 14.4,25 is the 96 x 96 "
                        "accuracy case)")
    p.add_argument("--scheme-rounds", type=positive_int, default=bench.SCHEME_ROUNDS,
                   help="interleaved rounds of the scheme comparison, the best of which counts (default "
                        f"{bench.SCHEME_ROUNDS}; more on a machine whose speed drifts)")
    p.add_argument("--run-sizes", type=positive_ints, default=[],
                   help="sizes of whole runs under each scheme, side by side, with the mean passes per tap over "
                        "the run (default: none; 96 at the default case takes about 20 s on 2 CPU cores)")
    p.add_argument("--run-case", type=run_case, default=(bench.RUN_A, bench.RUN_TAPS), metavar="A,TAPS",
                   help="the whole runs: TAPS taps at intensity A from the paper's initial state, seed 1 "
                        f"(default {bench.RUN_A:g},{bench.RUN_TAPS})")
    p.add_argument("--run-rounds", type=positive_int, default=None,
                   help="interleaved rounds of the whole runs, the best of which counts (default: "
                        "--scheme-rounds; a round of 300 taps at 1024 takes about 15 minutes on 2 CPU cores)")
    p.add_argument("--no-numba", action="store_true", help="leave out the numba peer")
    p.add_argument("--no-batch", action="store_true", help="leave out the batched-replica comparison")
    p.add_argument("-o", "--output", default="bench.json", help="JSON file of the results (default bench.json)")
    p.set_defaults(func=main, kernels=True)       # cli.main imports them first (cli.load_kernels)
    return p


def main(args) -> int:
    out = check_output("--output", args.output, folder=False)
    try:
        bench.run_bench(args.sizes, arch=args.arch, precision=args.precision, threads=args.threads,
                    check_interval=args.check_interval, reference_max=args.reference_max, numba=not args.no_numba,
                    batch=not args.no_batch, out=out, tap_sizes=args.tap_sizes, schemes=args.schemes,
                    scheme_sizes=args.scheme_sizes, scheme_state=args.scheme_state,
                    scheme_rounds=args.scheme_rounds, run_sizes=args.run_sizes, run_case=args.run_case,
                    run_rounds=args.run_rounds)
    except KeyboardInterrupt:
        print(f"heaplets: bench interrupted: what it measured so far is in {out} (with \"complete\": false)",
              file=sys.stderr)
        return 130
    except MemoryError as e:
        raise UsageError(f"a lattice of --sizes needs more memory than this machine gives ({e}); give smaller "
                         "sizes") from None
    return 0
