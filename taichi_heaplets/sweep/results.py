"""A sweep folder's results: the names of its files, the stored result of a run, and
the tables made from them (results.csv, mean_curves.csv, summary.csv) with the summary
as printed. NumPy only: reading a finished folder needs neither Taichi nor Dask.
"""
from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable

import numpy as np

from ..schema import MEASURES, REALISATION
from .spec import Run, Sweep, format_value

if TYPE_CHECKING:
    from .execute import Failure, SweepResult

#: the measures of a run's rows in results.csv, in their column order: V, l, mass, iterations and
#: seconds first, then the other measures of the record (``schema.MEASURES``; k is a column before them)
_FIRST = ("V", "l", "mass", "iterations", "seconds")
MEASURE_COLUMNS = (*_FIRST, *(m for m in MEASURES if m not in _FIRST and m != "k"))
MANIFEST, RUNS, FAILED = "sweep.json", "runs", "failed"
RESULTS, CURVES, SUMMARY = "results.csv", "mean_curves.csv", "summary.csv"


def read_result(directory, run: Run, any_realisation: bool = False) -> dict[str, Any] | None:
    """The stored result of a run, or None (missing, unreadable, of another scene or, unless
    ``any_realisation``, of another realisation: ``schema.REALISATION``)."""
    path = Path(directory) / RUNS / f"{run.id}.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if (data.get("status") != "ok" or data.get("scene") != run.scene or "history" not in data
            or (data.get("realisation") != REALISATION and not any_realisation)):
        return None
    return data


def build_table(sweep: Sweep, directory) -> dict[str, list[Any]]:
    """The tidy table of the runs that have a result: one row per run and tap, in the
    sweep's order; columns: point, the parameters, seed, k, the measures, run (id)."""
    cols = ["point", *sweep.columns, "seed", "k", *MEASURE_COLUMNS, "run"]
    table: dict[str, list[Any]] = {c: [] for c in cols}
    for run in sweep.runs:
        data = read_result(directory, run) if run.scene is not None else None
        if data is None:
            continue
        h = data["history"]
        T = len(h["k"])
        for c in ("point", *sweep.columns):
            v = run.point if c == "point" else run.params[c]
            table[c].extend([v] * T)
        table["seed"].extend([run.seed] * T)
        for c in ("k", *MEASURE_COLUMNS):
            table[c].extend(h[c])
        table["run"].extend([run.id] * T)
    return table


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (list, tuple)):
        return json.dumps(v)
    if isinstance(v, (np.floating, np.integer)):
        v = v.item()
    if isinstance(v, bool):
        return "true" if v else "false"
    return repr(v) if isinstance(v, float) else str(v)


def table_csv(table: dict[str, list[Any]]) -> str:
    """A table (columns -> equal-length lists) as CSV text; floats written exactly (repr)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = list(table)
    w.writerow(cols)
    n = len(table[cols[0]]) if cols else 0
    for i in range(n):
        w.writerow([_cell(table[c][i]) for c in cols])
    return buf.getvalue()


def write_table(path: Path, table: dict[str, list[Any]]) -> list[Path]:
    """Write ``table`` as CSV (atomically) and, when pyarrow is installed, as Parquet
    beside it. Returns the files written."""
    from ..recorders.files import atomic_path, write_text
    write_text(path, table_csv(table))
    out = [path]
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return out
    cols = {}
    for c, values in table.items():
        if any(isinstance(v, (list, tuple, dict)) for v in values):
            values = [None if v is None else json.dumps(v) for v in values]
        cols[c] = values
    pq_path = path.with_suffix(".parquet")
    with atomic_path(pq_path) as tmp:
        pq.write_table(pa.table(cols), tmp)
    out.append(pq_path)
    return out


def read_table(path) -> dict[str, np.ndarray]:
    """A CSV table written by a sweep, as numpy arrays per column: integers where every
    cell is one, floats where every cell is a number or empty and one at least is a number
    (an empty cell, such as the z of a point with no fit, is nan), else strings (so a
    column with no number at all, z where no point was fitted included, stays strings)."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        return {}
    header, body = rows[0], rows[1:]
    return {c: _column([r[j] for r in body]) for j, c in enumerate(header)}


def _column(cells: list[str]) -> np.ndarray:
    """One column of ``read_table``."""
    given = [x for x in cells if x != ""]
    if given and len(given) == len(cells):
        try:
            return np.array([int(x) for x in cells])
        except ValueError:
            pass
    if given:
        try:
            return np.array([float(x) if x != "" else math.nan for x in cells])
        except ValueError:
            pass
    return np.array(cells, dtype=object)


def columns_of(rows: list[dict[str, Any]]) -> dict[str, list[Any]]:
    """Rows (dicts) as columns, every key of any row a column (None where a row lacks it)."""
    cols: dict[str, list[Any]] = {}
    for r in rows:
        for c in r:
            cols.setdefault(c, [])
    return {c: [r.get(c) for r in rows] for c in cols}


def _point_curves(sweep: Sweep, table: dict[str, list[Any]]) -> dict[int, dict[str, np.ndarray]]:
    """point -> {"k": (T,), "V": (runs, T), "l": (runs, T)} (runs cut to their common length)."""
    per: dict[int, dict[str, list[Any]]] = {}
    points = np.asarray(table["point"], dtype=np.int64)
    runs = np.asarray(table["run"], dtype=object)
    for p in dict.fromkeys(points.tolist()):
        idx = np.flatnonzero(points == p)
        ids = list(dict.fromkeys(runs[idx].tolist()))
        curves = {"V": [], "l": [], "k": []}
        for rid in ids:
            j = idx[runs[idx] == rid]
            for c in curves:
                curves[c].append(np.asarray([table[c][i] for i in j], dtype=np.float64))
        T = min(len(x) for x in curves["k"])
        per[p] = {"k": curves["k"][0][:T], "V": np.stack([x[:T] for x in curves["V"]]),
                  "l": np.stack([x[:T] for x in curves["l"]])}
    return per


