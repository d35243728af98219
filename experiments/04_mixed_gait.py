"""Fig 9: the mixed gait — walking 4c with a held posture: (a) pitched nose-down into a 0.8 m/s
head-on current, (b) raised by 0.1 m to clear an obstacle. Margins against plain walking."""

import math

import jax.numpy as jnp
from _common import out_dir

import crabgait_jax as cg
from crabgait_jax.loads import Current
from crabgait_jax.viz.plots import plot_run
from crabgait_jax.engine.run import Segment, simulate_run
from crabgait_jax.trajectory import gait_params

out = out_dir(__file__)
robot = cg.load_robot()
cur = Current(jnp.asarray(0.8), jnp.asarray(math.pi))  # flowing to -x, against the walk
cases = {
    "plain": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "a_pitched_into_current": (0.0, math.radians(4), 0.0, 0.0, 0.0, -0.05),
    "b_raised": (0.0, 0.0, 0.0, 0.0, 0.0, 0.1),
}
print("case                      min ssm [m]  min ssm_fluid [m]  min nesm [m]  reachable")
for name, post in cases.items():
    res = simulate_run(robot, [Segment("walk", gait_params(stride=(0.3, 0.0), posture=post), "4c", cycles=2)],
                       16, cur)
    a = res.arrays
    print(f"{name:<25} {a['ssm'].min():>11.3f}  {a['ssm_fluid'].min():>17.3f}  {a['nesm'].min():>12.3f}  "
          f"{bool(a['reachable'].all())}")
    plot_run(robot, a, res.gait_names, out / name, animate=False)
print(f"wrote {out}/<case>/*.png")
