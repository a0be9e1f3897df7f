"""What a scene needs in memory, estimated before anything is allocated.

``estimate(scene, backend)`` gives the bytes of the device fields (the Taichi ndarrays a
``Simulation`` allocates, counted from their types and shapes, for either relaxation
scheme) and the host's peak working memory (NumPy copies: the
initial state is drawn in float64, every tap a recorder is due on copies the field,
checkpoints compress it, movies and stills colour and enlarge it), from per-site figures
measured as the peak resident memory of runs of 1024 x 1024 and 2048 x 2048 lattices
(metrics only: 14 B/site in f32, 22 B/site in f64 beyond the fields; with a movie: 40
and 33; the constants below round these up). For the default model (screening, the
nearest-peak rule, 16 lanes) that is 45 B/site of fields and 69 B/site in all in f32
(59 measured at 2048 x 2048), 85 in f64 (83 measured); with a movie 93 (85 measured)
and 109 (94 measured).

On a CPU the device fields live in host memory too, so both figures together are held
against the memory available (``MemAvailable`` of /proc/meminfo, or what the memory
limit of the process's cgroup leaves, when that is less). On a CUDA GPU the device
figure is held against the device's total memory as the driver reports it
(cuDeviceTotalMem of device 0, the one Taichi takes), not its free memory, which would
count against the run whatever Taichi's own memory pool holds once it has started (not
measured on a GPU); the host figure is held against
the host's. On other GPUs the device figure is not checked (there is no driver query to
ask).

``check(scene, backend)`` raises ``MemoryRefused`` with both figures when a scene does
not fit; ``heaplets run --allow-large`` (``start_run(..., allow_large=True)``) runs it
anyway.
"""
from __future__ import annotations

from dataclasses import dataclass

from .params import DEFAULT_SCHEME, SUPER_STEP_SCHEMES

HOST_BYTES_PER_SITE = 24        # NumPy working copies of any run (measured 14 f32, 22 f64)
PICTURE_BYTES_PER_SITE = 24     # more for movies and stills (measured 26 f32, 11 f64)
HOST_BASE = 64 * 2 ** 20        # more kernels compiled, buffers of the writers (35 MB measured at 16 x 16)


class MemoryRefused(RuntimeError):
    """A scene needs more memory than this machine has available."""


@dataclass(frozen=True)
class Estimate:
    device: int          # bytes of the Taichi fields
    host: int            # bytes of the host's working memory (beyond the device fields on a CPU)
    on_cpu: bool         # the device fields are in host memory
    pictures: bool = False   # movies or stills are drawn

    @property
    def total_host(self) -> int:
        """Host memory needed: the working memory, and the fields when they are on the CPU."""
        return self.host + (self.device if self.on_cpu else 0)


def gib(n: float) -> str:
    return f"{n / 2 ** 30:.3g} GiB" if n >= 2 ** 30 else f"{n / 2 ** 20:.3g} MiB"


def device_bytes(shape: tuple[int, int], replicas: int, precision: str, model, lanes: int,
                 scheme: str = DEFAULT_SCHEME) -> int:
    """Bytes of the ndarrays of a ``Simulation`` of ``replicas`` lattices ``shape`` (the
    fields of ``Simulation._allocate`` and the buffers of its relaxation ``scheme``,
    ``kernels.launch.Relaxation``)."""
    N, M = shape
    sites = replicas * N * M
    real = 8 if precision == "f64" else 4
    per_site = 2 * real + 8                      # the field, its second buffer, the scatter's i64 accumulator
    if model.screening > 0:
        from .peak_rules import PEAK_RULES
        # n_T and the peak rule's scratch (none where n_T runs on the relaxation's lifted buffers)
        per_site += PEAK_RULES[model.peak_rule].site_bytes(real, lifted=bool(lanes))
    if lanes:
        per_site += 2 * real                     # the relaxation's lifted copies
    if precision == "f32":
        per_site += 2 * real                     # the relaxation's rounding remainders
    if scheme in SUPER_STEP_SCHEMES:
        per_site += 2 * real                     # two more increments of the super steps (kernels.rkl)
    from .kernels.avalanche import NCOUNTS, NREALS
    from .kernels.reductions import NCOLS
    per_row = NCOLS * 8                          # row partial sums of the measures
    # the row of faces a replica's passes on one thread carry (Relaxation.carry), counted in every layout
    carried = replicas * M * max(lanes, 1) * real
    fixed = replicas * (NREALS * real + NCOUNTS * 4 + 8)     # the relaxation's per-replica state
    if scheme in SUPER_STEP_SCHEMES:             # the stage table and its bounds
        from .kernels import rkl
        fixed += (len(rkl.ROW_STAGES) * (rkl.MAX_STAGES + 1) * 4 + len(rkl.excess_bounds(1.0))) * real
    return sites * per_site + replicas * N * per_row + replicas * 256 + fixed + carried


