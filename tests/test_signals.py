"""signals.held: SIGINT and SIGTERM held over an import, then given to their handlers."""
from __future__ import annotations

import os
import signal
import threading
import time

import pytest

from taichi_heaplets.signals import held


def send(signum):
    os.kill(os.getpid(), signum)
    time.sleep(0.02)                # the handler runs in here


def test_a_ctrl_c_in_the_block_is_raised_at_its_end():
    reached = []
    with pytest.raises(KeyboardInterrupt):
        with held():
            send(signal.SIGINT)
            reached.append("the block's end")
    assert reached == ["the block's end"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_nested_blocks_hand_the_signal_to_the_one_around_them():
    reached = []
    with pytest.raises(KeyboardInterrupt):
        with held():
            with held():
                send(signal.SIGINT)
            reached.append("after the inner block")
    assert reached == ["after the inner block"]


def test_a_handler_of_its_own_gets_every_signal_after_the_block_and_an_ignored_one_stays_ignored():
    """As the run loop's handler needs: a first Ctrl-C asks to stop, a second aborts."""
    got = []
    before = signal.signal(signal.SIGTERM, lambda signum, frame: got.append(signum))
    try:
        with held():
            send(signal.SIGTERM)
            send(signal.SIGTERM)
            assert got == []
        assert got == [signal.SIGTERM, signal.SIGTERM]
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        with held():
            assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN     # not held: a child inherits it
            send(signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    finally:
        signal.signal(signal.SIGTERM, before)
        signal.signal(signal.SIGINT, signal.default_int_handler)


def test_outside_the_main_thread_nothing_is_held():
    seen = []

    def block():
        with held():
            seen.append(signal.getsignal(signal.SIGINT))
    t = threading.Thread(target=block)
    t.start()
    t.join()
    assert seen == [signal.default_int_handler]


def test_a_handler_set_from_c_is_left_as_it_is(monkeypatch):
    """signal.getsignal says None for a handler not set from Python, which signal.signal
    cannot put back: that signal is not held."""
    real = signal.getsignal
    monkeypatch.setattr(signal, "getsignal", lambda s: None if s == signal.SIGTERM else real(s))
    before = real(signal.SIGTERM)
    with held():
        assert real(signal.SIGTERM) is before            # untouched
        assert real(signal.SIGINT) is not signal.default_int_handler
    assert real(signal.SIGINT) is signal.default_int_handler
