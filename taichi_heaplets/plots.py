"""Figures of runs and sweeps (matplotlib, imported only when a figure is drawn).

    panel_figure(path, fields, style, lattice, title)    panel.png: stills side by side, one colour range
    metrics_figure(table, path)                          metrics.png: V(k), l(k) (log-log), iterations per tap
    sweep_figure(sweep_dir, path)                        sweep.png: mean V(k) with bands per point, z vs a parameter
    plot_folder(directory, output)                       the figure of a run folder or a sweep folder

Every figure is drawn on its own ``matplotlib.figure.Figure`` (no pyplot, so no display
and no global state) and written atomically. The fits are those of ``analysis``
(``fit_power_law`` for one curve, ``fit_ensemble`` over the runs or replicas of one
model); the z of a sweep are those of its ``summary.csv``.
"""
from __future__ import annotations

import importlib
import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from . import render
from .recorders.files import atomic_path, not_a_folder

FIGURE_SUFFIXES = (".png", ".pdf", ".svg")
RUN_FIGURE = "metrics.png"
SWEEP_FIGURE = "sweep.png"
DPI = 120


def _figure(width: float, height: float, layout: str | None = None):
    from .signals import held
    with held():                # a Ctrl-C in matplotlib's C extensions crashed the interpreter at exit
        importlib.import_module("matplotlib.backends.backend_agg")     # savefig's, with its C extension
        from matplotlib.figure import Figure
    return Figure(figsize=(width, height), dpi=DPI, layout=layout)


def _save(fig, path) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=DPI, format=path.suffix.lstrip(".").lower() or "png")
    return path


# ---------------------------------------------------------------- panel.png
PANEL_COLUMNS = 6       # the most stills in one row of panel.png


def shared_range(fields: list[np.ndarray], style: render.FrameStyle) -> tuple[float, float]:
    """The colour range of a panel: the style's fixed range, else the lowest to the highest
    n over all its fields (widened by half a grain either way when they are all flat)."""
    if not isinstance(style.range, str):
        return style.range
    lo = float(min(f.min() for f in fields))
    hi = float(max(f.max() for f in fields))
    return (lo, hi) if hi > lo else (lo - 0.5, hi + 0.5)


def panel_figure(path, fields: list[tuple[int, np.ndarray]], style: render.FrameStyle,
                 lattice: tuple[int, int], title: str | None = None) -> Path:
    """Write ``draw_panel`` to ``path``."""
    return _save(draw_panel(fields, style, lattice, title), path)


def panel_images(fields: list[tuple[int, np.ndarray]], style: render.FrameStyle, lattice: tuple[int, int]
                 ) -> tuple[list[np.ndarray], tuple[float, float]]:
    """The RGB images of a panel (as the stills, without tap counter and colour bar, on the
    shared range) and that range."""
    lo, hi = shared_range([f for _, f in fields], style)
    plain = replace(style, tap_counter=False, colorbar=False)
    return [render.to_rgb(render.compose(np.asarray(f, dtype=np.float64), None, plain, lattice, (lo, hi)),
                          style.lut) for _, f in fields], (lo, hi)


