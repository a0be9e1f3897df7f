"""One task of a sweep, run in a worker process (or in this one, for a serial sweep).

A task is a dict ``{"runs": [{"id", "scene"}], "threads": T}`` that pickles as plain
data; Dask workers import ``run_task`` by its module path, ``taichi_heaplets.sweep.tasks``.
Each run is its scene's ``Simulation.run`` (the run loop of ``taichi_heaplets.runloop``)
with the guard of the scene and no recorders.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
import time
from typing import Any

import numpy as np

from ..schema import REALISATION

log = logging.getLogger("taichi_heaplets")

_TASK_LOCK = threading.Lock()       # Taichi is one per process: runs in one process take turns


def run_task(spec: dict[str, Any]) -> list[dict[str, Any]]:
    """Run one task: ``spec = {"runs": [{"id", "scene"}], "threads": T}``; runs of one
    task differ only in A and seed and share one Simulation (replicas). Returns one
    result per run: ``{"id", "status": "ok", "history", ...}`` or ``{"id", "status":
    "failed", "error", "traceback"}``. Errors are returned, not raised; a batch that
    fails is run again one run at a time, so that a bad run fails alone."""
    with _TASK_LOCK:
        results = _run_runs(spec["runs"], spec.get("threads"))
        if len(spec["runs"]) > 1 and any(r["status"] != "ok" for r in results):
            log.warning("a batch of %d runs failed (%s); running its runs one at a time",
                        len(spec["runs"]), results[0].get("error"))
            results = [x for run in spec["runs"] for x in _run_runs([run], spec.get("threads"))]
        return results


def _run_runs(runs: list[dict[str, Any]], threads: int | None) -> list[dict[str, Any]]:
    import traceback
    import warnings
    t0 = time.perf_counter()
    common = {"host": socket.gethostname(), "pid": os.getpid()}
    try:
        from ..backend import init
        from ..scene import loads_scene
        from ..runloop import Guard
        from ..simulation import Simulation
        scenes = [loads_scene(r["scene"], r["id"]) for r in runs]
        s0 = scenes[0]
        be = init(arch=s0.arch, precision=s0.precision, threads=threads)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if len(scenes) == 1:
                sim = s0.build_simulation()
            else:
                heights = s0.initial_heights()
                R = len(scenes)
                sim = Simulation(s0.shape, [s.models[0] for s in scenes], s0.solver, seed=[s.seed for s in scenes],
                                 replicas=R, initial=None if heights is None else np.stack([heights] * R))
                if heights is not None and s0.initial.get("relax", True):
                    sim.relax()
            history = sim.run(s0.taps, guard=Guard(enabled=s0.guard))
        seconds = time.perf_counter() - t0
        notes = sorted({f"{w.category.__name__}: {w.message}" for w in caught})
        out = []
        for r, run in enumerate(runs):
            h = {k: (v[:, r] if sim.batched else v).tolist() for k, v in history.items()}
            out.append({"id": run["id"], "status": "ok", "history": h, "realisation": REALISATION,
                        "seconds": seconds, "replicas": len(runs),
                        "backend": {"arch": be.arch, "precision": be.precision, "threads": be.threads},
                        "warnings": notes, **common})
        return out
    except Exception as e:      # a failed run is a result: the others go on
        err = f"{type(e).__name__}: {e}"
        tb = traceback.format_exc()
        return [{"id": run["id"], "status": "failed", "error": err, "traceback": tb,
                 "seconds": time.perf_counter() - t0, **common} for run in runs]
