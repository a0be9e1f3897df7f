"""Recorders: what a run writes, each on a schedule (``every``, ``at``, ``geometric``).

    from taichi_heaplets.recorders import Metrics, Snapshots, Movie, Stills, Progress, every, at, geometric
    sim.run(100, [Metrics("metrics.csv"), Movie("m.mp4", every(1))], progress=Progress(100))

Also ``StructureFactor`` (structure_factor.csv: the radial S(q) and L_S), and
``movie_from_snapshots(run_dir, path, style)``: a movie of a finished run folder's
snapshots (what ``heaplets movie`` does). A new ``Metrics`` (or any table) on a file
that exists starts it afresh; a run continued in chunks keeps one recorder across
``sim.run`` calls, which goes on appending.

Each recorder has ``initialize(sim)``, ``due(k)``, ``handle(sim, record)`` and
``finalize(sim)`` (callbacks of the run loop, ``runloop.run``). Only the recorders a run
asks for are built, and only they copy the field to the host, on their taps only. The
kinds a scene can configure (``[record.<kind>]``) are registered with their options in
``registry``. Names are loaded on first use, so that ``recorders.files`` or
``recorders.schedule`` loads no other module of the package; the movie and still
recorders import matplotlib, Pillow and imageio-ffmpeg only when they run.
"""
from importlib import import_module

_EXPORTS = {
    "Recorder": "base", "host_field": "base", "host_state": "base", "initial_record": "base",
    "Metrics": "metrics", "read_metrics": "metrics", "Movie": "movie", "Stills": "movie",
    "Progress": "progress", "Schedule": "schedule", "every": "schedule", "at": "schedule",
    "geometric": "schedule", "Snapshots": "snapshots", "list_snapshots": "snapshots",
    "read_checkpoint": "snapshots", "write_checkpoint": "snapshots", "StructureFactor": "structure_factor",
    "movie_from_snapshots": "movie",
}

__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        value = getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))
