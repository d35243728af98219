"""Fig 8: posture control (roll, pitch, yaw, then heave) about the body centre and about a
rotation centre moved 0.8 m forward (a camera on the front), feet fixed on the ground."""

import math

import matplotlib.pyplot as plt
import numpy as np
from _common import out_dir

import crabgait_jax as cg
from crabgait_jax.viz.plots import stick_figure, world_frames
from crabgait_jax.engine.run import Segment, simulate_run
from crabgait_jax.trajectory import gait_params

out = out_dir(__file__)
robot = cg.load_robot()
d = math.radians
targets = [(d(10), 0, 0, 0, 0, 0), (0, d(10), 0, 0, 0, 0), (0, 0, d(10), 0, 0, 0), (0, 0, 0, 0, 0, 0.1)]
fig, axes = plt.subplots(2, len(targets), figsize=(4 * len(targets), 7))
for row, centre in enumerate([(0.0, 0.0, 0.0), (0.8, 0.0, 0.1)]):
    for col, tgt in enumerate(targets):
        res = simulate_run(robot, [Segment("posture", gait_params(posture=tgt, centre=centre))], 16)
        a = res.arrays
        drift = np.abs(a["feet_ground"] - a["feet_ground"][0]).max()
        legs, hull = world_frames(robot, a["q"][[-1]], a["body_pose"][[-1]])
        stick_figure(axes[row, col], legs[0], hull[0], None, "side", a["com_ground"][-1])
        axes[row, col].set_title(f"R at {centre}: dp = {np.round(np.degrees(tgt[:3]), 1).tolist()}"
                                 f" deg, dz {tgt[5]} m", fontsize=8)
        print(f"centre {centre}, target {np.round(tgt, 3).tolist()}: final body pose "
              f"{np.round(a['body_pose'][-1], 4).tolist()}, foot drift in G {drift:.1e} m, "
              f"reachable {bool(a['reachable'].all())}")
fig.tight_layout()
fig.savefig(out / "posture.png", dpi=110)
print(f"wrote {out / 'posture.png'}")
