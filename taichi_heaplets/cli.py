"""The ``heaplets`` command (also ``python -m taichi_heaplets``).

    heaplets run SCENE [-o DIR] [--arch ARCH] [--taps N] [--set KEY=VALUE ...]
    heaplets resume RUN_DIR [--taps N]
    heaplets movie RUN_DIR -o FILE
    heaplets plot DIR [-o FILE]
    heaplets info
    heaplets sweep SWEEP [-o DIR] [--serial | --scheduler ADDRESS] [--set KEY=VALUE ...]
    heaplets bench [--sizes LIST] [--arch ARCH]
    heaplets accuracy [SCENE] [-o DIR] [--taps K] [--repeats R]

Subcommands are listed in ``COMMANDS`` as (name, module), each a module of
``taichi_heaplets.commands`` (the work itself is done in the library: ``runner``,
``sweep``, ``bench``, ``accuracy``, ...); each module has
``add_parser(subparsers)``, which adds its parser and sets ``func(args) -> exit code``.
A new subcommand is one more module and one more line here. Modules are imported when
the parser is built, so they import heavy packages inside ``func`` only.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

COMMANDS: list[tuple[str, str]] = [
    ("run", "taichi_heaplets.commands.run"),
    ("resume", "taichi_heaplets.commands.resume"),
    ("movie", "taichi_heaplets.commands.movie"),
    ("plot", "taichi_heaplets.commands.plot"),
    ("info", "taichi_heaplets.commands.info"),
    ("sweep", "taichi_heaplets.commands.sweep"),
    ("bench", "taichi_heaplets.commands.bench"),
    ("accuracy", "taichi_heaplets.commands.accuracy"),
]

log = logging.getLogger("taichi_heaplets")


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, ``heaplets: error: ...`` (exit 2),
    as every other error of the command; subcommands' parsers are of this class too."""

    def error(self, message: str):
        command = self.prog.removeprefix("heaplets").strip()
        self.exit(2, f"heaplets: error: {command + ': ' if command else ''}{message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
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
    """Entry point of the console script. Returns the exit code. Taichi's banner, which it
    prints to stdout when it is imported, is left out (stdout holds what the command says;
    `heaplets info` gives the versions, run.log the backend)."""
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")
    try:
        parser = build_parser()
    except KeyboardInterrupt:       # a Ctrl-C as the commands load: nothing begun, no traceback
        print("heaplets: aborted", file=sys.stderr)
        return 130
    args, unknown = parser.parse_known_args(argv)
    if unknown:         # named by the subcommand they were given to
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        sub.choices[args.command].error(f"unrecognized arguments: {' '.join(unknown)}")
    setup_logging(getattr(args, "verbose", False))
    try:
        kernels = getattr(args, "kernels", False)
        if kernels(args) if callable(kernels) else kernels:
            load_kernels()
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("heaplets: aborted", file=sys.stderr)
        return 130
    except BrokenPipeError as e:    # stdout closed early (`heaplets sweep ... --list | head`): quietly
        if not stdout_closed():     # a pipe of the command's own (a child process's): an error like any
            print(f"heaplets: error: {e}", file=sys.stderr)
            return 1
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())          # so that the flush at exit does not fail again
        os.close(devnull)
        return 128 + 13                                # as a program killed by SIGPIPE
    except Exception as e:
        code = error_code(e)
        if code is None:
            raise
        print(f"heaplets: error: {e}", file=sys.stderr)
        return code


#: what ``load_kernels`` imports: Taichi and every kernel module (``peaks`` is not
#: imported by ``simulation``, but by the peak rules at the first tap)
KERNEL_MODULES = ("taichi_heaplets.simulation", "taichi_heaplets.kernels.peaks")


def load_kernels() -> None:
    """Import Taichi and the package's kernels (KERNEL_MODULES) with SIGINT and SIGTERM held
    until they are in (``signals.held``: Taichi 1.7.4 swallowed a Ctrl-C landing in its
    kernels' definitions, and a command stopped in its first second ran to its end), then
    act on one that came: a held SIGINT raises KeyboardInterrupt; a held SIGTERM goes to
    the handler that was there, or ends the process as it would have."""
    from .signals import held
    with held():
        for name in KERNEL_MODULES:
            importlib.import_module(name)


def stdout_closed() -> bool:
    """Whether stdout is a pipe whose reader has gone (what a BrokenPipeError from a print
    means; one from a pipe of the command's own does not). Where the platform cannot say
    (no ``select.poll``), every BrokenPipeError is read so."""
    import select
    if sys.stdout is None:              # started with stdout closed (>&-): nothing was printed to it
        return False
    if not hasattr(select, "poll"):
        return True
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & (select.POLLERR | select.POLLHUP) for _, events in poll.poll(0))
    except (OSError, ValueError):       # stdout is no file (a script's StringIO, closed)
        return False


def error_code(e: BaseException) -> int | None:
    """The exit code of an error the user can act on (2: a bad scene, sweep or option, a
    resume's --taps or --set included; 1: a run that cannot go on, a bad value, a file that
    cannot be read or written); None for a
    fault of the package (its traceback is shown). The error classes are looked up only
    in modules already imported, so that a command that needs no Taichi imports none
    (``heaplets info --json`` prints nothing but its JSON to stdout)."""
    def classes(module: str, *names: str) -> tuple[type, ...]:
        mod = sys.modules.get(f"taichi_heaplets.{module}")
        return tuple(getattr(mod, n) for n in names) if mod is not None else ()

    if isinstance(e, classes("scene", "SceneError") + classes("sweep", "SweepError")
                  + classes("commands", "UsageError") + classes("runner", "ResumeRefused")):
        return 2
    if isinstance(e, classes("runner", "RunError") + classes("runloop", "SimulationError")
                  + (ValueError, OSError)):
        return 1
    return None


if __name__ == "__main__":
    sys.exit(main())
