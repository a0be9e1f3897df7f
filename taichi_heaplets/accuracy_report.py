"""The outcome of an accuracy study (``accuracy.run_accuracy``): one row per solver
setting and case, the Pareto fronts of error against cost, and the report as a table,
a CSV file and a figure. matplotlib is imported only for the figure.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from .params import SCHEMES

if TYPE_CHECKING:
    from .accuracy import Problem, Setting

#: the cases of a study, those of the joint front (the taps case's pointwise errors are
#: chaotic: see ``accuracy``), what the fronts weigh errors against, the error measures
#: and the precisions (in the order they run)
CASES = ("relax", "heap", "tap", "taps")
JOINT_CASES = ("relax", "heap", "tap")
COSTS = ("wall", "cpu", "iterations")
METRICS = ("L1", "Linf", "V_rel")
PRECISIONS = ("f64", "f32")


@dataclass
class Row:
    """One setting on one case."""

    case: str
    setting: Setting
    seconds: float            # wall time of the case (best of the repeats)
    compile_seconds: float    # the first, untimed run: a relaxation and a tap on the lattice, compiling its kernels
    iterations: int           # relaxation iterations (summed over the taps)
    L1: float                 # mean |n - n_ref| per site (grains)
    Linf: float               # max |n - n_ref| (grains)
    V_rel: float              # |V - V_ref| / V_ref
    mass_drift: float         # |mass - mass at the start| / mass at the start
    converged: bool           # no relaxation stopped at max_iterations
    V: float = math.nan
    cpu_seconds: float = math.nan   # CPU time of this process over the case (all its threads; best of the repeats)
    front: dict[str, bool] = field(default_factory=dict)   # metric -> on the Pareto front

    def cost(self, kind: str) -> float:
        """What the fronts weigh errors against: "wall" seconds, "cpu" seconds or "iterations"."""
        return {"wall": self.seconds, "cpu": self.cpu_seconds, "iterations": float(self.iterations)}[kind]


def pareto_front(seconds: Sequence[float], errors: Sequence[float], time_resolution: float = 0.0,
                 error_resolution: float = 0.0) -> np.ndarray:
    """Mask of the points no other point dominates. q dominates p when q is no slower and
    no less accurate than p, and better in one of the two; differences within the
    resolutions (relative: q is "no slower" when t_q <= t_p (1 + time_resolution), and
    "faster" when t_q (1 + time_resolution) < t_p; the same for errors) do not count.
    With zero resolutions this is the strict Pareto front. NaN points are never on the
    front and never dominate."""
    t = np.asarray(seconds, dtype=np.float64)
    e = np.asarray(errors, dtype=np.float64)
    rt, re = 1.0 + float(time_resolution), 1.0 + float(error_resolution)
    ok = np.isfinite(t) & np.isfinite(e)
    on = ok.copy()
    for i in np.flatnonzero(ok):
        dom = ok & (t <= t[i] * rt) & (e <= e[i] * re) & ((t * rt < t[i]) | (e * re < e[i]))
        if dom.any():
            on[i] = False
    return on


@dataclass
class Report:
    """The outcome of ``run_accuracy``: one Row per setting and case."""

    problem: Problem
    rows: list[Row]
    reference: Setting
    reference_V: dict[str, float]
    arch: str
    repeats: int
    time_resolution: float = 0.1      # see pareto_front: timing noise on a shared machine
    error_resolution: float = 0.01
    cost: str = "wall"                # what the fronts weigh errors against (Row.cost)

    @property
    def _cost_name(self) -> str:
        return {"wall": "wall time (s)", "cpu": "CPU time (s)", "iterations": "iterations"}[self.cost]

    def rows_of(self, case: str, *, with_reference: bool = False) -> list[Row]:
        return [r for r in self.rows if r.case == case and (with_reference or r.setting.role != "reference")]

    def refront(self, cost: str | None = None, time_resolution: float | None = None,
                error_resolution: float | None = None) -> "Report":
        """Weigh the fronts again with another cost or resolution (in place; returns self)."""
        from .params import check_choice
        if cost is not None:
            self.cost = check_choice("cost", cost, COSTS)
        if time_resolution is not None:
            self.time_resolution = float(time_resolution)
        if error_resolution is not None:
            self.error_resolution = float(error_resolution)
        self.mark_fronts()
        return self

    def mark_fronts(self) -> None:
        """Set ``row.front[metric]`` for every case and error measure (the reference itself,
        with zero error, is left out)."""
        for case in CASES:
            rows = self.rows_of(case)
            for m in METRICS:
                on = pareto_front([r.cost(self.cost) for r in rows], [getattr(r, m) for r in rows],
                                  self.time_resolution, self.error_resolution)
                for r, f in zip(rows, on):
                    r.front[m] = bool(f)
            for r in self.rows_of(case, with_reference=True):
                if r.setting.role == "reference":
                    r.front = {m: False for m in METRICS}

    def settings(self) -> list[Setting]:
        out: list[Setting] = []
        for r in self.rows:
            if r.setting not in out:
                out.append(r.setting)
        return out

    def joint_front(self) -> dict[Setting, bool]:
        """Setting -> on the joint front (every error measure of JOINT_CASES against their
        total time; see ``accuracy``'s docstring). The reference is left out."""
        settings = [s for s in self.settings() if s.role != "reference"]
        by = {(r.setting, r.case): r for r in self.rows}
        t, e = [], []
        for s in settings:
            rows = [by.get((s, c)) for c in JOINT_CASES]
            if any(r is None for r in rows):
                t.append(math.nan)
                e.append([math.nan] * (len(JOINT_CASES) * len(METRICS)))
                continue
            t.append(sum(r.cost(self.cost) for r in rows))
            e.append([getattr(r, m) for r in rows for m in METRICS])
        t, e = np.asarray(t), np.asarray(e)
        rt, re = 1 + self.time_resolution, 1 + self.error_resolution
        ok = np.isfinite(t) & np.isfinite(e).all(axis=1)
        out = {}
        for i, s in enumerate(settings):
            if not ok[i]:
                out[s] = False
                continue
            no_worse = ok & (t <= t[i] * rt) & (e <= e[i] * re).all(axis=1)
            better = (t * rt < t[i]) | (e * re < e[i]).any(axis=1)
            out[s] = not (no_worse & better).any()
        return out

    def defaults(self, precision: str | None = None) -> list[Row]:
        return [r for r in self.rows if r.setting.role == "default"
                and (precision is None or r.setting.precision == precision)]

    def reference_error(self, case: str) -> Row | None:
        """The "reference check" row: an estimate of the reference's own error."""
        for r in self.rows_of(case):
            if r.setting.role == "reference check":
                return r
        return None

    def defaults_on_front(self) -> dict[tuple[str, str, str], bool]:
        """(precision, case, metric) -> whether SolverParams() is on that front."""
        return {(r.setting.precision, r.case, m): r.front.get(m, False) for r in self.defaults() for m in METRICS}

    # ------------------------------------------------------------ output
    COLUMNS = ("case", "precision", "scheme", "dt_safety", "slope_tolerance", "check_interval", "role", "seconds",
               "cpu_seconds", "compile_seconds", "iterations", "L1", "Linf", "V_rel", "mass_drift", "converged", "V",
               "front_L1", "front_Linf", "front_V_rel", "front_joint")

    def records(self) -> list[dict[str, Any]]:
        out = []
        joint = self.joint_front()
        for r in self.rows:
            s = r.setting.solver
            out.append({"case": r.case, "precision": r.setting.precision, "scheme": s.scheme, "dt_safety": s.dt_safety,
                        "slope_tolerance": s.slope_tolerance, "check_interval": s.check_interval,
                        "role": r.setting.role, "seconds": r.seconds, "cpu_seconds": r.cpu_seconds,
                        "compile_seconds": r.compile_seconds,
                        "iterations": r.iterations, "L1": r.L1, "Linf": r.Linf, "V_rel": r.V_rel,
                        "mass_drift": r.mass_drift, "converged": r.converged, "V": r.V,
                        **{f"front_{m}": r.front.get(m, False) for m in METRICS},
                        "front_joint": joint.get(r.setting, False)})
        return out

    def to_csv(self) -> str:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=self.COLUMNS, lineterminator="\n")
        w.writeheader()
        for rec in self.records():
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in rec.items()})
        return buf.getvalue()

    def write_csv(self, path) -> Path:
        from .recorders.files import write_text
        path = Path(path)
        write_text(path, self.to_csv())
        return path

    def table(self) -> str:
        """The table as text: one block per case, fastest first; * marks a point on the
        front (L1, Linf, V_rel in that order), D the defaults, R the reference."""
        p = self.problem
        lines = [f"accuracy of the relaxation: {p.name}, {p.shape[0]} x {p.shape[1]}, "
                 f"A = {p.model.tapping_intensity:g}, seed {p.seed}, arch {self.arch}, best of {self.repeats}",
                 f"cases: relax (the initial state), heap (a column of {p.heap_height:.4g} relaxing into a cone), "
                 f"tap (tap k = {p.start_tap + 1}), taps "
                 f"(k = {p.start_tap + 1}..{p.start_tap + p.taps}), from "
                 + (f"the state after {p.start_tap} taps (f64, SolverParams())" if p.start_tap
                    else "the reference's relaxed initial state"),
                 f"reference: {self.reference.label}"]
        head = (f"{'':2} {'prec':4} {'scheme':8} {'c':>5} {'tol':>7} {'K':>3} {'seconds':>9} {'cpu s':>9} {'iters':>7} "
                f"{'L1':>9} {'Linf':>9} {'V_rel':>9} {'drift':>9} front")
        for case in CASES:
            rows = sorted(self.rows_of(case, with_reference=True), key=lambda r: r.cost(self.cost))
            lines += ["", f"case {case}" + (f" (V_ref = {self.reference_V[case]:.6g})" if case in self.reference_V
                                            else ""), head]
            for r in rows:
                s = r.setting.solver
                tag = {"default": "D", "reference": "R", "reference check": "r", "scene": "S"}.get(r.setting.role, "")
                front = "".join("*" if r.front.get(m) else "." for m in METRICS)
                conv = "" if r.converged else "  (hit max_iterations)"
                lines.append(f"{tag:2} {r.setting.precision:4} {s.scheme:8} {s.dt_safety:5g} {s.slope_tolerance:7.0e} "
                             f"{s.check_interval:3d} {r.seconds:9.4f} {r.cpu_seconds:9.4f} {r.iterations:7d} "
                             f"{r.L1:9.2e} {r.Linf:9.2e} "
                             f"{r.V_rel:9.2e} {r.mass_drift:9.2e} {front}{conv}")
        lines += ["", "D: SolverParams() defaults, R: the reference, r: reference check (twice its dt, ten "
                      "times its tolerance: about the reference's own error); front: * on the Pareto front of "
                      f"({self._cost_name}, L1), ({self._cost_name}, Linf), ({self._cost_name}, V_rel), "
                      f"differences under {100 * self.time_resolution:g} % in cost and "
                      f"{100 * self.error_resolution:g} % in error not counting"]
        on = self.defaults_on_front()
        for prec in PRECISIONS:
            for case in CASES:
                keys = [(prec, case, m) for m in METRICS if (prec, case, m) in on]
                if keys:
                    off = [m for (_, _, m) in keys if not on[(prec, case, m)]]
                    lines.append(f"defaults ({prec}) on the front of case {case}: "
                                 + ("all measures" if not off else
                                    "none" if len(off) == len(keys) else f"not for {', '.join(off)}"))
        joint = self.joint_front()
        lines += ["", f"joint front (all measures of {', '.join(JOINT_CASES)} against their total "
                      f"{self._cost_name}):"]
        for st, on_front in joint.items():
            if on_front:
                lines.append(f"  {st.label}" + (f"  ({st.role})" if st.role else ""))
        for st in joint:
            if st.role == "default":
                lines.append(f"defaults ({st.precision}) on the joint front: {'yes' if joint[st] else 'no'}")
        return "\n".join(lines)

    def plot(self, path, dpi: int = 110) -> Path:
        """Log-log error against the cost (wall time, CPU time or iterations), one panel per
        case and error measure; the
        front is the line, the defaults are stars, the reference check a cross."""
        from .signals import held
        with held():            # a Ctrl-C in matplotlib's C extensions crashed the interpreter at exit
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure
            from matplotlib.ticker import FuncFormatter, MaxNLocator, NullFormatter
        fig = Figure(figsize=(4.2 * len(METRICS), 3.6 * len(CASES)), layout="constrained")
        FigureCanvasAgg(fig)
        axes = fig.subplots(len(CASES), len(METRICS), squeeze=False)
        colours = {"f64": "tab:blue", "f32": "tab:orange"}
        markers = dict(zip(SCHEMES, "o^sD"))
        for i, case in enumerate(CASES):
            rows = self.rows_of(case)
            for j, m in enumerate(METRICS):
                ax = axes[i][j]
                floor = _floor([getattr(r, m) for r in rows])
                for prec, scheme in product(PRECISIONS, SCHEMES):
                    pts = [r for r in rows if r.setting.precision == prec and r.setting.solver.scheme == scheme]
                    if pts:
                        ax.scatter([r.cost(self.cost) for r in pts], [max(getattr(r, m), floor) for r in pts], s=18,
                                   color=colours[prec], marker=markers[scheme], alpha=0.75, label=f"{prec} {scheme}")
                check = self.reference_error(case)
                if check is not None and getattr(check, m) > 0:
                    ax.axhline(getattr(check, m), color="grey", ls=":", lw=1,
                               label="reference's own error (estimate)")
                front = sorted((r for r in rows if r.front.get(m)), key=lambda r: r.cost(self.cost))
                if front:
                    ax.plot([r.cost(self.cost) for r in front], [max(getattr(r, m), floor) for r in front], "-",
                            color="k", lw=1, label="Pareto front", zorder=1)
                for r in rows:
                    if r.setting.role == "default":
                        ax.scatter([r.cost(self.cost)], [max(getattr(r, m), floor)], marker="*", s=160,
                                   facecolor=colours[r.setting.precision], edgecolor="k", zorder=3,
                                   label=f"defaults {r.setting.precision}")
                    elif r.setting.role == "reference check":
                        ax.scatter([r.cost(self.cost)], [max(getattr(r, m), floor)], marker="x", s=50, color="k",
                                   zorder=3, label="reference check")
                ax.set_xscale("log")
                ax.set_yscale("log")
                ax.xaxis.set_minor_formatter(NullFormatter())     # no crowded minor labels
                lo, hi = ax.get_xlim()
                if not hi > 10 * lo > 0:    # less than a decade: three plain labels, where a decade's would be none
                    ax.xaxis.set_major_locator(MaxNLocator(3, steps=[1, 2, 5, 10]))
                    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:.3g}"))
                ax.set_xlabel(self._cost_name)
                ax.set_ylabel({"L1": "L1 (grains per site)", "Linf": "Linf (grains)",
                               "V_rel": "|V - V_ref| / V_ref"}[m])
                ax.set_title(f"{case}: {m}", fontsize=10)
                ax.grid(True, which="both", alpha=0.25)
                if i == 0 and j == 0:
                    ax.legend(fontsize=7, loc="best")
        p = self.problem
        fig.suptitle(f"error against {self._cost_name.removesuffix(' (s)')}: {p.name}, {p.shape[0]}x{p.shape[1]}, taps "
                     f"{p.start_tap + 1}..{p.start_tap + p.taps}, "
                     f"reference {self.reference.label}", fontsize=10)
        path = Path(path)
        from .recorders.files import atomic_path
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
        return path


def _floor(values: Sequence[float]) -> float:
    """Zeros are drawn at a tenth of the smallest positive value (log axes)."""
    pos = [v for v in values if v > 0 and math.isfinite(v)]
    return min(pos) / 10 if pos else 1e-16
