"""The steepest walkable slope per gait: uphill, downhill and across, in still water and in a
0.5 and 1.0 m/s current flowing down and up the slope — the static verdict (the sweep kernel on
a plane, ``verdict = "contact"``) and MuJoCo replays side by side.

Each gait walks its default parameters (stride 0.3 m, T = 2 s, lift 0.2 m, body 0.6 m above the
ground under it) on a plane rising at ``slope`` toward ``heading`` relative to the walking
direction (0 uphill, 90 across with the ground rising to the left, 180 downhill), with the body
parallel to the ground (``attitude = "follow"``) and, for comparison, level (the paper's). The
static limit is the steepest slope of a 0.5° ladder up to which every rung is feasible, at 24
headings. The replays (``--replay-gaits``, two cycles from standstill, MuJoCo C) climb a 2.5° ladder
about the static limit at the three headings; their limit is the steepest rung up to which every
rung is stable (none slipped, tipped, lagged or diverged).

Prints the limits per gait, heading and current; writes ``slope_limits.json`` and
``slope_limits.png`` (the static limit against heading per gait, the replays' as markers).

    python experiments/11_slope_limits.py                          # every gait, static and replayed (≈ 17 min)
    python experiments/11_slope_limits.py --replay-gaits 3c,4c,5c  # fewer replays
    python experiments/11_slope_limits.py --plot-only              # redraw the figure from the json
"""

import argparse
import json
import math
import time

import matplotlib.pyplot as plt
import numpy as np
from _common import out_dir

from crabgait_jax.engine.params import PARAMS, terrain_of, to_model
from crabgait_jax.engine.run import Segment, simulate_run
from crabgait_jax.io.provenance import provenance, to_json
from crabgait_jax.model.dynamics import load_dynamics
from crabgait_jax.model.robot import load_robot
from crabgait_jax.physics.replay import ReplayModel, plan_from_run, replay
from crabgait_jax.sweep import evaluate_sets
from crabgait_jax.sweep.config import parse_sweep_config

ap = argparse.ArgumentParser()
ap.add_argument("--replay-gaits", default="all", help="gaits replayed (comma-separated, or all)")
ap.add_argument("--cycles", type=int, default=2, help="cycles per replay")
ap.add_argument("--plot-only", action="store_true", help="redraw slope_limits.png from slope_limits.json")
args = ap.parse_args()
out = out_dir(__file__, x64=True)
GAITS = ["5d", "5c", "4d", "4c", "3d", "3c"]
replay_gaits = GAITS if args.replay_gaits == "all" else args.replay_gaits.split(",")
SLOPES = np.arange(0.0, 45.5, 0.5)  # deg
HEADINGS = np.arange(0.0, 360.0, 15.0)  # deg: where the ground rises, from the walking direction
NAMED = {"uphill": 0.0, "across": 90.0, "downhill": 180.0}
# current conditions: (speed m/s, flowing "down" or "up" the slope)
CURRENTS = [(0.0, "still"), (0.5, "down"), (1.0, "down"), (0.5, "up"), (1.0, "up")]
t0 = time.perf_counter()


def config(attitude):
    return parse_sweep_config({"gaits": GAITS, "samples_per_phase": 16, "kernel": "shared",
                               "axes": {"slope_deg": {"values": [0.0, 10.0]}},
                               "terrain": {"attitude": attitude}}, "11_slope_limits")


def flow(heading_deg, kind):
    """Where the water flows to in G: the slope rises toward the heading (the walking direction is +x)."""
    return math.radians(heading_deg + (180.0 if kind == "down" else 0.0))


def sets(speed, kind):
    """Every slope × heading under one current: flat SI values (n,)."""
    s, h = np.meshgrid(SLOPES, HEADINGS, indexing="ij")
    full = {k: np.full(s.size, spec.default) for k, spec in PARAMS.items()}
    full["slope"] = np.radians(s.ravel())
    full["slope_direction"] = np.radians(h.ravel())
    full["current_speed"][:] = speed
    full["current_direction"] = np.array([flow(v, kind) for v in h.ravel()])
    return full


def limit(ok_by_slope, slopes):
    """The steepest slope up to which every rung is ok (NaN where the first is not)."""
    bad = np.flatnonzero(~ok_by_slope)
    if bad.size and bad[0] == 0:
        return float("nan")
    return float(slopes[bad[0] - 1] if bad.size else slopes[-1])


