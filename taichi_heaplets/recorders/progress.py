"""A progress bar for the run loop: taps done, taps/s and the time left (tqdm)."""
from __future__ import annotations

import sys


class Progress:
    """``update(record)`` after each tap, ``close()`` at the end (the run loop calls
    them through ``handle`` and ``finalize``).

    total     the tap the run ends at (None when only a stop rule ends it).
    initial   the tap the run starts from (a resumed run starts past 0).
    enabled   True, False, or None: only when stderr is a terminal.
    """

    def __init__(self, total: int | None, initial: int = 0, enabled: bool | None = None, desc: str = "taps"):
        if enabled is None:
            enabled = sys.stderr.isatty()
        self.enabled = bool(enabled)
        self._bar = None
        if self.enabled:
            from tqdm import tqdm
            self._bar = tqdm(total=total, initial=initial, desc=desc, unit="tap", dynamic_ncols=True,
                             file=sys.stderr, smoothing=0.1)

    def update(self, record) -> None:
        if self._bar is None:
            return
        self._bar.set_postfix_str(f"V={float(record['V'].mean()):.4g} it={int(record['iterations'].max())}",
                                  refresh=False)
        self._bar.update(1)

    def handle(self, sim, record) -> None:
        """The run loop's hook (runloop.Callback): ``update``."""
        self.update(record)

    def finalize(self, sim) -> None:
        """The run loop's hook: ``close``."""
        self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
