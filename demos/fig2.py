"""Fig. 2 of Goh & Jacobs: two touching heaplets at A = 16.0 (xi = 0.2207) merge, the
smaller drawn into the larger along the neck between them; panels at the paper's
k = 15, 30, 50, at the start and at k = 2, 4, 7, 10 (here the merger is under way
from the first taps).

    python demos/fig2.py            # 80 x 80, 50 taps (about 1 min on 2 cores)
    python demos/fig2.py --quick    # 20 x 20, 6 taps (seconds)

The run is the scene assets/scenes/fig2_merge_A16.toml (initial kind "two_heaps")
through the scene machinery, into runs/fig2/. Writes OUT/fig2.png, the movie
OUT/movies/fig2_merge_A16.mp4, OUT/data/fig2_fields.npz and OUT/data/fig2_metrics.csv
(with the mass in each half of the lattice, left and right of the neck).
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import common  # noqa: E402

NAME = "fig2_merge_A16"


def main(argv: list[str] | None = None) -> int:
    from taichi_heaplets.runner import start_run
    from taichi_heaplets.scene import load_scene
    p = common.parser(__doc__)
    p.add_argument("--runs", type=Path, default=common.ROOT / "runs" / "fig2", help="run folder parent (runs/fig2)")
    args = p.parse_args(argv)
    ctx = common.Context(args)
    taps = [0, 2, 4, 6] if ctx.quick else [0, 2, 4, 7, 10, 15, 30, 50]
    size = 20 if ctx.quick else 80
    runs = args.runs if not ctx.quick else ctx.data / "runs_fig2"
    over = {"backend.arch": args.arch, "backend.threads": args.threads, "backend.precision": "f32",
            "lattice.size": size, "run.taps": max(taps), "run.progress": False,
            "record.stills.at": taps, "record.snapshots.at": taps}
    scene = load_scene(common.ROOT / "assets" / "scenes" / f"{NAME}.toml", over)
    folder = runs / NAME
    res = start_run(scene, folder, force=True, progress=False)
    ctx.log(f"{NAME}: {res.status} at k = {res.k} in {res.seconds:.1f}s")
    fields = {}
    for k in taps:
        with np.load(folder / "snapshots" / f"k{k:07d}.npz") as z:
            fields[k] = np.asarray(z["heights"])[0]
    movies = ctx.out / "movies"
    movies.mkdir(parents=True, exist_ok=True)
    if (folder / "merge.mp4").is_file():
        shutil.copyfile(folder / "merge.mp4", movies / f"{NAME}.mp4")
    half = size // 2
    rows = []
    for k in taps:
        f = fields[k].astype(np.float64)
        rows.append([k, f[:, :half].sum(), f[:, half:].sum(), f.max(), (f ** 2).sum() / f.sum()])
    common.write_csv(ctx.data / "fig2_metrics.csv", ("k", "mass_left", "mass_right", "max_n", "l"), rows)
    np.savez_compressed(ctx.data / "fig2_fields.npz", taps=np.array(taps), **{f"k{k}": fields[k] for k in taps})

    plt = common.pyplot()
    fig, axes = plt.subplots(1, len(taps), figsize=(2.1 * len(taps) + 0.6, 2.6))
    hi = max(float(f.max()) for f in fields.values())
    for j, (ax, k) in enumerate(zip(axes, taps)):
        im = ax.imshow(fields[k], cmap="viridis", vmin=0, vmax=hi, interpolation="nearest")
        ax.set_xticks([])
        ax.set_yticks([])
        paper = {15: " (paper: a)", 30: " (paper: b)", 50: " (paper: c)"}
        ax.set_title((f"k = {k}" + ("" if ctx.quick else paper.get(k, ""))) if k else "start (relaxed)", fontsize=9)
    fig.colorbar(im, ax=list(axes), fraction=0.02, pad=0.01, label="n")
    fig.suptitle(f"Two touching heaplets merging, A = 16.0, xi = 0.2207, {size}x{size}", fontsize=10)
    fig.savefig(ctx.out / "fig2.png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    print(f"wrote {ctx.out / 'fig2.png'} and {ctx.data / 'fig2_metrics.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