def estimate(scene, backend) -> Estimate:
    """The memory ``scene`` needs on ``backend`` (a ``backend.Backend``)."""
    from .kernels.launch import lanes_for
    R = scene.replicas or 1
    N, M = scene.shape
    lanes = lanes_for(backend, N)
    device = device_bytes(scene.shape, R, scene.precision, scene.models[0], lanes,
                          getattr(scene.solver, "scheme", DEFAULT_SCHEME))
    from .recorders import registry
    pictures = any(registry.kind(r.kind).pictures for r in scene.recorders)
    per_site = HOST_BYTES_PER_SITE + (PICTURE_BYTES_PER_SITE if pictures else 0)
    return Estimate(device=device, host=HOST_BASE + per_site * R * N * M, on_cpu=not backend.is_gpu,
                    pictures=pictures)


def _read_int(path: str) -> int | None:
    try:
        with open(path, encoding="ascii") as f:
            text = f.read().strip()
        return None if text == "max" else int(text)
    except (OSError, ValueError):
        return None


def _cgroup_room() -> int | None:
    """What the memory limit of this process's cgroup (a container's) leaves: limit - usage
    (cgroup v2 memory.max - memory.current, or v1 limit_in_bytes - usage_in_bytes); None
    without a limit."""
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        lim, use = _read_int(limit), _read_int(usage)
        if lim is not None and use is not None and lim < 2 ** 60:
            return max(0, lim - use)
    return None


def host_memory() -> tuple[int | None, str]:
    """(bytes of host memory available, where the figure comes from): MemAvailable of
    /proc/meminfo, or what a cgroup memory limit leaves when that is less; (None, ...)
    where neither can be read."""
    avail = None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    room = _cgroup_room()
    if room is not None and (avail is None or room < avail):
        return room, "the cgroup memory limit"
    return avail, "MemAvailable"


def available_host() -> int | None:
    """Bytes of host memory available (``host_memory``)."""
    return host_memory()[0]


def available_device(backend) -> tuple[int | None, str]:
    """(bytes the device has for a run, where the figure comes from); (None, why) when it
    cannot be asked (module docstring)."""
    if not backend.is_gpu:
        return available_host(), "MemAvailable"
    if backend.arch != "cuda":
        return None, f"no memory query on {backend.arch}"
    try:
        import ctypes
        lib = ctypes.CDLL("libcuda.so.1")
        total, dev = ctypes.c_size_t(0), ctypes.c_int(0)
        if lib.cuInit(0) == 0 and lib.cuDeviceGet(ctypes.byref(dev), 0) == 0 and \
                lib.cuDeviceTotalMem_v2(ctypes.byref(total), dev) == 0:
            return int(total.value), "the CUDA device's total"
    except (OSError, AttributeError):
        pass
    return None, "the CUDA driver gave no figure"


def check(scene, backend, allow_large: bool = False) -> Estimate:
    """Raise MemoryRefused when ``scene`` needs more memory than is available (unless
    ``allow_large``); return the estimate."""
    est = estimate(scene, backend)
    if allow_large:
        return est
    N, M = scene.shape
    what = f"lattice.size = {N} x {M}" + (f" x {scene.replicas} replicas" if scene.replicas else "") + \
        f" ({scene.precision}" + (", with movies or stills" if est.pictures else "") + ")"
    fix = ("use a smaller lattice.size (or fewer replicas), or give --allow-large to run anyway")
    host_free = available_host()
    host_source = host_memory()[1]
    if est.on_cpu:
        if host_free is not None and est.total_host > host_free:
            raise MemoryRefused(
                f"{scene.source}: {what} needs about {gib(est.device)} of device memory (the fields, on the "
                f"CPU: host memory) and {gib(est.host)} of host working memory, {gib(est.total_host)} in "
                f"all; this machine has {gib(host_free)} available ({host_source}); {fix}")
        return est
    dev_free, source = available_device(backend)
    too_much_device = dev_free is not None and est.device > dev_free
    too_much_host = host_free is not None and est.host > host_free
    if too_much_device or too_much_host:
        raise MemoryRefused(
            f"{scene.source}: {what} needs about {gib(est.device)} of device memory ({backend.arch}: "
            f"{gib(dev_free) if dev_free is not None else 'unknown'} available, {source}) and "
            f"{gib(est.host)} of host memory ({gib(host_free) if host_free is not None else 'unknown'} "
            f"available, {host_source}); {fix}")
    return est
