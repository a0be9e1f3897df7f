"""The registry of initial states (initial.INITIAL_STATES): one path for
Simulation(initial=...) and for a scene's [initial] table."""
import numpy as np
import pytest

import taichi_heaplets as th
from taichi_heaplets import initial
from taichi_heaplets import reference as ref
from taichi_heaplets import scene as sc

MODEL = th.ModelParams(tapping_intensity=12.0)


def scene(extra: str, size: int = 24, replicas: str = "") -> sc.Scene:
    return sc.loads_scene(f"[lattice]\nsize = {size}\n{replicas}[model]\ntapping_intensity = 12.0\n"
                          f"[run]\nseed = 3\ntaps = 1\n{extra}")


def relaxed(heights, shape=(24, 24), **kw):
    sim = th.Simulation(shape, MODEL, initial=heights, **kw)
    sim.relax()
    return sim.heights()


def test_the_registry_holds_random_file_and_two_heaps():
    assert list(initial.INITIAL_STATES) == ["random", "file", "two_heaps"]
    assert [k for k, s in initial.INITIAL_STATES.items() if s.seeded] == ["random"]


@pytest.mark.parametrize("spec", [None, "random", {"kind": "random"}, {}])
def test_random_is_an_ordinary_entry(spec):
    """Every way of asking for the random state gives the paper's: uniform in [0, 5] from
    the seed, then relaxed."""
    sim = th.Simulation((24, 24), MODEL, seed=4, initial=spec)
    want = relaxed(ref.initial_heights((24, 24), 4, np.float32))
    np.testing.assert_array_equal(sim.heights(), want)


def test_random_gives_each_replica_its_own_seed():
    sim = th.Simulation((16, 16), MODEL, seed=[7, 2], initial="random")
    for r, seed in enumerate((7, 2)):
        np.testing.assert_array_equal(sim.heights(r), relaxed(ref.initial_heights((16, 16), seed, np.float32),
                                                                (16, 16)))


def test_a_construction_by_name_or_spec_is_built_and_relaxed():
    built = initial.two_heaps((24, 24), MODEL, overlap=0.5)
    sim = th.Simulation((24, 24), MODEL, initial={"kind": "two_heaps", "overlap": 0.5})
    np.testing.assert_array_equal(sim.heights(), relaxed(built))
    kept = th.Simulation((24, 24), MODEL, initial={"kind": "two_heaps", "overlap": 0.5, "relax": False})
    np.testing.assert_array_equal(kept.heights(), built.astype(np.float32))
    default = th.Simulation((24, 24), MODEL, replicas=2, initial="two_heaps")
    for r in range(2):
        np.testing.assert_array_equal(default.heights(r), relaxed(initial.two_heaps((24, 24), MODEL)))


def test_a_scene_and_a_simulation_build_the_same_state(tmp_path):
    s = scene('[initial]\nkind = "two_heaps"\nradii = [0.2, 0.15]\nslope = 0.8\n')
    assert s.initial == {"kind": "two_heaps", "radii": (0.2, 0.15), "overlap": 0.3, "slope": 0.8,
                         "background": 1.0, "relax": True}
    np.testing.assert_array_equal(s.build_simulation().heights(),
                                  th.Simulation((24, 24), MODEL, initial=s.initial).heights())
    np.testing.assert_array_equal(s.initial_heights(), initial.two_heaps((24, 24), MODEL, radii=(0.2, 0.15),
                                                                         slope=0.8))
    assert scene("").initial_heights() is None                          # drawn by the Simulation


def test_a_file_relaxed_or_kept(tmp_path, rng):
    field = rng.uniform(0, 5, (24, 24)).astype(np.float32)
    np.save(tmp_path / "h.npy", field)
    np.savez(tmp_path / "s.npz", heights=field[None])
    path = str(tmp_path / "h.npy")
    np.testing.assert_array_equal(th.Simulation((24, 24), MODEL, initial={"kind": "file", "path": path}).heights(),
                                  relaxed(field))
    kept = th.Simulation((24, 24), MODEL, initial={"kind": "file", "path": str(tmp_path / "s.npz"), "relax": False})
    np.testing.assert_array_equal(kept.heights(), field)
    assert not np.array_equal(field, relaxed(field))
    s = scene(f'[initial]\nkind = "file"\npath = "{path}"\nrelax = false\n', size=24)
    np.testing.assert_array_equal(s.build_simulation().heights(), field)


