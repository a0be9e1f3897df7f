"""Every script in demos/ runs headless in a short form."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

DEMOS = sorted((Path(__file__).parent.parent / "demos").glob("*.py"))


def load(path: Path):
    spec = importlib.util.spec_from_file_location(f"demo_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("path", DEMOS, ids=lambda p: p.stem)
def test_demo_runs_headless(path, tmp_path, capsys):
    out = tmp_path / "demo.gif"
    assert load(path).main(["--arch", "cpu", "--headless", "--size", "16", "--taps", "3", "-o", str(out)]) == 0
    assert out.stat().st_size > 0 and "(4 frames)" in capsys.readouterr().out