def draw_panel(fields: list[tuple[int, np.ndarray]], style: render.FrameStyle, lattice: tuple[int, int],
               title: str | None = None):
    """Stills (k, field at the stills' resolution) side by side, in as few rows as
    ``PANEL_COLUMNS`` stills a row allow, each row as full as the first, which is no wider
    than they need (7 stills: rows of 4 and 3; 13: 5, 5 and 3), each titled k = ..., in
    the style's colormap and shading on one shared colour range, with one colour bar
    labelled n (grains per site) and ``title`` above them. Returns the Figure."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    images, (lo, hi) = panel_images(fields, style, lattice)
    n = len(images)
    rows = -(-n // PANEL_COLUMNS)
    cols = -(-n // rows)
    h, w = images[0].shape[:2]
    side = min(3.2, max(1.6, max(h, w) / DPI))
    fig = _figure(side * cols * w / max(h, w) + 1.2,
                  (side * h / max(h, w) + 0.3) * rows + (0.5 if title else 0.2), layout="constrained")
    axes = list(fig.subplots(rows, cols, squeeze=False).ravel())
    for ax in axes[n:]:
        ax.set_axis_off()
    axes = axes[:n]
    for ax, (k, _), img in zip(axes, fields, images):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(f"k = {k}", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    bar = fig.colorbar(ScalarMappable(Normalize(lo, hi), style.colormap), ax=list(axes), shrink=0.9, aspect=15,
                       pad=0.01)
    bar.set_label(render.COLORBAR_LABEL)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


# ---------------------------------------------------------------- metrics.png
def _read_toml(path: Path) -> dict[str, Any]:
    try:
        import tomllib
    except ImportError:                 # Python 3.10
        try:
            import tomli as tomllib
        except ImportError:
            return {}
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _one_model(scene_file: Path) -> bool:
    """True when every replica of the run has the same model (its [model] has no lists)."""
    model = _read_toml(scene_file).get("model", {})
    return bool(model) and not any(isinstance(v, list) for v in model.values())


def _replica_names(scene_file: Path | None, replicas: list[int]) -> dict[int, str]:
    """"replica r", with its A when the replicas have their own (a list of A in [model])."""
    A = _read_toml(scene_file).get("model", {}).get("tapping_intensity") if scene_file is not None else None
    if isinstance(A, list) and len(A) == len(replicas):
        return {r: f"replica {r} (A = {a:g})" for r, a in zip(replicas, A)}
    return {r: f"replica {r}" for r in replicas}


def _fit(V: np.ndarray, k: np.ndarray, ensemble: bool):
    from . import analysis
    try:
        return analysis.fit_ensemble(V, k) if ensemble else analysis.fit_power_law(V[0], k)
    except ValueError:
        return None


FEW_BINS = 6        # a fit window of fewer log-bins is labelled rough (the rule's least is min_bins = 4)


def _fit_label(fit) -> str:
    """The fit's z and its window: the 20-80 % rise of ln V (taichi_heaplets.analysis)."""
    bins = f"{fit.n_bins} bins" + (": few, z is rough" if fit.n_bins < FEW_BINS else "")
    window = f"k = {fit.k_range[0]:g}..{fit.k_range[1]:g}, {bins}, the 20-80 % rise of ln V"
    if fit.z_err is not None and math.isfinite(fit.z_err):
        what = "\n(± one run's regression error: a lower bound)" if fit.method == "regression" else ""
        return f"fit: z = {fit.z:.3f} ± {fit.z_err:.2g}{what}\n({window})"
    return f"fit: z = {fit.z:.3f}\n({window})"


def _draw_fit(ax, fit) -> None:
    """The fit's line, or where there is none, why (the fit's note: no pattern's rise)."""
    if fit is None:
        return
    if not fit.ok:
        ax.text(0.03, 0.97, f"no fit of z: {fit.note}", transform=ax.transAxes, va="top", fontsize=8, wrap=True,
                bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "0.7"})
        return
    kk = np.geomspace(fit.k_range[0], fit.k_range[1], 50)
    ax.plot(kk, fit.amplitude * kk ** fit.z, "k--", lw=1.5, label=_fit_label(fit))


#: curves of at most this many taps are drawn with a marker at each
FEW_POINTS = 3


def metrics_figure(table, path, *, title: str | None = None, one_model: bool | None = None) -> Path:
    """Write ``draw_metrics`` to ``path``."""
    return _save(draw_metrics(table, title=title, one_model=one_model), path)


