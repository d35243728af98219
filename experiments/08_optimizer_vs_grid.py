"""Does gradient tuning beat the sweep grid? For each gait: maximise speed subject to
ssm_fluid_min >= 0.10 m in a 0.5 m/s head-on current (configs/optimize/speed.toml), then search
the same bounds with dense grids of rising resolution, and compare best feasible value and time."""

import sys
import time

import numpy as np
from _common import out_dir

from crabgait_jax.optimize import load_optimize_config, optimize_gait
from crabgait_jax.sweep import parse_sweep_config, run_sweep

out = out_dir(__file__, x64=False)
ocfg = load_optimize_config("speed")
b = ocfg.bounds
rows = []
for g in (sys.argv[1:] or ocfg.gaits):  # optional: gait names to run a subset
    t0 = time.perf_counter()
    r = optimize_gait(ocfg, g)
    t_opt = time.perf_counter() - t0
    v_opt = r["speed"] if r["feasible"] else float("nan")
    grid = []
    for n in (6, 12, 24, 36):
        cfg = parse_sweep_config({
            "gaits": [g], "samples_per_phase": ocfg.samples_per_phase, "chunk_size": 65536,
            "fixed": {**ocfg.fixed},
            "axes": {k: {"start": lo, "stop": hi, "num": n} for k, (lo, hi) in b.items()}}, f"grid{n}")
        t0 = time.perf_counter()
        s = run_sweep(cfg, out / f"{g}_grid{n}", overwrite=True, progress=False)
        wall = time.perf_counter() - t0
        with np.load(out / f"{g}_grid{n}" / "results.npz") as z:
            feas = z["feasible"] & (z["ssm_fluid_min"] >= ocfg.margin_floor)
            best = float(z["speed"][feas].max()) if feas.any() else float("nan")
        grid.append((n, n ** len(b), best, wall))
    rows.append((g, v_opt, t_opt, r, grid))
    print(f"{g}: optimiser {v_opt:.4f} m/s in {t_opt:.1f} s ({r['feasible_starts']}/{ocfg.starts} starts "
          f"feasible; params {', '.join(f'{k}={v:.3f}' for k, v in r['params'].items())})")
    for n, N, best, wall in grid:
        print(f"    grid {n}^{len(b)} = {N:>6} sets: best feasible {best:.4f} m/s in {wall:.1f} s "
              f"(optimiser better by {100 * (v_opt - best) / best:+.2f} %)")
print("\nsummary: gait, optimiser speed, best grid speed (36^3), gain, optimiser time, time of the "
      "first grid reaching the optimiser's value")
for g, v, t, r, grid in rows:
    reach = [w for n, N, best, w in grid if best >= v - 1e-6]
    print(f"  {g}: {v:.4f} vs {grid[-1][2]:.4f} m/s ({100 * (v - grid[-1][2]) / grid[-1][2]:+.2f} %), "
          f"{t:.1f} s vs " + (f"{reach[0]:.1f} s" if reach else "no grid up to 36^3 reaches it"))
