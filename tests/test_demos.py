"""Every script in demos/ runs headless in a short form.

``SHORT_FORMS`` maps each demo to the arguments of its short form and to the files it
must write ({tmp} is a fresh folder). A demo missing from the table fails
``test_every_demo_has_a_short_form``.
"""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

DEMOS_DIR = Path(__file__).parent.parent / "demos"
HELPER_MODULES = {"common.py"}          # shared code of the demos, not a demo

SHORT_FORMS: dict[str, tuple[list[str], list[str]]] = {
    "coarsening.py": (["--arch", "cpu", "--headless", "--size", "16", "--taps", "3", "-o", "{tmp}/demo.gif"],
                      ["demo.gif"]),
    "performance.py": (["--quick", "--arch", "cpu", "--out", "{tmp}"],
                       ["perf_tap_vs_N.png", "perf_iterations_vs_k.png", "data/performance.json"]),
}


def load(path: Path):
    spec = importlib.util.spec_from_file_location(f"demo_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_every_demo_has_a_short_form():
    demos = {p.name for p in DEMOS_DIR.glob("*.py")} - HELPER_MODULES
    tested_elsewhere = {"accuracy.py", "fig1.py", "fig2.py", "fig3.py", "fig4.py", "finite_size.py",
                        "readings.py", "peak_rules.py"}
    assert demos - set(SHORT_FORMS) - tested_elsewhere == set()


@pytest.mark.parametrize("name", sorted(SHORT_FORMS))
def test_demo_runs_headless(name, tmp_path):
    args, outputs = SHORT_FORMS[name]
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    assert load(DEMOS_DIR / name).main(args) == 0
    for out in outputs:
        assert (tmp_path / out).stat().st_size > 0, out