def draw_metrics(table, *, title: str | None = None, one_model: bool | None = None):
    """V(k) and l(k) on log-log axes and the iterations per tap, from a metrics table
    (``metrics.csv``); returns the Figure. Replicas are drawn one line each; V is fitted with k^z (one curve;
    for a batch of one model the ensemble, with its jackknife error bar, and its mean).
    ``one_model`` says whether the replicas share a model (None: read from the
    ``scene.toml`` next to the table, or one folder up)."""
    from .recorders.metrics import read_metrics
    table = Path(table)
    m = read_metrics(table)
    if "k" not in m or m["k"].size == 0:
        raise ValueError(f"{table}: no rows to draw")
    missing = [c for c in ("V", "l", "iterations") if c not in m]
    if missing:
        raise ValueError(f"{table}: no column {missing[0]!r}; a metrics table has k, V, l, iterations, ...")
    rep = m.get("replica", np.zeros_like(m["k"]))
    replicas = sorted(set(rep.tolist()))
    curves = []
    for r in replicas:
        sel = rep == r
        order = np.argsort(m["k"][sel], kind="stable")
        curves.append({c: m[c][sel][order] for c in ("k", "V", "l", "iterations")})
    scene = next((p for p in (table.parent / "scene.toml", table.parent.parent / "scene.toml") if p.is_file()), None)
    if one_model is None:
        one_model = len(replicas) == 1 or (scene is not None and _one_model(scene))
    names = _replica_names(scene, replicas)
    fig = _figure(13.5, 4.2)
    ax_v, ax_l, ax_i = fig.subplots(1, 3)
    many = len(curves) > 1
    for i, c in enumerate(curves):
        pos = c["k"] > 0
        label = names[replicas[i]] if many and len(curves) <= 8 else None
        kw = {"lw": 1.0, "alpha": 0.45} if many else {"lw": 1.6}
        if pos.sum() <= FEW_POINTS:         # a line of one point is not drawn: mark the points
            kw["marker"] = "o"
        ax_v.plot(c["k"][pos], c["V"][pos], label=label if not one_model else None, **kw)
        ax_l.plot(c["k"][pos], c["l"][pos], label=label, **kw)
        ax_i.plot(c["k"][pos], c["iterations"][pos], label=label, **kw)
    T = min(len(c["k"]) for c in curves)
    k = curves[0]["k"][:T]
    same_k = all(np.array_equal(c["k"][:T], k) for c in curves)
    pos = k > 0
    if same_k and pos.sum() >= 2:
        V = np.stack([c["V"][:T] for c in curves])[:, pos]
        if one_model:
            if many:
                ax_v.plot(k[pos], V.mean(axis=0), "C3", lw=2.0, label=f"mean of {len(curves)} replicas")
                ax_l.plot(k[pos], np.stack([c["l"][:T] for c in curves])[:, pos].mean(axis=0), "C3", lw=2.0,
                          label="mean")
            _draw_fit(ax_v, _fit(V, k[pos], ensemble=many))
        elif len(curves) <= 4:
            for r, row in enumerate(V):
                fit = _fit(row[None], k[pos], ensemble=False)
                if fit is not None and fit.ok:
                    kk = np.geomspace(*fit.k_range, 50)
                    ax_v.plot(kk, fit.amplitude * kk ** fit.z, "--", color=f"C{r}", lw=1.2,
                              label=f"{names[replicas[r]]}: z = {fit.z:.3f} ± {fit.z_err:.2g}")
    for ax, name, key in ((ax_v, "V = l³", "V"), (ax_l, "l = Σn² / Σn", "l")):
        ax.set_xscale("log")
        tapped = any((c["k"] > 0).any() for c in curves)
        positive = any((c[key][c["k"] > 0] > 0).any() for c in curves)
        ax.set_yscale("log" if positive else "linear")      # an empty layer's V = l = 0
        ax.set_xlabel("taps k")
        ax.set_ylabel(name if positive else f"{name} (no tap yet)" if not tapped
                      else f"{name} (no positive value: linear)")
        ax.grid(True, which="both", alpha=0.25)
    ax_v.set_title("heaplet volume V(k)")
    ax_l.set_title("length l(k)")
    ax_i.set_xscale("log")
    ax_i.set_xlabel("taps k")
    ax_i.set_ylabel("iterations")
    ax_i.set_title("relaxation iterations per tap")
    ax_i.grid(True, which="both", alpha=0.25)
    for ax in (ax_v, ax_l, ax_i):
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(title or f"{table.parent.name}: {table.name}", fontsize=11)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------- sweep.png
def _value(v: Any) -> Any:
    return v.item() if isinstance(v, np.generic) else v


def _fmt(v: Any) -> str:
    v = _value(v)
    return f"{v:g}" if isinstance(v, float) else str(v)


def sweep_figure(directory, path=None) -> Path:
    """Write ``draw_sweep`` to ``path`` (default DIR/sweep.png)."""
    return _save(draw_sweep(directory), path or Path(directory) / SWEEP_FIGURE)