@pytest.mark.parametrize("spec, message", [
    ("three_heaps", "initial: kind = 'three_heaps' is not allowed; choose one of 'random', 'file', 'two_heaps'"),
    ({"kind": "two_heaps", "radii": [0.7, 0.1]}, "initial: radii[0] = 0.7 is out of range; allowed: (0, 0.5]"),
    ({"kind": "two_heaps", "overlap": "0.5"}, "initial: overlap = '0.5' is not allowed: it is a string"),
    ({"kind": "two_heaps", "slop": 1.0}, "initial: unknown key 'slop' (did you mean 'slope'?); allowed: kind, "
                                         "radii, overlap, slope, background, relax"),
    ({"kind": "random", "path": "x.npy"}, "initial: unknown key 'path'; allowed: kind, relax"),
    ({"kind": "file"}, "initial: path is required"),
    ({"kind": "file", "path": "h.txt"}, "is not allowed; give a .npy or .npz file"),
    ({"kind": "file", "path": "missing.npy"}, "missing.npy': no such file"),
    ({"kind": "file", "path": "h.npy", "key": "zzz"}, "initial: key = 'zzz' is not allowed with a .npy file, which "
                                                      "holds one array; key names an array of a .npz archive"),
    ({"kind": "two_heaps", "relax": 1}, "initial: relax = 1 is not allowed; give true or false"),
    ({"kind": "random", "relax": False, "path": "x"}, "initial: unknown key 'path'; allowed: kind, relax"),
    ({"overlap": 0.5}, "initial: unknown key 'overlap'; allowed: kind, relax (no kind is given, so it is "
                       "'random'; give kind, one of random, file, two_heaps)"),
])
def test_bad_specs_name_the_key_the_value_and_what_is_allowed(spec, message):
    with pytest.raises(ValueError) as e:
        th.Simulation((24, 24), MODEL, initial=spec)
    assert str(e.value).startswith("initial: ") and message.removeprefix("initial: ") in str(e.value)


def test_the_random_state_unrelaxed_on_request():
    """relax = false gives the seed's uniform field as drawn; the default spec stays as it
    was (a sweep's run ids hash it)."""
    from taichi_heaplets import initial, reference
    drawn = th.Simulation((16, 16), MODEL, seed=4, initial={"kind": "random", "relax": False}).heights()
    np.testing.assert_array_equal(drawn, reference.initial_heights((16, 16), 4))
    relaxed = th.Simulation((16, 16), MODEL, seed=4).heights()
    assert not np.array_equal(relaxed, drawn)
    np.testing.assert_array_equal(th.Simulation((16, 16), MODEL, seed=4, initial={"relax": True}).heights(), relaxed)
    assert initial.simulation_spec({"kind": "random", "relax": True}, (16, 16), None) == {"kind": "random"}


def test_a_file_must_hold_the_lattice(tmp_path):
    np.save(tmp_path / "h.npy", np.ones((3, 8, 8)))
    spec = {"kind": "file", "path": str(tmp_path / "h.npy")}
    with pytest.raises(ValueError, match=r"holds an array of shape \(3, 8, 8\); the lattice needs \(8 x 8\)$"):
        th.Simulation((8, 8), MODEL, initial=spec)
    sim = th.Simulation((8, 8), MODEL, replicas=3, initial={**spec, "relax": False})
    np.testing.assert_array_equal(sim.heights(), np.ones((3, 8, 8), np.float32))


def test_a_new_state_is_one_entry(monkeypatch):
    """A state entered in the registry is there for the Simulation and for scenes, its
    options checked like the others'."""
    def flat(shape, model, height=1.0):
        return np.full(shape, height)
    entry = initial.construction(flat, {"height": (1.0, lambda n, v: initial.check_range(n, v, lo=0))}, "flat")
    monkeypatch.setitem(initial.INITIAL_STATES, "flat", entry)
    sim = th.Simulation((8, 8), MODEL, initial={"kind": "flat", "height": 2.5})
    np.testing.assert_array_equal(sim.heights(), np.full((8, 8), 2.5, np.float32))
    assert scene('[initial]\nkind = "flat"\n').initial == {"kind": "flat", "height": 1.0, "relax": True}
    with pytest.raises(sc.SceneError, match=r"\[initial\] height = -1 is out of range; allowed: \[0, inf\)"):
        scene('[initial]\nkind = "flat"\nheight = -1\n')
