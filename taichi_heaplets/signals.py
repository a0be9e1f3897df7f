"""SIGINT and SIGTERM held over imports that a signal must not break (``held``).

Why. Two imports go wrong when the KeyboardInterrupt of a Ctrl-C is raised inside them:
- Taichi 1.7.4's ``ti.func`` and ``ti.kernel`` look for a class around the function they
  decorate (``taichi.lang.kernel_impl._inside_class``, which reads source lines) inside a
  bare ``except:``, which swallows it: a command stopped in its first second ran to its
  end (Taichi's own import defines such functions, and so do this package's kernels);
- a C extension that it interrupts as it initialises (matplotlib's ft2font) fails with
  "ImportError: initialization failed", and the interpreter then crashed at exit
  ("Fatal Python error: PyThreadState_Get", status 134).
Within ``held()`` the two signals are only recorded; at its end the handlers that were
there are back, and each signal that came is given to its handler then (Python's raises
KeyboardInterrupt; the run loop's asks the run to stop after its tap, and aborts it at a
second), or, where the default was in place, raised again, so that the process ends as
it would have. Standard library only: no Taichi at import.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

#: the signals ``held`` holds
HELD = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM over the block (module docstring); nested blocks hand a
    signal on to the one around them. Outside the main thread, where Python runs no
    signal handler, nothing is held; nor is a signal that is ignored (SIG_IGN: a child
    process started in the block inherits that) or whose handler was set from C, not
    from Python (``signal.getsignal`` says None; it could not be put back). Every signal
    that came goes to its handler in order, so that the run loop's first Ctrl-C asks the
    run to stop and a second aborts it. The handlers are swapped with the signals
    blocked, so that none lands between two swaps."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, HELD)
    try:
        before = {s: signal.signal(s, lambda signum, frame: came.append(signum)) for s in HELD
                  if callable(signal.getsignal(s)) or signal.getsignal(s) == signal.SIG_DFL}
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_BLOCK, HELD)
        try:
            for s, handler in before.items():
                signal.signal(s, handler)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        for s in came:
            if callable(before[s]):
                before[s](s, None)
            else:                       # SIG_DFL: as it would have ended the process
                signal.raise_signal(s)