def draw_sweep(directory):
    """The figure of a sweep folder: the mean V(k) of each parameter point with a band of
    ± one standard deviation over its runs (log-log, from ``mean_curves.csv``), and the
    exponent z ± its error bar against the varied parameter (from ``summary.csv``; one
    series per value of a second varied parameter). Returns the Figure."""
    from .sweep import CURVES, MANIFEST, RUNS, SUMMARY, read_table
    directory = Path(directory)
    for name in (CURVES, SUMMARY):
        if not (directory / name).is_file():
            done = len(list((directory / RUNS).glob("*.json")))
            if done:
                raise ValueError(f"{directory}: no {name}: the sweep was not finished ({done} run results so far); "
                                 "run it again to finish it and write its tables "
                                 f"(heaplets sweep SWEEP -o {directory})")
            raise ValueError(f"{directory}: no {name}; run the sweep first (heaplets sweep SWEEP -o {directory})")
    try:
        manifest = json.loads((directory / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ValueError(f"{directory / MANIFEST}: not readable as a sweep manifest ({e})") from None
    curves, summary = read_table(directory / CURVES), read_table(directory / SUMMARY)
    if "point" not in summary or len(summary["point"]) == 0:
        raise ValueError(f"{directory / SUMMARY}: no parameter points to draw")
    columns = [c for c in manifest.get("columns", []) if c in summary]
    varied = [c for c in columns if len({_value(v) for v in summary[c]}) > 1]
    points = [int(p) for p in summary["point"]]

    def label(i: int) -> str:
        shown = varied or columns[:1]
        return ", ".join(f"{c} = {_fmt(summary[c][i])}" for c in shown) if shown else f"point {points[i]}"

    fig = _figure(12.5, 4.6)
    ax_v, ax_z = fig.subplots(1, 2)
    cp = np.asarray(curves.get("point", []), dtype=np.int64)
    for i, p in enumerate(points):
        sel = cp == p
        if not sel.any():
            continue
        k = np.asarray(curves["k"][sel], dtype=np.float64)
        Vm = np.asarray(curves["V_mean"][sel], dtype=np.float64)
        Vs = np.asarray(curves["V_std"][sel], dtype=np.float64)
        pos = (k > 0) & (Vm > 0)
        color = f"C{i % 10}"
        runs = int(np.asarray(curves["runs"][sel])[0]) if "runs" in curves else 0
        ax_v.plot(k[pos], Vm[pos], color=color, lw=1.5, label=f"{label(i)} ({runs} run{'s' if runs != 1 else ''})")
        low = np.maximum(Vm - Vs, Vm * 1e-3)
        ax_v.fill_between(k[pos], low[pos], (Vm + Vs)[pos], color=color, alpha=0.2, lw=0)
    ax_v.set_xscale("log")
    ax_v.set_yscale("log")
    ax_v.set_xlabel("taps k")
    ax_v.set_ylabel("mean V = l³")
    ax_v.set_title("mean V(k) per point (band: ± 1 sd over runs)")
    ax_v.grid(True, which="both", alpha=0.25)
    if len(points) <= 12:
        ax_v.legend(fontsize=8)

    z = np.array([np.nan if v is None or v == "" else float(v) for v in summary.get("z", [np.nan] * len(points))],
                 dtype=np.float64)
    ze = np.array([np.nan if v is None or v == "" else float(v) for v in summary.get("z_err", [np.nan] * len(points))],
                  dtype=np.float64)
    x_name = varied[0] if varied else None
    xs = [_value(v) for v in summary[x_name]] if x_name else points
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in xs)
    if not numeric:                       # e.g. precision: one tick per value
        names = list(dict.fromkeys(map(str, xs)))
        ax_z.set_xticks(range(len(names)), names)
        xs = [names.index(str(v)) for v in xs]
    xs = np.asarray(xs, dtype=np.float64)
    groups: dict[str, list[int]] = {}
    for i in range(len(points)):
        key = ", ".join(f"{c} = {_fmt(summary[c][i])}" for c in varied[1:])
        groups.setdefault(key, []).append(i)
    for g, (key, idx) in enumerate(groups.items()):
        idx = [i for i in idx if math.isfinite(z[i])]
        if not idx:
            continue
        order = sorted(idx, key=lambda i: xs[i])
        err = np.where(np.isfinite(ze[order]), ze[order], 0.0)
        ax_z.errorbar(xs[order], z[order], yerr=err, fmt="o-", color=f"C{g % 10}", capsize=3, ms=4,
                      label=key or None)
    unfit = np.flatnonzero(~np.isfinite(z))
    unfitted = int(unfit.size)
    if unfitted:        # on the axis too, so that it spans every point, each with why it has no z
        statuses = [str(v) for v in summary.get("fit_status", [""] * len(points))]
        ax_z.scatter(xs[unfit], np.full(unfitted, 0.04), transform=ax_z.get_xaxis_transform(), marker="x",
                     color="0.45", s=30, label="not fitted", clip_on=False)
        lo, hi = float(np.nanmin(xs)), float(np.nanmax(xs))
        pad = 0.06 * (hi - lo) if hi > lo else 0.5
        ax_z.set_xlim(lo - pad, hi + pad)       # the blended transform leaves the limits to the fitted points
        for i in unfit:
            if statuses[i] in ("", "None", "nan"):
                continue
            ax_z.annotate(statuses[i].replace("_", " "), (xs[i], 0.04), xycoords=ax_z.get_xaxis_transform(),
                          xytext=(0, 6), textcoords="offset points", rotation=90, fontsize=7, color="0.35",
                          ha="center", va="bottom")
    ax_z.set_xlabel(x_name or "point")
    ax_z.set_ylabel("z  (V ~ k^z)")
    methods = {str(m) for m in summary.get("fit_method", [])} - {"None", "", "nan"}
    over = "error over runs" if methods - {"regression"} or not methods else "its fit's error (one run a point)"
    ax_z.set_title(f"exponent z ± {over}" + (f" ({unfitted} point{'s' if unfitted != 1 else ''} not fitted)"
                                             if unfitted else ""))
    ax_z.grid(True, alpha=0.25)
    if (len(groups) > 1 or unfitted) and ax_z.get_legend_handles_labels()[0]:
        ax_z.legend(fontsize=8)
    fig.suptitle(f"sweep {manifest.get('name', directory.name)}", fontsize=11)
    fig.tight_layout()
    return fig


# ---------------------------------------------------------------- a folder
def _records_a_table(scene_file: Path) -> bool:
    """Whether the scene of a run folder records a metrics table (metrics.csv, or the one
    metrics.png keeps for a movie or stills)."""
    record = _read_toml(scene_file).get("record", {}) if scene_file.is_file() else {}
    return any(kind in record for kind in ("metrics", "movie", "stills"))


def _status(directory: Path) -> str:
    """What a run folder's run.json says of it, in words."""
    from .runner import status_or_none
    status = status_or_none(directory)
    if status is None:
        return "its run.json cannot be read"
    return f"run.json says {status.get('status')} at k = {status.get('k', 0)}"


def check_figure_path(path) -> None:
    render.check_suffix(path, "figure", FIGURE_SUFFIXES)


def run_table(directory) -> Path | None:
    """The metrics table of a run folder: metrics.csv, or the one kept for its figure."""
    directory = Path(directory)
    for p in (directory / "metrics.csv", directory / "frames" / "metrics.csv"):
        if p.is_file():
            return p
    return None


def plot_folder(directory, output=None) -> Path:
    """Draw the figure of a run folder (metrics.png, from its metrics table) or of a sweep
    folder (sweep.png); ``output`` (.png, .pdf, .svg) puts it elsewhere. Returns its path."""
    directory = Path(directory)
    if output is not None:
        check_figure_path(output)
    wrong = not_a_folder(directory, "a run folder (heaplets run) or a sweep folder (heaplets sweep)")
    if wrong:
        raise ValueError(wrong)
    if (directory / "sweep.json").is_file():
        return sweep_figure(directory, output)
    table = run_table(directory)
    if table is None:
        if (directory / "run.json").is_file():
            if _records_a_table(directory / "scene.toml"):
                raise ValueError(f"{directory}: the run has written no metrics table yet ({_status(directory)}); "
                                 "`heaplets resume` goes on with it")
            raise ValueError(f"{directory}: the run has no metrics table (metrics.csv): its scene records no "
                             "metrics ([record.metrics]) and no movie or stills")
        raise ValueError(f"{directory} is neither a run folder (run.json, metrics.csv) nor a sweep folder "
                         "(sweep.json)")
    return metrics_figure(table, output or directory / RUN_FIGURE, title=_run_title(directory, table))


def _run_title(directory: Path, table: Path) -> str | None:
    """The title of a run folder's figure: its scene, the last tap of its table (run.json's
    k can trail it after a kill) and what run.json says, "stopped without ending" where it
    says running and its process has gone; None without a readable run.json."""
    from .recorders.metrics import read_metrics
    from .runner import _killed, status_or_none
    status = status_or_none(directory)
    if status is None:
        return None
    said = status.get("status", "?")
    if said == "running" and _killed(status):
        said = "stopped without ending"
    k = read_metrics(table).get("k")
    last = int(np.max(k)) if k is not None and k.size else status.get("k", "?")
    return f"{status.get('scene', directory.name)}: k = {last} ({said})"
