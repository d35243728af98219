"""The fastest safe walk as the head-on current rises from 0 to 1.5 m/s (CR200's design current):
for each current the optimiser tunes stride, period, body height, pitch and surge of 5c, 4c and 3c
under ssm_fluid_min >= 0.35 m (a floor the current can make binding); we print the fastest feasible gait and the body height, pitch and
surge it chose — the paper's crouch-and-lean-into-the-current strategy, found by gradient. Run
twice: under the ``ssm_fluid`` floor and under the same floor on ``nesm_fluid`` (the energy margin
of the weight, buoyancy and drags), both on the complete, limit-aware IK; each row prints both
margins of the optimum, and the contact verdict's ratios (the optimiser's default verdict: the
feet must hold on ``[contact].friction``, the joints within their torque limits, the servo targets
within 5° of the plan)."""

import copy
import json
import math
import sys

from _common import out_dir

from crabgait_jax.optimize import optimize_gait, parse_optimize_config

out = out_dir(__file__, x64=False)
base = {
    "robot": "cr200", "gaits": ["5c", "4c", "3c"], "objective": "max_speed", "margin": "ssm_fluid",
    "margin_floor": 0.35, "starts": 64, "steps": 80, "seed": 0, "samples_per_phase": 8,
    "dtype": "float32", "optimizer": {"name": "adam", "learning_rate": 0.08, "schedule": "cosine"},
    "fixed": {"lift": 0.2, "current_direction_deg": 180.0},
    "bounds": {"stride": [0.05, 0.8], "period": [0.6, 3.0], "body_height": [0.45, 0.8],
               "pitch_deg": [-8.0, 8.0], "surge": [-0.2, 0.2]},
}
# the floors: ssm_fluid 0.35 m; nesm_fluid 0.15 m, about the same share of the default sweep's
# best margins (3c: ssm_fluid_min 0.384 m, nesm_fluid_min 0.178 m)
FLOORS = {"ssm_fluid": 0.35, "nesm_fluid": 0.15}
print("margin      current [m/s]  gait  speed [m/s]  body height [m]  pitch [deg]  surge [m]  "
      "ssm_fluid_min [m]  nesm_fluid_min [m]  mu_required  torque_ratio  lag [deg]")
rows = []
MARGINS = sys.argv[1:] or ["ssm_fluid", "nesm_fluid"]  # e.g. `python 09_current_strategy.py nesm_fluid`
for margin, v in [(mg, v) for mg in MARGINS for v in (0.0, 0.5, 1.0, 1.5)]:
    raw = copy.deepcopy(base)
    raw["margin"] = margin
    raw["margin_floor"] = FLOORS[margin]
    raw["fixed"]["current_speed"] = v
    cfg = parse_optimize_config(raw, f"{margin}_current_{v}")
    best = None
    for g in cfg.gaits:
        r = optimize_gait(cfg, g)
        rows.append({"margin": margin, "current_speed": v, "gait": g, "feasible": r["feasible"], "speed": r["speed"],
                     "params": r["params"], "margins_hard_min": r["margins_hard_min"], "contact": r["contact"],
                     "wall_s": r["wall_s"]})
        if r["feasible"] and (best is None or r["speed"] > best["speed"]):
            best = r
    if best is None:
        print(f"{margin:<10}  {v:>13.1f}  no feasible gait")
        continue
    p = best["params"]
    print(f"{margin:<10}  {v:>13.1f}  {best['gait']:>4}  {best['speed']:>11.4f}  {p['body_height']:>15.3f}  "
          f"{p['pitch_deg']:>11.2f}  {p['surge']:>9.3f}  {best['margins_hard_min']['ssm_fluid']:>17.3f}  "
          f"{best['margins_hard_min']['nesm_fluid']:>18.3f}  {best['contact']['mu_required_max']:>11.3f}  "
          f"{best['contact']['torque_ratio_max']:>12.3f}  {math.degrees(best['contact']['joint_lag_max']):>9.2f}")
name = "summary.json" if sys.argv[1:] == [] else f"summary_{'_'.join(MARGINS)}.json"
(out / name).write_text(json.dumps(rows, indent=2))
print(f"wrote {out / name} (every gait at every current)")
