"""The one place ``ti.init`` is called.

``init(arch="auto", precision="f32", threads=None)`` starts Taichi on the asked
backend and reports the arch actually obtained: ``TI_ARCH`` in the environment
overrides the argument, and "auto" falls back to the CPU when no GPU is present (and
says so in the log, and in ``Backend.fallback``). An arch named explicitly ("cuda",
"vulkan", "gpu", or a GPU in ``TI_ARCH``) that this machine does not have is an error
(``ArchUnavailable``): Taichi itself would run on the CPU instead, or crash.
Calling it again with the same settings does nothing; other settings reset Taichi
(every field allocated before is then gone, so build Simulations after init). Each
reset starts a new ``generation()``; a Simulation made under an earlier one raises
``BackendResetError`` when it is used.

``ndarray`` allocates the package's Taichi ndarrays. Taichi 1.7.4 frees an ndarray
through whatever runtime is current when its Python object dies; after a reset that is
the new runtime, which then frees one of its own live ndarrays if it happens to sit at
the old one's address (its next kernel launch fails with "argument not found", or
worse). Before a reset, ``init`` therefore collects the garbage while the old runtime
still exists and detaches the ndarrays still alive, so that they never free anything.
"""
from __future__ import annotations

import contextlib
import gc
import io
import logging
import os
import weakref
from dataclasses import dataclass

import taichi as ti

from .params import ARCHS, PRECISIONS

log = logging.getLogger("taichi_heaplets")

CPU_ARCHS = ("x64", "arm64")


def versions() -> dict[str, str]:
    """The versions a result depends on: the package's, its realisation of the draws
    (``schema.REALISATION``), Taichi's, NumPy's and Python's."""
    import platform

    import numpy as np

    from . import __version__
    from .schema import REALISATION
    return {"taichi_heaplets": __version__, "realisation": REALISATION, "taichi": ".".join(map(str, ti.__version__)),
            "numpy": np.__version__, "python": platform.python_version()}


class ArchUnavailable(ValueError):
    """An arch named explicitly is not present on this machine."""


class BackendResetError(RuntimeError):
    """An object made before ``init`` re-initialised Taichi is used after it."""


@dataclass(frozen=True)
class Backend:
    """What ``init`` obtained."""

    arch: str          # the arch Taichi runs on: "x64", "arm64", "cuda", "vulkan", ...
    precision: str     # "f32" or "f64"
    threads: int | None
    requested: str     # the arch asked for
    vectors: bool = False   # Taichi vectors compile to vector instructions (real_matrix_scalarize off)
    fallback: str | None = None   # why "auto" runs on the CPU (None: it got what it asked for)

    @property
    def is_gpu(self) -> bool:
        return self.arch not in CPU_ARCHS

    @property
    def cpu_threads(self) -> int:
        """The threads a CPU loop runs on (all cores when ``threads`` is None)."""
        return self.threads if self.threads is not None else (os.cpu_count() or 1)

    @property
    def real(self):
        return ti.f64 if self.precision == "f64" else ti.f32

    @property
    def lanes(self) -> int:
        """Lanes of the CPU relaxation's vectors (kernels.avalanche): 512 bits of reals
        (one AVX-512 register, two AVX2 ones); 0 on GPUs, which take a site per thread,
        and on a CPU that Taichi fell back to from a GPU arch (vectors not enabled)."""
        if self.is_gpu or not self.vectors:
            return 0
        return 8 if self.precision == "f64" else 16


_current: Backend | None = None
#: the warnings of ``init`` said so far in this process
_SAID: set[str] = set()
_settings: tuple | None = None
_ndarrays: "weakref.WeakSet" = weakref.WeakSet()     # the live ndarrays of the current runtime
_detached_classes: dict[type, type] = {}
_generation = 0     # how many times Taichi was started in this process
_before_reset: list = []    # what to drop before Taichi restarts (kernels.prepared)


def before_reset(hook) -> None:
    """Call ``hook()`` before every restart of Taichi (``init`` with other settings)."""
    _before_reset.append(hook)


def generation() -> int:
    """A number that changes whenever ``init`` (re)starts Taichi: what a Simulation
    compares at its entry points to find that its fields were freed by a reset."""
    return _generation


def check_generation(made: int, what: str = "this Simulation") -> None:
    """Raise BackendResetError when Taichi was re-initialised since generation ``made``."""
    if made != _generation:
        now = f" (now {_current.arch}, {_current.precision})" if _current is not None else ""
        raise BackendResetError(
            f"{what} was made before taichi_heaplets.init() re-initialised the backend{now}, which freed "
            "its fields; make a new one after init (keep Simulation.state() from before the init to "
            "continue it with Simulation.from_state)")


def nbytes(a) -> int:
    """The bytes of a Taichi ndarray, from its element count and size (nothing is copied)."""
    return a.arr.nelement() * a.arr.element_size()


def device_bytes() -> int:
    """The bytes of every live array the package has made on the current runtime (``nbytes``)."""
    return sum(nbytes(a) for a in list(_ndarrays))


