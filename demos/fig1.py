"""Fig. 1 of Goh & Jacobs: density panels n(x, k) at k = 5, 10, 20, 30 for A = 6.0
(ridges) and A = 16.8 (heaplets), xi = 0.2207, 80 x 80, from the same initial
state; a coarsening movie of each; and the same panels under the printed reading of
A (dv = A/n) beside the default (dv = A nbar/n).

    python demos/fig1.py            # 80 x 80, 30 taps, four runs (13 s to a minute on 2 cores)
    python demos/fig1.py --quick    # 16 x 16, 4 taps (seconds)

The runs are the scenes assets/scenes/fig1_ridges_A6.toml and
fig1_heaplets_A16.8.toml, run through the scene machinery (``runner.start_run``)
into run folders under runs/fig1/ (metrics, snapshots, stills, movie); the printed
reading is the same scenes with ``model.intensity_reading = "printed"``. Writes
OUT/fig1.png, OUT/fig1_readings.png, the movies OUT/movies/fig1_*.mp4 and
OUT/data/fig1_fields.npz (every panel's field) and OUT/data/fig1_metrics.csv.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

SCENES = (("fig1_ridges_A6", 6.0, "ridges.mp4"), ("fig1_heaplets_A16.8", 16.8, "heaplets.mp4"))


def run_scene(ctx, name: str, reading: str, taps: list[int], size: int, runs: Path):
    from taichi_heaplets.runner import start_run
    from taichi_heaplets.scene import load_scene
    over = {"backend.arch": ctx.args.arch, "backend.threads": ctx.args.threads, "backend.precision": "f32",
            "lattice.size": size, "run.taps": max(taps), "run.progress": False,
            "record.stills.at": taps, "record.snapshots.at": [0] + taps,
            "model.intensity_reading": reading}
    scene = load_scene(common.ROOT / "assets" / "scenes" / f"{name}.toml", over)
    folder = runs / f"{name}_{reading}"
    res = start_run(scene, folder, force=True, progress=False)
    ctx.log(f"{name} ({reading}): {res.status} at k = {res.k} in {res.seconds:.1f}s")
    fields = {}
    for k in [0] + taps:
        with np.load(folder / "snapshots" / f"k{k:07d}.npz") as z:
            fields[k] = np.asarray(z["heights"])[0]
    return folder, fields


def panels(rows: list[tuple[str, dict]], taps: list[int], path: Path, title: str) -> None:
    plt = common.pyplot()
    fig, axes = plt.subplots(len(rows), len(taps), figsize=(2.3 * len(taps) + 0.6, 2.3 * len(rows) + 0.5),
                             squeeze=False)
    letters = "abcdefghijklmnopqrstuvwxyz"
    for i, (label, fields) in enumerate(rows):
        hi = max(float(fields[k].max()) for k in taps)
        for j, k in enumerate(taps):
            ax = axes[i, j]
            im = ax.imshow(fields[k], cmap="viridis", vmin=0, vmax=hi, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"({letters[i * len(taps) + j]}) k = {k}", fontsize=9)
            if j == 0:
                ax.set_ylabel(label, fontsize=9)
        fig.colorbar(im, ax=list(axes[i]), fraction=0.02, pad=0.01, label="n")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__doc__)
    p.add_argument("--runs", type=Path, default=common.ROOT / "runs" / "fig1", help="run folders (runs/fig1)")
    p.add_argument("--no-printed", action="store_true", help="skip the printed-reading runs")
    args = p.parse_args(argv)
    ctx = common.Context(args)
    taps = [1, 2, 3, 4] if ctx.quick else [5, 10, 20, 30]
    size = 16 if ctx.quick else 80
    runs = args.runs if not ctx.quick else ctx.data / "runs_fig1"
    readings = ("figures",) if args.no_printed else ("figures", "printed")
    got: dict[tuple[str, str], dict] = {}
    movies = ctx.out / "movies"
    movies.mkdir(parents=True, exist_ok=True)
    metric_rows = []
    for reading in readings:
        for name, A, movie in SCENES:
            folder, fields = run_scene(ctx, name, reading, taps, size, runs)
            got[(name, reading)] = fields
            if reading == "figures" and (folder / movie).is_file():
                shutil.copyfile(folder / movie, movies / f"{name}.mp4")
            for r in common.read_csv(folder / "metrics.csv"):
                metric_rows.append([name, reading, A, int(r["k"]), float(r["V"]), float(r["l"]),
                                    int(float(r["iterations"]))])
    common.write_csv(ctx.data / "fig1_metrics.csv", ("scene", "reading", "A", "k", "V", "l", "iterations"),
                     metric_rows)
    np.savez_compressed(ctx.data / "fig1_fields.npz", taps=np.array(taps),
                        **{f"{n}_{r}_k{k}": f[k] for (n, r), f in got.items() for k in [0] + taps})
    same = np.array_equal(got[(SCENES[0][0], "figures")][0], got[(SCENES[1][0], "figures")][0])
    ctx.log(f"the two runs start from the same relaxed state: {same}")
    fig_rows = [(f"A = {A:g}", got[(name, "figures")]) for name, A, _ in SCENES]
    panels(fig_rows, taps, ctx.out / "fig1.png",
           f"n(x, k), {size}x{size}, xi = 0.2207, one initial state (seed 1); dv = A nbar/n (default reading)")
    if "printed" in readings:
        rows = []
        for name, A, _ in SCENES:
            rows += [(f"A = {A:g}\ndv = A nbar/n", got[(name, "figures")]),
                     (f"A = {A:g}\ndv = A/n (printed)", got[(name, "printed")])]
        panels(rows, taps, ctx.out / "fig1_readings.png",
               f"Both readings of A, {size}x{size}: 'figures' (default) and 'printed'")
    print(f"wrote {ctx.out / 'fig1.png'}, {ctx.data / 'fig1_fields.npz'} and the movies in {movies}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
