"""Progress bars (tqdm): the run loop's taps done, taps/s and the time left
(``Progress``), and the items of long work at the end of a run, such as a movie's frames
as they are encoded (``counted``)."""
from __future__ import annotations

import sys
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


def _shown(enabled: bool | None) -> bool:
    """True, False, or None: only when stderr is a terminal."""
    return sys.stderr.isatty() if enabled is None else bool(enabled)


def _bar(**options):
    """A tqdm bar on stderr, as wide as the terminal."""
    from tqdm import tqdm
    return tqdm(dynamic_ncols=True, file=sys.stderr, **options)


def counted(items: Iterable[T], total: int, desc: str, unit: str, enabled: bool | None = None) -> Iterator[T]:
    """``items`` as they are taken, with a bar of ``total`` of them (``enabled``: True,
    False, or None: only when stderr is a terminal), closed when the items end or the
    work that takes them stops."""
    if not _shown(enabled):
        yield from items
        return
    with _bar(total=total, desc=desc, unit=unit) as bar:
        for item in items:
            yield item
            bar.update(1)


class Progress:
    """``update(record)`` after each tap, ``close()`` at the end (the run loop calls
    them through ``handle`` and ``finalize``).

    total     the tap the run ends at (None when only a stop rule ends it).
    initial   the tap the run starts from (a resumed run starts past 0).
    enabled   True, False, or None: only when stderr is a terminal.
    """

    def __init__(self, total: int | None, initial: int = 0, enabled: bool | None = None, desc: str = "taps"):
        self.enabled = _shown(enabled)
        self._bar = None
        if self.enabled:
            self._bar = _bar(total=total, initial=initial, desc=desc, unit="tap", smoothing=0.1)

    def update(self, record) -> None:
        if self._bar is None:
            return
        self._bar.set_postfix_str(f"V={float(record['V'].mean()):.4g} it={int(record['iterations'].max())}",
                                  refresh=False)
        self._bar.update(1)

    def handle(self, sim, record) -> None:
        """The run loop's hook (runloop.Callback): ``update``."""
        self.update(record)

    def end(self, sim) -> None:
        """The run loop's hook once the taps are over: ``close``, so that the bars of the
        work that follows (a movie's frames) come after a finished one."""
        self.close()

    def finalize(self, sim) -> None:
        """The run loop's hook: ``close`` (a failed run has no ``end``)."""
        self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