def ndarray(dtype, shape):
    """``ti.ndarray(dtype, shape)``, registered so that a later ``init`` that resets the
    runtime detaches it (module docstring)."""
    a = ti.ndarray(dtype, shape=shape)
    _ndarrays.add(a)
    return a


def _detach_ndarrays() -> None:
    """Before a reset: free the dead ndarrays under their own runtime, and make the live
    ones forget it (their memory goes with the old runtime; using them is an error)."""
    gc.collect()
    for a in list(_ndarrays):
        cls = type(a)
        if cls not in _detached_classes:
            _detached_classes[cls] = type(f"Detached{cls.__name__}", (cls,), {"__del__": lambda self: None})
        a.__class__ = _detached_classes[cls]
    _ndarrays.clear()


def _arch_of(name: str):
    return {"auto": None, "cpu": ti.cpu, "gpu": ti.gpu, "cuda": ti.cuda, "vulkan": ti.vulkan}[name]


def init(arch: str = "auto", precision: str = "f32", threads: int | None = None,
         debug: bool = False) -> Backend:
    """Start Taichi. Returns the Backend obtained (arch as Taichi reports it).

    arch       "auto" (a GPU when there is one, else the CPU), "cpu", "gpu", "cuda", "vulkan".
    precision  "f32" (default) or "f64": the type of the height field and its arithmetic.
    threads    CPU threads (None: all cores). Sweep workers should set it.

    A call with the settings in use (threads = the core count being the same as None)
    returns the running backend; other settings restart Taichi, which then compiles
    every kernel again.
    """
    global _current, _settings, _generation
    _check_arch_name(arch)
    if precision not in PRECISIONS:
        raise ValueError(f"precision = {precision!r} is not allowed; choose 'f32' or 'f64'")
    if threads is not None and (isinstance(threads, bool) or int(threads) != threads or threads < 1):
        raise ValueError(f"threads = {threads!r} is out of range; allowed: None or an integer >= 1")
    check_ti_arch()
    # threads=None is Taichi's default, every core: the same setting as threads = the core count
    settings = (arch, precision, threads if threads is not None else os.cpu_count(), debug, os.environ.get("TI_ARCH"))
    if _current is not None and settings == _settings:
        return _current
    requested, named, fallback = _resolve(arch)       # ArchUnavailable before Taichi is touched
    if _current is not None:
        for hook in _before_reset:
            hook()
        _detach_ndarrays()
        ti.reset()
        _current = _settings = None
    kwargs = dict(default_fp=ti.f64 if precision == "f64" else ti.f32, default_ip=ti.i32, fast_math=False,
                  debug=debug, log_level=ti.WARN)
    if threads is not None:
        kwargs["cpu_max_num_threads"] = int(threads)
    on_cpu = os.environ["TI_ARCH"] in CPU_ARCHS if "TI_ARCH" in os.environ else requested == ti.cpu
    if on_cpu:
        # Taichi vectors stay LLVM vectors, i.e. SIMD instructions: the CPU relaxation's
        # lanes (kernels.avalanche); no other kernel uses vectors, and GPUs need none.
        kwargs["real_matrix_scalarize"] = False
    _generation += 1
    said = io.StringIO()
    with contextlib.redirect_stdout(said):          # Taichi prints "[Taichi] Starting on arch=...": to the log
        ti.init(arch=requested, **kwargs)
    for line in said.getvalue().splitlines():
        log.info("%s", line)
    got = str(ti.lang.impl.current_cfg().arch).split(".")[-1]
    if named is not None and not _obtained(named, got):
        # Taichi fell back to the CPU (it does so with only a warning of its own)
        ti.reset()
        raise ArchUnavailable(f"{_named_text(arch, named)} is not available on this machine: Taichi could not "
                              f"start it and would run on {got}; archs present: {', '.join(available_archs())}; "
                              "use arch = 'auto' to run on what there is")
    if named is None and got in CPU_ARCHS and requested != ti.cpu:
        fallback = f"Taichi could not start {requested.name}"
    _current = Backend(arch=got, precision=precision, threads=threads, requested=arch, vectors=on_cpu,
                       fallback=fallback if got in CPU_ARCHS else None)
    _settings = settings
    if "TI_ARCH" in os.environ:
        log.warning("TI_ARCH=%s overrides arch=%r", os.environ["TI_ARCH"], arch)
    if _current.fallback:       # a warning once a process (a serial sweep starts Taichi for every run)
        said = f"arch = 'auto' runs on the CPU ({got}): {_current.fallback}"
        (log.info if said in _SAID else log.warning)("%s", said)
        _SAID.add(said)
    cores = os.cpu_count() or 1
    if got in CPU_ARCHS and threads is not None and threads > cores:
        said = (f"threads = {threads} is more than this machine's {cores} cores: the CPU loops then share cores "
                "and run no faster, often slower")
        (log.info if said in _SAID else log.warning)("%s", said)
        _SAID.add(said)
    v = versions()
    log.info("taichi_heaplets %s on Taichi %s, arch=%s (asked %s), precision=%s, threads=%s", v["taichi_heaplets"],
             v["taichi"], got, arch, precision, threads or "all")
    return _current


