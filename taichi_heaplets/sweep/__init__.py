"""Ensembles and parameter sweeps: many metrics-only runs of one scene, on Dask or serially.

    heaplets sweep assets/sweeps/small.toml -o sweeps/small            # a local Dask cluster
    heaplets sweep SWEEP -o DIR --scheduler tcp://host:8786            # an existing cluster
    heaplets sweep SWEEP -o DIR --serial                               # no Dask, one run after another

A sweep file (TOML) names a base scene and the axes to vary::

    name = "small"
    scene = "../scenes/demo.toml"     # optional: a scene file, relative to this file
    [base]                            # optional: scene keys set for every run (dotted or as tables)
    lattice.size = 32
    run.taps = 30
    [axes]                            # every combination of these is run
    A = [8.0, 16.0]                   # = model.tapping_intensity
    size = [32, 48]                   # = lattice.size; a non-square lattice is [[N, M]]
    runs = 3                          # seeds run.seed, run.seed + 1, ... (or seeds = [1, 5, 9])
    [[grid]]                          # optional: several products, run one after the other;
    A = [17.6]                        # each takes [axes] as its defaults
    size = 120
    runs = 5
    [tasks]
    threads = 1                       # CPU threads of each run's Taichi
    batch = 1                         # runs that differ only in A and seed may share one Simulation

Axis keys are dotted scene keys (``model.hop_scale``, ``solver.slope_tolerance``,
``initial.background``, ``backend.precision``, ``run.taps``), a bare field name of
``ModelParams`` or ``SolverParams``, or one of the short names in ``ALIASES``. A value
is a list of values, or one value. Without ``scene`` the ``[base]`` table must give at
least the lattice size, the taps and A (or an A axis).

A run is a plain metrics-only run of the scene: the scene's recorders are dropped (no
movies, frames, stills or snapshots; matplotlib, Pillow and imageio-ffmpeg are not imported), it runs
``run.taps`` taps (``wall_time`` and ``saturation`` are not used: the runs of one point
must have the same length) and returns its history: V(k) and the other measures.

The output folder::

    DIR/
      sweep.json         the sweep: its file, and every run's id, parameters and seed
      runs/<id>.json     one finished run: parameters, seed, the scene as run, the history
                         (k, V, l, mass, iterations, seconds, ...), backend, host, time
      failed/<id>.json   a run that failed: its parameters, seed, the error and traceback
      results.csv        the tidy table: one row per run and tap (results.parquet too when
                         pyarrow is installed)
      mean_curves.csv    per parameter point and tap: runs, mean V and l, their spread
      summary.csv        per parameter point: runs, V at the last tap, z ± error (analysis.fit_ensemble)

A run's id is a readable label of its varied parameters and seed (``A16_N32_M32_s2_``)
and a hash of its scene as run (``5f0c9e1a2b``), so a run whose scene changed is run
again. Each result is written as soon as its run ends (atomically: a temporary file,
then rename); running the sweep again skips every run
whose result is there and retries the failed ones. The scene of every run is checked
before any run starts, with the mass of its initial state and, when the runs go to this
machine (serial, a local cluster), its arch: a bad value at any point (``A = [8.0, -3]``,
``initial.background = 1e9``) stops the sweep with the points and their errors, and
nothing is run. A run that raises is reported with
its error and parameters while the others go on; the run of a worker process that dies
is given to another worker (Dask's ``allowed-failures``, ``--retries``).

Workers are started with spawn and each run calls ``taichi_heaplets.init(arch, precision,
threads)`` inside its worker (Taichi is never started before a fork). Taichi is one per
process, so runs in one worker process take turns (a lock) even when the worker has
several threads: give workers one thread each and Taichi ``threads`` of its own.
A serial sweep runs on the same ``threads`` as the workers, so its table is the same
bit for bit (the float64 sums of the measures are added in thread order).

The package's modules: ``spec`` (reading and checking a sweep file), ``tasks`` (one task,
in a worker), ``execute`` (running a sweep: the checks, the folder, serial or Dask),
``results`` (the folder's results, the tables and the summary). The command is
``taichi_heaplets.commands.sweep``.

Importing this package (the command's parser) imports neither Taichi nor Dask; reading a
sweep file imports Taichi (not started), running one imports Dask and tqdm.
"""
from __future__ import annotations

from .execute import (DASK_MISSING, Failure, SweepResult, check_archs, check_runs, import_distributed,
                      run_sweep)
from .results import (CURVES, FAILED, MANIFEST, MEASURE_COLUMNS, RESULTS, RUNS, SUMMARY, build_table,
                      format_summary, mean_curves, read_result, read_table, summarize, table_csv, write_table)
from .spec import ALIASES, SEED_KEYS, SWEEP_KEYS, TASK_KEYS, Run, Sweep, SweepError, load_sweep, loads_sweep
from .spec import tomllib       # the TOML reader the sweep files are read with (tomli on Python 3.10)
from .tasks import run_task

__all__ = ["ALIASES", "CURVES", "DASK_MISSING", "FAILED", "MANIFEST", "MEASURE_COLUMNS", "RESULTS", "RUNS",
           "SEED_KEYS", "SUMMARY", "SWEEP_KEYS", "TASK_KEYS", "Failure", "Run", "Sweep", "SweepError",
           "SweepResult", "build_table", "check_archs", "check_runs", "format_summary", "import_distributed",
           "load_sweep", "loads_sweep", "mean_curves", "read_result", "read_table", "run_sweep", "run_task",
           "summarize", "table_csv", "tomllib", "write_table"]
