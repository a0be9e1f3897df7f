"""The layers without Taichi: scene parsing, schedules, the recorder kinds, render, atomic
writes and the record schema load neither Taichi nor the plotting and video libraries,
and render does not load the recorders that use it."""
from __future__ import annotations

import json
import textwrap

import pytest
from helpers import python_child

HEAVY = ("taichi", "matplotlib", "imageio", "imageio_ffmpeg", "PIL")
LIGHT = ["params", "peak_rules", "analysis", "scene", "initial", "recorders.schedule", "recorders.registry", "render", "recorders.files", "schema", "signals"]


def loaded_after(code: str) -> set[str]:
    """The modules loaded by a fresh interpreter after running ``code``."""
    probe = textwrap.dedent(code) + "\nimport sys, json\nprint(json.dumps(sorted(sys.modules)))\n"
    r = python_child(probe, timeout=120)
    return set(json.loads(r.stdout.splitlines()[-1]))


@pytest.mark.parametrize("module", LIGHT)
def test_the_module_loads_no_taichi_nor_plotting(module):
    loaded = loaded_after(f"import taichi_heaplets.{module}")
    assert f"taichi_heaplets.{module}" in loaded
    assert not {m.split(".")[0] for m in loaded} & set(HEAVY)
    assert "taichi_heaplets.simulation" not in loaded


def test_reading_a_scene_with_every_recorder_kind_loads_no_taichi():
    loaded = loaded_after('''
        from taichi_heaplets.recorders import registry
        from taichi_heaplets.scene import loads_scene
        text = "[lattice]\\nsize = 8\\n[model]\\ntapping_intensity = 1.0\\n[run]\\ntaps = 2\\n"
        for kind in registry.kinds():
            table = "[record.%s]" % kind.name if not kind.many else "[[record.%s]]" % kind.name
            text += table + "\\nevery = 1\\n"
        scene = loads_scene(text)
        assert sorted(r.kind for r in scene.recorders) == sorted(registry.names()), scene.recorders
        assert {"metrics", "snapshots", "movie", "stills", "structure_factor"} <= set(registry.names())
        ''')
    assert "taichi" not in loaded and "taichi_heaplets.simulation" not in loaded
    assert "taichi_heaplets.recorders.structure_factor" in loaded        # found by the registry itself


def test_render_does_not_load_the_recorders_that_draw_with_it():
    loaded = loaded_after("import taichi_heaplets.render")
    assert not {"taichi_heaplets.recorders.movie", "taichi_heaplets.recorders.metrics",
                "taichi_heaplets.recorders.base"} & loaded
    assert "taichi_heaplets.render" in loaded_after("import taichi_heaplets.recorders.movie")
