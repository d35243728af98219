"""Fig 7 and Fig 11: the 5d -> 4c -> 3c run (T = 2 s, one cycle each, 26 s) with joint-2 traces,
and the continuity of body pose, feet and joint angles across the gait changes."""

import numpy as np
from _common import out_dir

import crabgait_jax as cg
from crabgait_jax.viz.plots import plot_run
from crabgait_jax.engine.run import Segment, simulate_run
from crabgait_jax.trajectory import gait_params

out = out_dir(__file__)
robot = cg.load_robot()
p = gait_params(stride=(0.3, 0.0), period=2.0)
res = simulate_run(robot, [Segment("walk", p, "5d"), Segment("walk", p, "4c"), Segment("walk", p, "3c")], 16)
a = res.arrays
print(f"duration {a['t'][-1]:.1f} s (paper: 16 + 6 + 4 = 26 s)")
starts = [float(a["t"][a["gait"] == res.gait_names.index(g)].min()) for g in ("5d", "4c", "3c")]
print("  segments start at " + ", ".join(f"{g} {t:.1f} s" for g, t in zip(("5d", "4c", "3c"), starts))
      + f"; the run ends at {a['t'][-1]:.1f} s")
steps = {k: np.abs(np.diff(a[k], axis=0)).reshape(len(a["t"]) - 1, -1).max(1) for k in ("q", "body_pose", "feet_ground")}
bnd = np.flatnonzero(np.diff(a["gait"]) != 0)
for k, s in steps.items():
    print(f"  largest step of {k}: {s.max():.4f} overall, {s[bnd].max():.4f} at the gait changes")
print(f"joint 2 range: {np.degrees(a['q'][:, :, 1].min()):.1f} .. {np.degrees(a['q'][:, :, 1].max()):.1f} deg "
      f"(45 deg in the basic stance)")
print(f"all poses reachable: {bool(a['reachable'].all())}; min ssm {a['ssm'].min():.3f} m")
for pth in plot_run(robot, a, res.gait_names, out, animate=True):
    print(f"wrote {pth}")
