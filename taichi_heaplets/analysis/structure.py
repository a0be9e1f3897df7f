"""The structure-factor length of a field: the circularly averaged structure factor
S(q) of a periodic lattice and L_S = 2 pi / <q> (see the package's docstring)."""
from __future__ import annotations

from typing import Any

import numpy as np

from .checks import check_finite, real_array

_FLAT_TOL = 1e-9          # a field whose std is below this times max|n| is flat


def _field(n: Any) -> np.ndarray:
    f = real_array("field", n)
    if f.ndim not in (2, 3):
        raise ValueError(f"field must be a 2-D array (N, M) or a batch (R, N, M), got shape {f.shape}")
    if f.shape[-2] < 2 or f.shape[-1] < 2 or (f.ndim == 3 and f.shape[0] < 1):
        raise ValueError(f"field must have at least 2 sites along each lattice axis, got shape {f.shape}")
    check_finite("field", f)
    return f


def _spacing(spacing: Any) -> tuple[float, float]:
    msg = f"spacing must be a positive number or a pair (dy, dx) of them, got {spacing!r}"
    try:
        s = np.asarray(spacing, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(msg) from None
    if s.ndim == 0:
        s = np.array([s, s])
    if s.shape != (2,) or not np.isfinite(s).all() or (s <= 0).any():
        raise ValueError(msg)
    return float(s[0]), float(s[1])


def _shells(f: np.ndarray, spacing: tuple[float, float]):
    """Per replica and shell: mode count, sum of S, sum of |q| S, sum of |q| (shell 0: q = 0)."""
    N, M = f.shape[-2:]
    d0, d1 = spacing
    g = f.reshape((-1, N, M))
    dev = g - g.mean(axis=(1, 2), keepdims=True)
    S = np.abs(np.fft.fft2(dev)) ** 2 / (N * M)
    q0 = 2 * np.pi * np.fft.fftfreq(N, d0)
    q1 = 2 * np.pi * np.fft.fftfreq(M, d1)
    Q = np.hypot(q0[:, None], q1[None, :])
    dq = 2 * np.pi / max(N * d0, M * d1)
    shell = np.rint(Q / dq).astype(np.int64).ravel()
    nsh = int(shell.max()) + 1
    count = np.bincount(shell, minlength=nsh).astype(np.float64)
    qsum = np.bincount(shell, weights=Q.ravel(), minlength=nsh)
    R = g.shape[0]
    idx = (np.arange(R)[:, None] * nsh + shell[None, :]).ravel()
    Ssum = np.bincount(idx, weights=S.reshape(R, -1).ravel(), minlength=R * nsh).reshape(R, nsh)
    QSsum = np.bincount(idx, weights=(S * Q).reshape(R, -1).ravel(), minlength=R * nsh).reshape(R, nsh)
    scale = np.abs(g).max(axis=(1, 2))
    flat = dev.std(axis=(1, 2)) <= _FLAT_TOL * scale
    return count, qsum, Ssum, QSsum, flat


def radial_structure_factor(n: Any, *, spacing: Any = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The circularly averaged structure factor of a periodic field.

    S(q) = |FFT(n - mean)|^2 / (N M) on the N x M lattice (lattice spacing ``spacing``,
    one number or (dy, dx) for the two axes), averaged over shells of |q| of width
    dq = 2 pi / max(N dy, M dx) (the finest wavenumber step; on a non-square lattice
    some shells hold no mode and are left out). Returns (q, S): q the mean |q| of each
    occupied shell with q > 0, S the mean of S over its modes; for a batch (R, N, M),
    S has shape (R, shells).
    """
    f = _field(n)
    count, qsum, Ssum, _, _ = _shells(f, _spacing(spacing))
    keep = np.flatnonzero(count > 0)
    keep = keep[keep > 0]
    S = Ssum[:, keep] / count[keep]
    return qsum[keep] / count[keep], (S[0] if f.ndim == 2 else S)


def structure_factor_length(n: Any, *, spacing: Any = 1.0) -> float | np.ndarray:
    """L_S = 2 pi / <q>, <q> the first moment of the circularly averaged S(q).

    <q> = sum_shells q_b S_b / sum_shells S_b, with S_b the mean of |FFT(n - mean)|^2
    over the modes of shell b (see ``radial_structure_factor``) and q_b the mean |q| of
    those modes weighted by their power, so a single Fourier mode of wavelength lambda,
    in any direction, gives L_S = lambda exactly. A flat field (std below 1e-9 max|n|)
    has no length: nan. A batch (R, N, M) gives an array of R lengths.
    """
    f = _field(n)
    count, _, Ssum, QSsum, flat = _shells(f, _spacing(spacing))
    occ = count > 0
    occ[0] = False
    num = (QSsum[:, occ] / count[occ]).sum(axis=1)
    den = (Ssum[:, occ] / count[occ]).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        L = np.where(flat | (den <= 0), np.nan, 2 * np.pi * den / np.where(num > 0, num, 1.0))
    return float(L[0]) if f.ndim == 2 else L
