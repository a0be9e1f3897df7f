"""Recorders: what a run writes, each on a schedule (``every``, ``at``, ``geometric``).

    from taichi_heaplets.recorders import Metrics, Snapshots, Movie, Stills, Progress, every, at, geometric
    sim.run(100, [Metrics("metrics.csv"), Movie("m.mp4", every(1))], progress=Progress(100))

Each recorder has ``initialize(sim)``, ``due(k)``, ``handle(sim, record)`` and
``finalize(sim)`` (the protocol of ``Simulation.run``). Only the recorders a run asks
for are built, and only they copy the field to the host, on their taps only. The
movie and still recorders import matplotlib, Pillow and imageio-ffmpeg when they run.
"""
from .base import Recorder, host_field, host_state, initial_record
from .metrics import Metrics, read_metrics
from .movie import Movie, Stills
from .progress import Progress
from .schedule import Schedule, at, every, geometric
from .snapshots import Snapshots, list_snapshots, read_checkpoint, write_checkpoint

__all__ = ["Recorder", "Metrics", "Snapshots", "Movie", "Stills", "Progress", "Schedule", "every", "at",
           "geometric", "host_field", "host_state", "initial_record", "read_metrics", "read_checkpoint",
           "write_checkpoint", "list_snapshots"]

