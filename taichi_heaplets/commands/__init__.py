"""Subcommands of ``heaplets`` (see ``taichi_heaplets.cli.COMMANDS``)."""
from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import signal
import sys
import threading
from pathlib import Path

from ..params import ARCHS

ARCH_CHOICES = ARCHS         # backend.init's archs (params.ARCHS)


class Terminated:
    """Within ``installed()``, SIGTERM (a batch system's stop, kill) raises KeyboardInterrupt
    where the command is, as Ctrl-C does, so that the command keeps what it has done;
    ``status`` is then the exit status of the signal that stopped it (143, or 130 for a
    Ctrl-C). In a thread other than the main one nothing is installed."""

    def __init__(self):
        self.signum: int | None = None

    @property
    def status(self) -> int:
        return 128 + (self.signum or signal.SIGINT)

    def _handle(self, signum, frame):
        self.signum = signum
        raise KeyboardInterrupt

    @contextlib.contextmanager
    def installed(self):
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        before = signal.signal(signal.SIGTERM, self._handle)
        try:
            yield self
        finally:
            signal.signal(signal.SIGTERM, before)


class UsageError(ValueError):
    """A command line that a command refuses once parsed (an option's value out of its
    range): exit status 2, as argparse's own refusals."""


def comma_list(text: str, parse, example: str) -> list:
    """An option's comma-separated list: each item through ``parse`` (which raises
    ValueError with its reason), none empty or given twice. ArgumentTypeError, which
    argparse reports with the option's name, otherwise; ``example`` shows a good value."""
    items = [x.strip() for x in text.split(",")]
    if not any(items):
        raise argparse.ArgumentTypeError(f"{text!r}: give a comma-separated list, e.g. {example}")
    out = []
    for x in items:
        if not x:
            raise argparse.ArgumentTypeError(f"{text!r}: an empty item; give a comma-separated list, e.g. {example}")
        try:
            value = parse(x)
        except ValueError as e:
            item = f"{x!r}: " if x != text.strip() else ""
            raise argparse.ArgumentTypeError(f"{text!r}: {item}{e}; give a comma-separated list, e.g. {example}"
                                             ) from None
        if value in out:
            raise argparse.ArgumentTypeError(f"{text!r}: {x!r} is given twice; give each value once")
        out.append(value)
    return out


def integer(x: str) -> int:
    """An integer item of a list option (ValueError naming what it is not)."""
    try:
        return int(x)
    except ValueError:
        raise ValueError("not an integer") from None


def number(x: str) -> float:
    """A number item of a list option (ValueError naming what it is not)."""
    try:
        return float(x)
    except ValueError:
        raise ValueError("not a number") from None


def _at_least_one(x: str) -> int:
    value = integer(x)
    if value < 1:
        raise ValueError("out of range; allowed: integers >= 1")
    return value


def positive_ints(text: str) -> list[int]:
    """An option's comma-separated list of integers >= 1 (argparse names the option)."""
    return comma_list(text, _at_least_one, "64,256")


def int_in(lo: int, hi: int | None = None):
    """An argparse type: an option's integer in [lo, hi] (argparse names the option)."""
    allowed = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"

    def check(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: give an integer, e.g. {max(lo, 5)}") from None
        if value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"{text!r} is out of range; allowed: {allowed}")
        return value
    return check


#: an option's integer >= 1, or >= 0
positive_int, nonnegative_int = int_in(1), int_in(0)


def as_usage(check, *args):
    """``check(*args)``, whose ValueError (an option's value refused once parsed) becomes a
    UsageError: exit status 2, as argparse's own refusals."""
    try:
        return check(*args)
    except ValueError as e:
        raise UsageError(str(e)) from None


def check_output(option: str, path, *, folder: bool):
    """``path`` as the output an option names (a folder where ``folder``, else a file),
    checked before any work: UsageError where it is empty, where a file stands where the
    folder or one above it must be, or where a folder stands where the file must be."""
    from pathlib import Path

    from ..recorders.files import file_in_the_way
    if not folder and (str(path) == "" or Path(path).name == "" or str(path).endswith(("/", os.sep))):
        raise UsageError(f"{option} {str(path)!r}: give a file name")
    path = Path(path)
    if path.is_symlink() and not path.exists():
        raise UsageError(f"{option} {path}: a link to {os.readlink(path)}, which does not exist")
    blocked = file_in_the_way(path if folder else path.parent)
    if blocked is not None:
        raise UsageError(f"{option} {path}: {blocked} is a file, not a folder")
    if not folder and path.is_dir():
        raise UsageError(f"{option} {path}: that is a folder; give the name of a file")
    return path


def path_arg(text: str):
    """An option's path, refused where it is empty (argparse names the option): ``Path("")``
    would be the current folder."""
    from pathlib import Path
    if not text.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: give a name")
    return Path(text)


def nonnegative_float(text: str) -> float:
    """An option's finite number >= 0 (argparse names the option)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give a number, e.g. 0.1") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} is out of range; allowed: a finite number >= 0")
    return value


def add_progress_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bar (it is also off when stderr is not a terminal)")
    g.add_argument("--progress", action="store_true", help="show the progress bar even when not on a terminal")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="print the log (as in the run folder's run.log) to stderr too")


def progress_choice(args) -> bool | None:
    """True/False when asked on the command line, None to follow the scene."""
    if args.quiet:
        return False
    return True if args.progress else None


def run_and_report(directory, start, *, resuming: bool = False) -> int:
    """``report(start())`` for `run` and `resume` (``start`` calls start_run or resume_run
    on ``directory``). A second Ctrl-C, which stops the first one's checkpoint or the movie
    part way, leaves run.json saying "interrupted" (reason "aborted"): it is said, with the
    command that goes on from the newest state on disk; exit status 130. Only where
    run.json is this process's (or ``resuming``: the folder's run is the one to go on
    with): a `run --force` stopped before it replaced the folder leaves the earlier run's."""
    try:
        result = start()
    except KeyboardInterrupt:
        from ..runner import status_or_none
        said = "heaplets: aborted"
        status = status_or_none(directory)
        ours = status is not None and (resuming or status.get("pid") == os.getpid())
        if ours and status.get("reason") == "aborted":
            said += (f" (run.json says interrupted at k = {status.get('k', 0)}); continue with: heaplets resume "
                     f"{shlex.quote(str(directory))}, from the newest state on disk")
        print(said, file=sys.stderr)
        return 130
    return report(result)


def report(result) -> int:
    """Print where a run got to; return its exit code."""
    if result is None:
        return 0
    taps = f"{result.taps} tap{'' if result.taps == 1 else 's'}"
    lines = [f"{result.status} at tap k = {result.k} ({taps} in {result.seconds:.1f} s)"
             + (f", stopped by {result.reason}" if result.reason and result.status != "interrupted" else "")]
    if result.status == "interrupted":
        from ..runner import CHECKPOINT
        saved = "checkpoint written" if (Path(result.directory) / CHECKPOINT).is_file() else \
            "no checkpoint yet (the run begins again from its initial state)"
        lines.append(f"{saved}; continue with: heaplets resume {shlex.quote(str(result.directory))}")
    lines.append(f"run folder: {result.directory}")
    print("\n".join(lines))
    return result.exit_code
