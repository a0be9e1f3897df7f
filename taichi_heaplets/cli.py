"""The ``heaplets`` command (also ``python -m taichi_heaplets``).

    heaplets run SCENE [-o DIR] [--arch ARCH] [--taps N] [--set KEY=VALUE ...]
    heaplets resume RUN_DIR [--taps N]
    heaplets movie RUN_DIR -o FILE
    heaplets info

Subcommands are listed in ``COMMANDS`` as (name, module); each module has
``add_parser(subparsers)``, which adds its parser and sets ``func(args) -> exit code``.
A new subcommand is one more module and one more line here. Modules are imported when
the parser is built, so they import heavy packages inside ``func`` only.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMANDS: list[tuple[str, str]] = [
    ("run", "taichi_heaplets.commands.run"),
    ("resume", "taichi_heaplets.commands.resume"),
    ("movie", "taichi_heaplets.commands.movie"),
    ("info", "taichi_heaplets.commands.info"),
    ("sweep", "taichi_heaplets.sweep"),
    ("bench", "taichi_heaplets.bench"),
    ("accuracy", "taichi_heaplets.accuracy"),
]

log = logging.getLogger("taichi_heaplets")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="heaplets",
        description="The Goh & Jacobs model of tapped granular layers (coarsening heaplets) on Taichi.",
        epilog="Run `heaplets COMMAND --help` for the options of each command.")
    from . import __version__
    parser.add_argument("--version", action="version", version=f"taichi_heaplets {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in COMMANDS:
        importlib.import_module(module).add_parser(sub)
    return parser


def setup_logging(verbose: bool = False) -> None:
    """Log the package's warnings to stderr (and its progress messages when verbose);
    a run folder's run.log gets everything regardless."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("heaplets: %(message)s"))
    handler.setLevel(logging.INFO if verbose else logging.WARNING)
    for h in list(log.handlers):
        if getattr(h, "_heaplets_console", False):
            log.removeHandler(h)
    handler._heaplets_console = True
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script. Returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(getattr(args, "verbose", False))
    from .runner import RunError
    from .scene import SceneError
    from .simulation import SimulationError
    try:
        return int(args.func(args) or 0)
    except SceneError as e:
        print(f"heaplets: error: {e}", file=sys.stderr)
        return 2
    except (RunError, SimulationError, ValueError, OSError) as e:
        print(f"heaplets: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("heaplets: aborted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
