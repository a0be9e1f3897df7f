"""taichi_heaplets: the Goh & Jacobs semi-continuum model of tapped granular layers,
on Taichi (CPU and GPU).

    import taichi_heaplets as th
    th.init(arch="cpu")
    sim = th.Simulation((80, 80), th.ModelParams(tapping_intensity=16.8), seed=1)
    history = sim.run(taps=30)

Names are loaded on first use, so ``taichi_heaplets.analysis`` (NumPy only) does not
start Taichi.
"""
from importlib import import_module

__version__ = "0.4.0"

_EXPORTS = {
    "init": "backend", "ModelParams": "params", "SolverParams": "params",
    "Simulation": "simulation", "Guard": "runloop", "RelaxationWarning": "simulation",
    "SimulationError": "runloop",
}

_SUBMODULES = ("analysis", "backend", "params", "reference", "simulation", "kernels", "scene", "recorders",
               "render", "cli", "runner", "runloop", "schema", "bench", "accuracy", "sweep")

__all__ = [*_EXPORTS, "__version__"]


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return import_module(f".{name}", __name__)
    raise AttributeError(f"module 'taichi_heaplets' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))
