"""The paper's question, quantified: how strong a head-on current can CR200 walk in (4c, 0.3 m
stride, T = 2 s) before the fluid stability margin reaches 0 — as a function of body height
(crouching) and pitch (leaning into the current)?"""

import matplotlib.pyplot as plt
import numpy as np
from _common import out_dir

from crabgait_jax.sweep import parse_sweep_config, run_sweep

out = out_dir(__file__, x64=False)
speeds = np.round(np.linspace(0.0, 3.0, 31), 3).tolist()
heights = np.round(np.linspace(0.5, 0.8, 7), 3).tolist()
pitches = [-6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0]
cfg = parse_sweep_config({
    "robot": "cr200", "gaits": ["4c"], "motion": "straight", "samples_per_phase": 8, "chunk_size": 4096,
    "fixed": {"stride": 0.3, "period": 2.0, "lift": 0.2, "current_direction_deg": 180.0},
    "axes": {"current_speed": {"values": speeds}, "body_height": {"values": heights},
             "pitch_deg": {"values": pitches}},
}, "06_tolerable_current")
run_sweep(cfg, out / "sweep", overwrite=True)
with np.load(out / "sweep" / "results.npz") as z:
    ok = (z["ssm_fluid_min"] > 0) & z["reachable"] & z["within_limits"]
    ok = ok.reshape(len(speeds), len(heights), len(pitches))
    margin0 = z["ssm_fluid_min"].reshape(len(speeds), len(heights), len(pitches))[0]
# tolerable current: the largest speed such that every speed up to it is safe
safe_prefix = np.cumprod(ok, axis=0).astype(bool)
tol = np.where(safe_prefix.any(0), np.array(speeds)[:, None, None].repeat(len(heights), 1).repeat(len(pitches), 2)
               .__mul__(safe_prefix).max(0), np.nan)
tol = np.where(safe_prefix[0], tol, np.nan)
print("tolerable head-on current [m/s] (rows: body height [m], columns: pitch [deg], + = nose down)")
print("height  " + "  ".join(f"{p:>5.0f}" for p in pitches))
for i, h in enumerate(heights):
    print(f"{h:>6.2f}  " + "  ".join(f"{v:>5.2f}" if np.isfinite(v) else "   --" for v in tol[i]))
best = np.unravel_index(np.nanargmax(tol), tol.shape)
base = tol[heights.index(0.6), pitches.index(0.0)] if 0.6 in heights else np.nan
print(f"upright at 0.6 m: {base:.2f} m/s; best: {np.nanmax(tol):.2f} m/s at body height "
      f"{heights[best[0]]} m, pitch {pitches[best[1]]} deg")
fig, ax = plt.subplots(figsize=(6, 4.5))
m = ax.pcolormesh(pitches, heights, np.ma.masked_invalid(tol), shading="nearest", cmap="viridis")
fig.colorbar(m, ax=ax, label="tolerable current [m/s]")
ax.set_xlabel("pitch [deg] (+ nose down, into the current)")
ax.set_ylabel("body height [m]")
ax.set_title("4c in a head-on current: speed where ssm_fluid_min reaches 0", fontsize=9)
fig.tight_layout()
fig.savefig(out / "tolerable_current.png", dpi=110)
np.savez(out / "tolerable_current.npz", tolerable=tol, body_height=heights, pitch_deg=pitches, margin_still=margin0)
print(f"wrote {out / 'tolerable_current.png'}")