def mean_curves(sweep: Sweep, table: dict[str, list[Any]]) -> dict[str, list[Any]]:
    """Per parameter point and tap: runs, mean and standard deviation (over runs) of V
    and l, and the standard error of the mean of V."""
    params = {r.point: r.params for r in sweep.runs}
    rows = []
    for p, c in _point_curves(sweep, table).items():
        n = c["V"].shape[0]
        ddof = 1 if n > 1 else 0
        Vm, Vs = c["V"].mean(axis=0), c["V"].std(axis=0, ddof=ddof)
        lm, ls = c["l"].mean(axis=0), c["l"].std(axis=0, ddof=ddof)
        for t, k in enumerate(c["k"]):
            rows.append({"point": p, **params[p], "k": int(k), "runs": n, "V_mean": float(Vm[t]),
                         "V_std": float(Vs[t]), "V_sem": float(Vs[t] / math.sqrt(n)), "l_mean": float(lm[t]),
                         "l_std": float(ls[t])})
    if not rows:
        return {c: [] for c in ("point", *sweep.columns, "k", "runs", "V_mean", "V_std", "V_sem", "l_mean", "l_std")}
    return columns_of(rows)


def summarize(sweep: Sweep, table: dict[str, list[Any]], failures: Iterable[Failure] = ()) -> list[dict[str, Any]]:
    """One row per parameter point: runs done and failed, taps, V at the last tap (mean
    and spread over runs), the exponent z of V ~ k^z with its error bar
    (``analysis.fit_ensemble``, jackknife over runs; ``fit_power_law`` for one run), the
    fit window and status, and whether a pattern formed (``analysis.detect_pattern``)."""
    from .. import analysis
    curves = _point_curves(sweep, table)
    failed_at: dict[int, int] = {}
    ids = {f.id for f in failures}
    for r in sweep.runs:
        if r.id in ids:
            failed_at[r.point] = failed_at.get(r.point, 0) + 1
    params = {}
    for r in sweep.runs:
        params.setdefault(r.point, r.params)
    rows = []
    for p in sorted(params):
        row: dict[str, Any] = {"point": p, **params[p], "runs": 0, "failed": failed_at.get(p, 0), "taps": 0,
                               "V_final_mean": None, "V_final_std": None, "z": None, "z_err": None,
                               "z_sys": None, "fit_k_lo": None, "fit_k_hi": None, "fit_method": None,
                               "fit_status": "no runs", "pattern": None, "growth": None, "note": ""}
        c = curves.get(p)
        if c is not None:
            V, k = c["V"], c["k"]
            n = V.shape[0]
            if k.size:
                row.update(runs=n, taps=int(k[-1]), V_final_mean=float(V[:, -1].mean()),
                           V_final_std=float(V[:, -1].std(ddof=1 if n > 1 else 0)))
            try:
                fit = analysis.fit_ensemble(V, k) if n > 1 else analysis.fit_power_law(V[0], k)
                row.update(fit_status=fit.status, fit_method=fit.method, note=fit.note)
                if fit.ok:
                    row.update(z=fit.z, z_err=fit.z_err, z_sys=fit.z_sys, fit_k_lo=fit.k_range[0],
                               fit_k_hi=fit.k_range[1])
                pt = analysis.detect_pattern(V if n > 1 else V[0], k)
                row.update(pattern=pt.pattern, growth=pt.growth)
            except ValueError as e:
                row.update(fit_status="not_fitted", note=str(e))
        rows.append(row)
    return rows


def format_summary(sweep: Sweep, result: SweepResult) -> str:
    """The summary as printed: one line per parameter point, then the failures."""
    cols = [c for c in sweep.columns if c in sweep.varied] or ["A"]
    head = [*cols, "runs", "taps", "V(last) mean ± sd", "z ± err", "fit"]
    lines = []
    for row in result.summary:
        vals = [format_value(row[c]) for c in cols]
        runs = f"{row['runs']}" + (f" (+{row['failed']} failed)" if row["failed"] else "")
        V = "" if row["V_final_mean"] is None else f"{row['V_final_mean']:.4g} ± {row['V_final_std']:.2g}"
        z = "" if row["z"] is None else (f"{row['z']:.3g} ± {row['z_err']:.2g}" if row["z_err"] is not None
                                         and math.isfinite(row["z_err"]) else f"{row['z']:.3g}")
        fit = row["fit_status"] + ("" if row["pattern"] is None else ("" if row["pattern"] else ", no pattern"))
        lines.append([*vals, runs, str(row["taps"]), V, z, fit])
    widths = [max(len(h), *(len(l[i]) for l in lines)) if lines else len(h) for i, h in enumerate(head)]
    out = [f"sweep {sweep.name}: {result.done} of {result.total} runs done ({len(result.computed)} computed now, "
           f"{result.skipped} already done, {len(result.failed)} failed) in {result.seconds:.1f} s",
           "  ".join(h.ljust(w) for h, w in zip(head, widths))]
    out += ["  ".join(v.ljust(w) for v, w in zip(l, widths)).rstrip() for l in lines]
    if result.failed:
        out.append(f"failed runs ({len(result.failed)}; their errors are in {result.directory / FAILED}):")
        out += [f"  {f}" for f in result.failed]
    out.append(f"results: {result.directory / RESULTS}, {result.directory / SUMMARY}, "
               f"{result.directory / CURVES}")
    return "\n".join(out)
