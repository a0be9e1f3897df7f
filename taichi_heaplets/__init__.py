"""taichi_heaplets: the Goh & Jacobs semi-continuum model of tapped granular layers,
on Taichi (CPU and GPU).

    import taichi_heaplets as th
    th.init(arch="cpu")
    sim = th.Simulation((80, 80), th.ModelParams(tapping_intensity=16.8), seed=1)
    history = sim.run(taps=30)
"""
from .backend import init
from .params import ModelParams, SolverParams
from .simulation import Guard, RelaxationWarning, Simulation, SimulationError

__version__ = "0.1.0"

__all__ = ["init", "ModelParams", "SolverParams", "Simulation", "Guard", "RelaxationWarning",
           "SimulationError", "__version__"]
