"""The paper's question, quantified: how strong a head-on current can CR200 walk in (4c, 0.3 m
stride, T = 2 s) before a fluid stability margin reaches 0 — as a function of body height
(crouching) and pitch (leaning into the current)? Judged by tipping — ``ssm_fluid_min`` (the
support-polygon margin of the net load line) and ``nesm_fluid_min`` (the energy margin of the
weight, buoyancy and drags, each acting where it acts) — and by the contact verdict's
``feasible``, which adds sliding (``mu_required_max`` within ``[contact].friction``), the joint
torques and the servos' lag; on the complete, limit-aware IK."""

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
shape = (len(speeds), len(heights), len(pitches))
with np.load(out / "sweep" / "results.npz") as z:
    walkable = (z["reachable"] & z["within_limits"]).reshape(shape)
    margins = {k: z[f"{k}_min"].reshape(shape) for k in ("ssm_fluid", "nesm_fluid")}
    feasible = z["feasible"].reshape(shape)  # the contact verdict (the sweep config's default)
    holds = (z["mu_required_max"] <= 0.6).reshape(shape)  # cr200's [contact].friction
    reach_share = z["reachable"].mean()


def tolerable(ok):
    """The largest speed such that every speed up to it is safe; NaN where still water is not."""
    prefix = np.cumprod(ok, axis=0).astype(bool)
    v = (np.array(speeds)[:, None, None] * prefix).max(0)
    return np.where(prefix[0], v, np.nan)


tol = {f"{k}_min > 0": tolerable(walkable & (m > 0)) for k, m in margins.items()}
tol["mu_required_max <= 0.6"] = tolerable(walkable & holds)
tol["feasible (contact verdict)"] = tolerable(feasible)
print(f"reachable within limits (complete IK): {100 * reach_share:.1f} % of {walkable.size} sets")
for k, t in tol.items():
    print(f"\ntolerable head-on current [m/s] by {k} "
          "(rows: body height [m], columns: pitch [deg], + = nose down)")
    print("height  " + "  ".join(f"{p:>5.0f}" for p in pitches))
    for i, h in enumerate(heights):
        print(f"{h:>6.2f}  " + "  ".join(f"{v:>5.2f}" if np.isfinite(v) else "   --" for v in t[i]))
    best = np.unravel_index(np.nanargmax(t), t.shape)
    base = t[heights.index(0.6), pitches.index(0.0)]
    print(f"{k}: upright at 0.6 m: {base:.2f} m/s; best: {np.nanmax(t):.2f} m/s at body height "
          f"{heights[best[0]]} m, pitch {pitches[best[1]]} deg")
fig, axes = plt.subplots(1, len(tol), figsize=(5.5 * len(tol), 4.5), sharey=True)
vmax = max(np.nanmax(t) for t in tol.values())
for ax, (k, t) in zip(axes, tol.items()):
    m = ax.pcolormesh(pitches, heights, np.ma.masked_invalid(t), shading="nearest", cmap="viridis",
                      vmin=0.0, vmax=vmax)
    ax.set_xlabel("pitch [deg] (+ nose down, into the current)")
    ax.set_title(f"4c, head-on current: the most by {k}", fontsize=9)
axes[0].set_ylabel("body height [m]")
fig.colorbar(m, ax=axes, label="tolerable current [m/s]")
fig.savefig(out / "tolerable_current.png", dpi=110)
np.savez(out / "tolerable_current.npz", tolerable=tol["ssm_fluid_min > 0"],
         tolerable_nesm_fluid=tol["nesm_fluid_min > 0"], tolerable_friction=tol["mu_required_max <= 0.6"],
         tolerable_contact=tol["feasible (contact verdict)"], body_height=heights, pitch_deg=pitches, margin_still=margins["ssm_fluid"][0],
         nesm_fluid_still=margins["nesm_fluid"][0])
print(f"wrote {out / 'tolerable_current.png'}")