def _check_arch_name(arch: str) -> None:
    if arch not in ARCHS:
        raise ValueError(f"arch = {arch!r} is not allowed; choose one of {', '.join(map(repr, ARCHS))}")


def _named_text(arch: str, named: str) -> str:
    return f"TI_ARCH = {named!r}" if "TI_ARCH" in os.environ else f"arch = {arch!r}"


def _obtained(named: str, got: str) -> bool:
    """Whether Taichi's arch ``got`` is the one named ("gpu": any GPU)."""
    if named == "cpu":
        return got in CPU_ARCHS
    if named == "gpu":
        return got not in CPU_ARCHS
    return got == named


def _resolve(arch: str):
    """(the Taichi arch to ask for, the arch named explicitly or None for "auto", why
    "auto" takes the CPU or None). Raises ArchUnavailable for a named arch that the
    drivers say is absent: asking Taichi for it would fall back to the CPU, and on a
    machine without a GPU ``ti.gpu`` can crash the process (Taichi 1.7.4)."""
    env = os.environ.get("TI_ARCH")
    if env is not None:
        named = "cpu" if env in CPU_ARCHS else env
        if named == "cuda" and not _cuda_device():
            raise ArchUnavailable(f"TI_ARCH = 'cuda' is not available on this machine: no CUDA device found "
                                  f"(libcuda.so.1 missing or reporting none); archs present: "
                                  f"{', '.join(available_archs())}")
        return ti.cpu, named, None      # Taichi takes the arch from TI_ARCH
    if arch == "auto":
        # Probe for a CUDA device through the driver itself (see above).
        if _cuda_device():
            return ti.cuda, None, None
        return ti.cpu, None, "no CUDA GPU found"
    if arch == "cpu":
        return ti.cpu, "cpu", None
    present = available_archs()
    if arch == "gpu":
        if "cuda" in present:
            return ti.cuda, "gpu", None
        if "vulkan" in present:
            return ti.vulkan, "gpu", None
    elif arch in present:
        return _arch_of(arch), arch, None
    why = {"cuda": "no CUDA device found (libcuda.so.1 missing or reporting none)",
           "vulkan": "no Vulkan loader (libvulkan.so.1) found",
           "gpu": "no CUDA device or Vulkan loader found"}[arch]
    raise ArchUnavailable(f"arch = {arch!r} is not available on this machine: {why}; archs present: "
                          f"{', '.join(present)}; use arch = 'auto' to run on what there is")


TI_ARCH_NAMES = ("x64", "arm64", "cuda", "vulkan", "metal", "opengl", "gles", "amdgpu", "dx11", "dx12")


def check_ti_arch() -> None:
    """Taichi aborts the process on an unknown TI_ARCH: check it first; "cpu" means the host CPU.
    Raises ValueError naming the value and the names allowed."""
    name = os.environ.get("TI_ARCH")
    if name is None:
        return
    if name == "cpu":
        import platform
        os.environ["TI_ARCH"] = name = "arm64" if platform.machine() in ("aarch64", "arm64") else "x64"
    if name not in TI_ARCH_NAMES:
        raise ValueError(f"TI_ARCH = {name!r} is not a Taichi arch; use one of {', '.join(TI_ARCH_NAMES)} or cpu")


def current() -> Backend:
    """The Backend in use; starts ``init("auto")`` if none was asked for."""
    if _current is None:
        return init("auto")
    return _current


def current_or_none() -> Backend | None:
    """The Backend in use, or None when ``init`` has not started Taichi; starts nothing
    (what a caller that re-initialises Taichi keeps, to restore it afterwards)."""
    return _current


def check_available(arch: str) -> None:
    """Raise ArchUnavailable when ``arch`` (one of ``ARCHS``, or the one ``TI_ARCH`` names)
    is not present on this machine, as ``init`` would, but asking the drivers only:
    Taichi is not started."""
    _check_arch_name(arch)
    check_ti_arch()
    _resolve(arch)


def available_archs() -> list[str]:
    """The archs this machine offers, probed through the drivers (Taichi is not started)."""
    import ctypes
    out = ["cpu"]
    if _cuda_device():
        out.append("cuda")
    try:
        ctypes.CDLL("libvulkan.so.1")
        out.append("vulkan")
    except OSError:
        pass
    return out


def auto_arch() -> str:
    """The arch that ``init("auto")`` picks here."""
    return "cuda" if _cuda_device() else "cpu"


def _cuda_device() -> bool:
    try:
        import ctypes
        lib = ctypes.CDLL("libcuda.so.1")
        n = ctypes.c_int(0)
        return lib.cuInit(0) == 0 and lib.cuDeviceGetCount(ctypes.byref(n)) == 0 and n.value > 0
    except OSError:
        return False
