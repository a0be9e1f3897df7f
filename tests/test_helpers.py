"""The test helpers' own behaviour where a mistake would hide failures."""
import pytest

from helpers import python_child

DIES_ONCE = """
import os, signal
marker = {marker!r}
if not os.path.exists(marker):
    open(marker, "w").close()
    os.kill(os.getpid(), signal.SIGSEGV)
print("second run")
"""


def test_a_child_that_dies_of_a_signal_once_is_run_again_with_a_warning(tmp_path):
    with pytest.warns(UserWarning, match="died of SIGSEGV; run once more"):
        out = python_child(DIES_ONCE.format(marker=str(tmp_path / "ran")))
    assert out.stdout.strip() == "second run"


def test_a_child_that_dies_twice_or_exits_wrongly_fails(tmp_path):
    with pytest.warns(UserWarning), pytest.raises(AssertionError, match="exited with -11, not 0"):
        python_child("import os, signal; os.kill(os.getpid(), signal.SIGSEGV)")
    with pytest.raises(AssertionError, match="exited with 3, not 0"):
        python_child("raise SystemExit(3)")
    assert python_child("raise SystemExit(3)", returncode=3).returncode == 3
