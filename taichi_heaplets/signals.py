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
there are back, and the first signal that came is given to its handler then (Python's
raises KeyboardInterrupt; the run loop's asks the run to stop after its tap), or, where
the default was in place, raised again, so that the process ends as it would have. A
signal that was ignored stays ignored. Standard library only: no Taichi at import.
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
    signal handler, nothing is held."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    before = {s: signal.signal(s, lambda signum, frame: came.append(signum)) for s in HELD}
    try:
        yield
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)
        for s in came[:1]:
            if callable(before[s]):
                before[s](s, None)
            elif before[s] == signal.SIG_DFL:
                signal.raise_signal(s)
