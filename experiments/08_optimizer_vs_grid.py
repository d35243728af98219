"""Does gradient tuning beat the sweep grid? For each gait: maximise speed subject to
ssm_fluid_min >= 0.10 m in a 0.5 m/s head-on current (configs/optimize/speed.toml), then search
the same bounds with dense grids of rising resolution until one reaches the optimiser's value or
a grid costs more than GRID_TIME_CAP x the optimiser's wall time. Prints and plots both.

Wall times: the optimiser's includes compiling its step; a grid's includes compiling the sweep
kernel only for the first (coarsest) grid of a gait, later grids reuse it — the comparison is
tilted towards the grid. Usage: python experiments/08_optimizer_vs_grid.py [gait ... | --plot]
"""

import json
import sys
import time

import numpy as np
from _common import out_dir

from crabgait_jax.optimize import load_optimize_config, optimize_gait
from crabgait_jax.sweep import parse_sweep_config, run_sweep

GRIDS = (6, 12, 24, 36, 48, 64, 96)
GRID_TIME_CAP = 2.0  # stop refining once a grid costs this many optimiser wall times

out = out_dir(__file__, x64=False)
ocfg = load_optimize_config("speed")
b = ocfg.bounds
rows = []
replot = sys.argv[1:] == ["--plot"]  # redraw the figure from summary.json
if replot:
    rows = json.loads((out / "summary.json").read_text())
for g in ([] if replot else (sys.argv[1:] or ocfg.gaits)):  # optional: gait names to run a subset
    t0 = time.perf_counter()
    r = optimize_gait(ocfg, g)
    t_opt = time.perf_counter() - t0
    v_opt = r["speed"] if r["feasible"] else float("nan")
    print(f"{g}: optimiser {v_opt:.5f} m/s in {t_opt:.1f} s ({r['feasible_starts']}/{ocfg.starts} starts "
          f"feasible; params {', '.join(f'{k}={v:.4f}' for k, v in r['params'].items())})", flush=True)
    grid = []
    for n in GRIDS:
        cfg = parse_sweep_config({
            "gaits": [g], "samples_per_phase": ocfg.samples_per_phase, "chunk_size": 65536,
            "fixed": {**ocfg.fixed},
            "axes": {k: {"start": lo, "stop": hi, "num": n} for k, (lo, hi) in b.items()}}, f"grid{n}")
        t0 = time.perf_counter()
        run_sweep(cfg, out / f"{g}_grid", overwrite=True, progress=False)
        wall = time.perf_counter() - t0
        with np.load(out / f"{g}_grid" / "results.npz") as z:
            feas = z["feasible"] & (z["ssm_fluid_min"] >= ocfg.margin_floor)
            best = float(z["speed"][feas].max()) if feas.any() else float("nan")
        grid.append({"n": n, "sets": n ** len(b), "best": best, "wall_s": wall})
        print(f"    grid {n}^{len(b)} = {n ** len(b):>7} sets: best feasible {best:.5f} m/s in {wall:.1f} s "
              f"(optimiser better by {100 * (v_opt - best) / best:+.3f} %)", flush=True)
        if best >= v_opt or wall > GRID_TIME_CAP * t_opt:
            break
    rows.append({"gait": g, "optimizer": v_opt, "optimizer_s": t_opt, "feasible": r["feasible"],
                 "params": r["params"], "grids": grid})

print("\nsummary: gait | optimiser m/s (s) | best grid m/s (resolution, s) | gain | verdict")
for row in rows:
    v, t, gr = row["optimizer"], row["optimizer_s"], row["grids"]
    top = max(gr, key=lambda x: x["best"] if np.isfinite(x["best"]) else -1)
    reach = [x for x in gr if x["best"] >= v]
    gain = 100 * (v - top["best"]) / top["best"]
    if reach:
        verdict = (f"grid {reach[0]['n']}^{len(b)} reaches it in {reach[0]['wall_s']:.1f} s "
                   f"({'optimiser faster' if t < reach[0]['wall_s'] else 'grid faster'})")
    else:
        verdict = (f"no grid up to {gr[-1]['n']}^{len(b)} reaches it; that grid alone took "
                   f"{gr[-1]['wall_s']:.1f} s = {gr[-1]['wall_s'] / t:.1f} x the optimiser")
    row["verdict"] = verdict
    print(f"  {row['gait']}: {v:.5f} ({t:.1f} s) | {top['best']:.5f} ({top['n']}^{len(b)}, "
          f"{top['wall_s']:.1f} s) | {gain:+.3f} % | {verdict}")
if not replot:
    (out / "summary.json").write_text(json.dumps(rows, indent=2))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

fig, axs = plt.subplots(1, len(rows), figsize=(3.3 * len(rows), 3.5), squeeze=False)
for ax, row in zip(axs[0], rows):
    gr = row["grids"]
    ax.semilogx([x["sets"] for x in gr], [x["best"] for x in gr], "o-", label="grid best feasible")
    for x in gr:
        ax.annotate(f"{x['n']}^3\n{x['wall_s']:.0f} s", (x["sets"], x["best"]), fontsize=6,
                    textcoords="offset points", xytext=(2, -14))
    ax.axhline(row["optimizer"], color="r", ls="--", label=f"optimiser, {row['optimizer_s']:.0f} s")
    ax.set_title(row["gait"])
    ax.set_xlabel("grid parameter sets")
    ax.legend(fontsize=6, loc="lower right")
axs[0][0].set_ylabel("best feasible speed [m/s]")
fig.tight_layout()
fig.savefig(out / "optimizer_vs_grid.png", dpi=100)
print(f"wrote {out / 'summary.json'} and optimizer_vs_grid.png")
