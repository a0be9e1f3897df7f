"""Run by each worker process of the local Dask cluster as it starts (the cluster's
``distributed.worker.preload``): the worker ignores SIGINT, so a Ctrl-C at the terminal,
which signals the whole process group, stops the sweep through its own process (which
cancels the work and closes the cluster) and no worker prints a traceback. A worker that
Dask starts again after one died runs it too."""
from __future__ import annotations

import signal
import threading


def dask_setup(worker) -> None:
    if threading.current_thread() is threading.main_thread():       # where a handler can be set
        signal.signal(signal.SIGINT, signal.SIG_IGN)
