"""Fig 3: gait diagrams of all six static gaits (one cycle each, T = 2 s), with their cycle
times and speeds at the same stride — 3c walks 4 x faster than 5d."""

import matplotlib.pyplot as plt
import numpy as np
from _common import out_dir

import crabgait_jax as cg
from crabgait_jax.gaits import get_schedule, load_gaits
from crabgait_jax.viz.plots import gait_diagram
from crabgait_jax.trajectory import gait_params, gait_trajectory, mean_speed

out = out_dir(__file__)
robot = cg.load_robot()
p = gait_params(stride=(0.3, 0.0), period=2.0)
gaits = list(load_gaits())
fig, axes = plt.subplots(len(gaits), 1, figsize=(9, 2.2 * len(gaits)))
print("gait  phases  cycle [s]  speed [m/s]  speed / 5d")
v5d = float(mean_speed(get_schedule("5d"), p))
for ax, g in zip(axes, gaits):
    s = get_schedule(g)
    tr = gait_trajectory(robot, s, p, 16)
    t = np.asarray(tr.t)
    gait_diagram(ax, np.append(t, t[-1] + t[1]), np.vstack([np.asarray(tr.contact), np.ones((1, 6), bool)]),
                 title=f"{g}: S = {list(s.S)}")
    v = float(mean_speed(s, p))
    print(f"{g:<5} {s.num_phases:>6}  {2.0 * s.num_phases:>9.1f}  {v:>11.4f}  {v / v5d:>10.2f}")
fig.tight_layout()
fig.savefig(out / "gait_diagrams.png", dpi=110)
print(f"wrote {out / 'gait_diagrams.png'}")