def plot(static, replayed, agreement, path):
    """The static limit against heading per gait, one panel per current; the replays' as markers."""
    fig, grid = plt.subplots(2, 3, figsize=(13.5, 8), sharey=True)
    axes = [grid[0, 0], grid[0, 1], grid[0, 2], grid[1, 1], grid[1, 2]]
    colors = dict(zip(GAITS, plt.cm.viridis(np.linspace(0, 0.9, len(GAITS)))))
    for ax, (speed, kind) in zip(axes, CURRENTS):
        for g in GAITS:
            ax.plot(HEADINGS, static[("follow", g, speed, kind)], color=colors[g], label=g)
            ax.plot(HEADINGS, static[("level", g, speed, kind)], color=colors[g], ls=":", lw=1)
            for name, hd in NAMED.items():
                rp = replayed.get((g, speed, kind, name))
                if rp is not None and rp["limit_deg"] is not None and not np.isnan(rp["limit_deg"]):
                    ax.plot([hd], [rp["limit_deg"]], "o", color=colors[g], mfc="none", ms=7)
        ax.set_title("still water" if speed == 0 else f"{speed:.1f} m/s flowing {kind} the slope")
        ax.set_xlabel("ground rises toward, from the walking direction [deg]\n(0 uphill, 90 across, 180 downhill)",
                      fontsize=8)
        ax.set_xticks(range(0, 361, 90))
        ax.tick_params(labelleft=True)
        ax.grid(alpha=0.3)
    for ax in (axes[0], axes[3]):
        ax.set_ylabel("steepest walkable slope [deg]")
    key = grid[1, 0]
    for g in GAITS:
        key.plot([], [], color=colors[g], label=f"{g}: body parallel to the ground")
    key.plot([], [], color="grey", ls=":", label="the same, body level (the paper's)")
    key.plot([], [], "o", color="grey", mfc="none", label="replayed limit (MuJoCo, 2.5° ladder)")
    key.legend(loc="center", fontsize=9, frameon=False)
    key.axis("off")
    key.text(0.5, 0.02, f"static vs replay, rung by rung: {100 * agreement['agreement']:.0f} % agree;\n"
             f"{agreement['static_feasible_upset']} of {agreement['static_feasible']} feasible rungs upset",
             ha="center", transform=key.transAxes, fontsize=9)
    fig.suptitle("CR200: the steepest slope each gait walks (static contact verdict, body parallel to the ground)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if args.plot_only:  # the figures back from the report
    rep = json.loads((out / "slope_limits.json").read_text())
    static = {tuple(k.split("/")[:2]) + (float(k.split("/")[2]), k.split("/")[3]): v
              for k, v in rep["static_limit_deg"].items()}
    replayed = {(g, float(s_), k, n): v for key_, v in rep["replay"].items() for g, s_, k, n in [key_.split("/")]}
    plot(static, replayed, rep["agreement"], out / "slope_limits.png")
    print(f"wrote {out / 'slope_limits.png'}")
    raise SystemExit(0)

static = {}
why = {}
for attitude in ("follow", "level"):
    cfg = config(attitude)
    for gi, g in enumerate(GAITS):
        for speed, kind in CURRENTS:
            m = evaluate_sets(cfg, gi, sets(speed, kind))
            feas = m["feasible"].astype(bool).reshape(len(SLOPES), len(HEADINGS))
            static[(attitude, g, speed, kind)] = [limit(feas[:, j], SLOPES) for j in range(len(HEADINGS))]
            if attitude == "follow":  # what stops it at the limit, uphill/across/downhill
                mu = m["mu_required_max"].reshape(feas.shape)
                for name, hd in NAMED.items():
                    j = int(np.flatnonzero(HEADINGS == hd)[0])
                    lim = static[(attitude, g, speed, kind)][j]
                    k = 0 if np.isnan(lim) else min(int(round(lim / 0.5)) + 1, len(SLOPES) - 1)
                    fails = []
                    for key, bad in (("friction", mu[k, j] > 0.6), ("ssm", m["ssm_min"].reshape(feas.shape)[k, j] <= 0),
                                     ("ssm_fluid", m["ssm_fluid_min"].reshape(feas.shape)[k, j] <= 0),
                                     ("reach", ~m["reachable"].astype(bool).reshape(feas.shape)[k, j]),
                                     ("joint_limits", ~m["within_limits"].astype(bool).reshape(feas.shape)[k, j]),
                                     ("torque", m["torque_ratio_max"].reshape(feas.shape)[k, j] > 1),
                                     ("lag", m["joint_lag_max"].reshape(feas.shape)[k, j] > math.radians(5))):
                        if bad:
                            fails.append(key)
                    why[(g, speed, kind, name)] = fails
print(f"static limits: {time.perf_counter() - t0:.0f} s")

# replays: a 2.5 deg ladder about the static limit at the three named headings
robot = load_robot("cr200")
model = ReplayModel(robot, load_dynamics("cr200"))
t1 = time.perf_counter()
jobs = []
for g in replay_gaits:
    for speed, kind in CURRENTS:
        for name, hd in NAMED.items():
            j = int(np.flatnonzero(HEADINGS == hd)[0])
            lim = static[("follow", g, speed, kind)][j]
            centre = 0.0 if np.isnan(lim) else 2.5 * round(lim / 2.5)
            for s in np.arange(max(centre - 5.0, 0.0), min(centre + 5.0, 47.5) + 1e-9, 2.5):
                jobs.append((g, speed, kind, name, hd, float(s)))
plans, keep = [], []
for g, speed, kind, name, hd, s in jobs:
    one = {k: np.asarray(spec.default) for k, spec in PARAMS.items()}
    one.update(slope=np.asarray(math.radians(s)), slope_direction=np.asarray(math.radians(hd)),
               current_speed=np.asarray(speed), current_direction=np.asarray(flow(hd, kind)))
    gp, cur = to_model(one)
    ground = terrain_of(one, gp.stride)
    res = simulate_run(robot, [Segment("walk", gp, g, "straight", args.cycles)], 16, cur, terrain=ground,
                       attitude="follow")
    if not res.arrays["reachable"].all():
        keep.append(None)  # no motion to replay: not walkable
        continue
    keep.append(len(plans))
    plans.append(plan_from_run(res.arrays, (speed, flow(hd, kind)), ground))
t_plan = time.perf_counter() - t1
outcomes = []
for lo in range(0, len(plans), 64):
    outcomes += [r["outcome"] for r in replay(model, plans[lo:lo + 64], "mujoco")]
t_replay = time.perf_counter() - t1 - t_plan
print(f"{len(plans)} replays of {len(jobs)} rungs: planning {t_plan:.0f} s, replay {t_replay:.0f} s")
rungs = {}
for (g, speed, kind, name, hd, s), k in zip(jobs, keep):
    rungs.setdefault((g, speed, kind, name), []).append((s, "unreachable" if k is None else outcomes[k]))
replayed = {}
for key, lst in rungs.items():
    lst.sort()
    ok = np.array([o == "stable" for _, o in lst])
    bad = np.flatnonzero(~ok)
    first = lst[0][0]
    if bad.size == 0:
        replayed[key] = {"limit_deg": lst[-1][0], "note": "stable on every rung (the ladder's top)"}
    elif bad[0] == 0:
        replayed[key] = {"limit_deg": float("nan") if first == 0.0 else None,
                         "note": f"not stable at the lowest rung ({first:g} deg: {lst[0][1]})"}
    else:
        replayed[key] = {"limit_deg": lst[bad[0] - 1][0], "note": f"{lst[bad[0]][0]:g} deg: {lst[bad[0]][1]}"}
    replayed[key]["rungs"] = lst

# the static verdict against the replays, rung by rung: feasible (at or below the static limit)
# against stable
agree = feasible = feasible_upset = 0
for (g, speed, kind, name), rp in replayed.items():
    lim = static[("follow", g, speed, kind)][int(np.flatnonzero(HEADINGS == NAMED[name])[0])]
    for s, o in rp["rungs"]:
        ok = bool(not np.isnan(lim) and s <= lim)
        agree += ok == (o == "stable")
        feasible += ok
        feasible_upset += ok and o != "stable"
n_rungs = sum(len(rp["rungs"]) for rp in replayed.values())
agreement = {"rungs": n_rungs, "agreement": agree / max(n_rungs, 1), "static_feasible": feasible,
             "static_feasible_upset": feasible_upset,
             "outcomes": {o: sum(1 for rp in replayed.values() for _, x in rp["rungs"] if x == o)
                          for o in ("stable", "slipped", "tipped", "lagged", "diverged", "unreachable")}}
report = {"agreement": agreement, "slopes_deg": SLOPES.tolist(), "headings_deg": HEADINGS.tolist(), "currents": CURRENTS,
          "static_limit_deg": {f"{a}/{g}/{s}/{k}": v for (a, g, s, k), v in static.items()},
          "static_limited_by": {f"{g}/{s}/{k}/{n}": v for (g, s, k, n), v in why.items()},
          "replay": {f"{g}/{s}/{k}/{n}": v for (g, s, k, n), v in replayed.items()},
          "timing_s": {"total": time.perf_counter() - t0, "replay_planning": t_plan, "replay": t_replay},
          **provenance({"experiment": "11_slope_limits", "cycles": args.cycles, "replay_gaits": replay_gaits})}
(out / "slope_limits.json").write_text(to_json(report))

# the table
print(f"\n{'gait':4s} {'current':>12s} " + " ".join(f"{n:>22s}" for n in NAMED))
for g in GAITS:
    for speed, kind in CURRENTS:
        cells = []
        for name, hd in NAMED.items():
            j = int(np.flatnonzero(HEADINGS == hd)[0])
            st = static[("follow", g, speed, kind)][j]
            lv = static[("level", g, speed, kind)][j]
            rp = replayed.get((g, speed, kind, name))
            rtxt = "" if rp is None else (" r  -" if rp["limit_deg"] is None or np.isnan(rp["limit_deg"])
                                          else f" r{rp['limit_deg']:4.1f}")
            cells.append(f"s{st:4.1f} (lvl {lv:4.1f}){rtxt}")
        cur = "still" if speed == 0 else f"{speed:.1f} {kind}"
        print(f"{g:4s} {cur:>12s} " + " ".join(f"{c:>22s}" for c in cells))
print("s: static limit with the body following the ground (deg), lvl: with a level body, r: replayed")
print(f"static verdict against the replays, rung by rung: {100 * agreement['agreement']:.0f} % of {n_rungs} agree; "
      f"{feasible_upset} of {feasible} statically feasible rungs upset; outcomes {agreement['outcomes']}")

plot(static, replayed, agreement, out / "slope_limits.png")
print(f"wrote {out / 'slope_limits.json'}, slope_limits.png ({time.perf_counter() - t0:.0f} s)")
