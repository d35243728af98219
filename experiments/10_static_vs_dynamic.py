"""How often is the static verdict right? The default sweep (six gaits × 32 strides × 24 body
heights), then N of its sets (stratified: every gait, half feasible, half reachable-infeasible)
replayed under rigid-body physics in water (MuJoCo C; buoyancy and relative-velocity drag per
body) in a head-on current of 0, 0.5, 1.0, 1.5 and 2.0 m/s — the static verdicts recomputed under
each (beyond 1 m/s some sets fail a margin, not only a joint-speed limit).
A set is upset when it tips, a standing foot slips more than 5 cm, or it cannot follow the plan
(body 25 cm or 10° off it); a diverged replay is counted apart. Each current also says how well
"friction needed > [contact].friction" predicts which sets slid, per contact model: the verdict's,
the stiffness-weighted forces' own, and the least any distribution needs.

Prints the confusion table per current, the upset reasons, and the margins where the static
verdict starts to be wrong; writes ``static_vs_dynamic.json``, one ``validation_<speed>.npz`` per
current and ``calibration.png`` (upset rate against ssm_fluid_min and nesm_fluid_min).

    python experiments/10_static_vs_dynamic.py [N]        # N sets per current (default 240)
    # held out: other sets (another seed), other currents and directions, another folder
    python experiments/10_static_vs_dynamic.py 60 --seed 1 --currents 0.25,0.75,1.25 --direction 135 --tag held_out
"""

import argparse
import math
import time

import matplotlib.pyplot as plt
import numpy as np
from _common import out_dir

from crabgait_jax.io.provenance import provenance, to_json
from crabgait_jax.sweep import load_sweep_config, run_sweep
from crabgait_jax.physics.validate import validate_sweep

# float64 available: the runs' least-friction distribution (required_friction) needs it; the sweep
# itself is float32 (its config), as `make run`'s
ap = argparse.ArgumentParser()
ap.add_argument("n", nargs="?", type=int, default=240, help="sets per current")
ap.add_argument("--seed", type=int, default=0, help="which sets are picked")
ap.add_argument("--currents", default="0,0.5,1.0,1.5,2.0", help="m/s, comma-separated")
ap.add_argument("--direction", type=float, default=180.0, help="deg from +x of G (180: head-on)")
ap.add_argument("--tag", default="", help="a subfolder for this run's outputs")
args = ap.parse_args()
out = out_dir(__file__, x64=True)
sweep_dir = out / "sweep"
if args.tag:
    out = out / args.tag
    out.mkdir(exist_ok=True)
n = args.n
speeds = [float(v) for v in args.currents.split(",")]
t0 = time.perf_counter()
run_sweep(load_sweep_config("default"), sweep_dir, overwrite=True, progress=False)
print(f"default sweep: {time.perf_counter() - t0:.0f} s")
pooled = {"upset": [], "ssm_fluid_min": [], "nesm_fluid_min": []}
report = {"n_per_current": n, "currents_m_s": speeds, "direction_deg": args.direction, "seed": args.seed,
          "by_current": {}}
fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
for speed in speeds:
    t1 = time.perf_counter()
    summary, arrays = validate_sweep(sweep_dir, n, "mujoco", (speed, math.radians(args.direction)), cycles=2,
                                     seed=args.seed, log=lambda s: None)
    np.savez(out / f"validation_{speed:.2f}.npz", **arrays)
    c = summary["confusion"]
    feas, upset = arrays["static_feasible"], arrays["upset"]
    print(f"\ncurrent {speed:.2f} m/s toward {args.direction:.0f} deg: {summary['n']} sets, replay {summary['timing']['replay_s']:.0f} s "
          f"({summary['timing']['sim_s_per_wall_s']:.0f} simulated s per wall s), {time.perf_counter() - t1:.0f} s in all")
    print("                      dynamically stable   upset")
    print(f"  static feasible     {c['feasible_stable']:>18}   {c['feasible_upset']:>5}")
    print(f"  static infeasible   {c['infeasible_stable']:>18}   {c['infeasible_upset']:>5}")
    print(f"  agreement {100 * summary['agreement']:.0f} %; upset: {summary['upset_reasons']['tipped']} tipped, "
          f"{summary['upset_reasons']['slipped_only']} slipped only; outcomes {summary['outcomes']}")
    print("  'friction needed > [contact].friction' against 'a foot slid', per contact model: " + ", ".join(
        f"{k} {100 * v['agreement']:.1f} %" for k, v in summary["contact_models"].items()))
    sl = summary["servo_lag"]
    print(f"  servo lag beyond 5 deg, the kernel's against the replay's: {100 * sl['agreement']:.1f} % alike, "
          f"largest difference {math.degrees(sl['max_abs_difference_rad']):.2f} deg")
    for gname, g in summary["per_gait"].items():
        print(f"    {gname}: feasible {g['feasible_stable']} stable / {g['feasible_upset']} upset; "
              f"infeasible {g['infeasible_stable']} stable / {g['infeasible_upset']} upset")
    slip = arrays["slip_max"]
    for label, sel in (("feasible", feas), ("infeasible", ~feas)):
        if sel.any():
            print(f"  slip_max of statically {label} sets: median {100 * np.median(slip[sel]):.2f} cm, "
                  f"max {100 * slip[sel].max():.2f} cm; body error median "
                  f"{100 * np.median(arrays['body_error_max'][sel]):.1f} cm")
    lm = summary["largest_margin_upset"]
    if lm["ssm_fluid_min"] is not None:
        print(f"  largest static margins that still upset: ssm_fluid_min {lm['ssm_fluid_min']:.3f} m, "
              f"nesm_fluid_min {lm['nesm_fluid_min']:.3f} m")
    why = summary["infeasible_because"]
    mi = summary["margin_infeasible"]
    print(f"  statically infeasible because (a set may fail several): {why}; the sets failing a "
          f"margin: {mi['stable']} stable, {mi['upset']} upset")
    report["by_current"][f"{speed:.2f}"] = {**{k: summary[k] for k in (
        "n", "confusion", "agreement", "static_feasible_upset_rate", "per_gait", "upset_reasons", "outcomes",
        "contact_models", "servo_lag",
        "largest_margin_upset", "timing", "infeasible_because", "margin_infeasible")},
        "slip_median_m": {"feasible": float(np.median(slip[feas])) if feas.any() else None,
                          "infeasible": float(np.median(slip[~feas])) if (~feas).any() else None}}
    for k in pooled:
        pooled[k].append(arrays[k])
    for ax, k in zip(axes, ("ssm_fluid_min", "nesm_fluid_min")):
        ax.scatter(arrays[k], slip * 100, s=10, alpha=0.6, label=f"{speed:.2f} m/s")
for ax, k in zip(axes, ("ssm_fluid_min", "nesm_fluid_min")):
    ax.axhline(5.0, color="k", lw=0.8, ls="--")
    ax.axvline(0.0, color="grey", lw=0.8)
    ax.set_xlabel(f"{k} [m] (static)")
    ax.set_ylabel("slip_max [cm] (physics)")
    ax.set_yscale("log")
    ax.legend(title=f"current toward {args.direction:.0f} deg", fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(f"physics replay against {k}")
fig.suptitle(f"Static verdict against physics: {n} sets of the default sweep per current (dashed: the 5 cm slip limit)")
fig.tight_layout()
fig.savefig(out / "calibration.png", dpi=110)
# calibration over every replay: how often "margin > threshold" predicts "stable"
up = np.concatenate(pooled["upset"])
report["calibration"] = {"replays": int(up.size), "upset": int(up.sum())}
print(f"\ncalibration over all {up.size} replays ({up.sum()} upset):")
for k in ("ssm_fluid_min", "nesm_fluid_min"):
    m = np.concatenate(pooled[k])
    acc0 = float(np.mean((m > 0) == ~up))
    acc, th = max((float(np.mean((m > t) == ~up)), float(t)) for t in np.unique(m))
    report["calibration"][k] = {"accuracy_at_0": acc0, "best_threshold_m": th, "accuracy_at_best": acc,
                                "largest_upset_m": float(m[up].max()), "smallest_stable_m": float(m[~up].min())}
    print(f"  {k} > 0 predicts the physics in {100 * acc0:.1f} % of replays; > {th:.3f} m in "
          f"{100 * acc:.1f} % (upset up to {m[up].max():.3f} m, stable from {m[~up].min():.3f} m)")
report.update(provenance({"experiment": "10_static_vs_dynamic", "n": n, "seed": args.seed,
                         "currents": speeds, "direction_deg": args.direction}))
(out / "static_vs_dynamic.json").write_text(to_json(report))
print(f"\nwrote {out / 'static_vs_dynamic.json'}, calibration.png, validation_<speed>.npz "
      f"({time.perf_counter() - t0:.0f} s in all)")
