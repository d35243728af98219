"""How often is the static verdict right? Replay sets of a finished sweep under physics.

:func:`validate_sweep` picks ``n`` parameter sets of a sweep, stratified over its gaits and, within
each gait, half statically feasible and half infeasible (infeasible but reachable: a set whose
feet the IK cannot place has no motion to replay; the unreachable ones are counted, not
replayed). Each set is planned as a run of ``cycles`` cycles of its gait (the first starts from
standstill on the planned start pose, the rest are steady), its static verdict is the sweep
kernel's own (recomputed under the current the replay uses), and all runs are replayed in
batches (:func:`crabgait_jax.replay.replay`). Each replay's outcome is stable, slipped (a standing
foot beyond ``slip_limit``), tipped, lagged or diverged (:func:`crabgait_jax.replay.outcome`);
**upset** is slipped, tipped or lagged; a diverged replay is no verdict and is counted apart.

The result: the confusion counts of {static feasible, infeasible} × {dynamically stable, upset},
per gait as well, and per set the static margins beside the dynamic outcome, to see at what
margin the static verdict starts to be wrong.
"""

from __future__ import annotations

import time

import numpy as np

from ..physics.replay import OUTCOMES, SLIP_LIMIT, UPSETS, ReplayModel, plan_from_run, replay
from ..physics.replay import outcome as _outcome
from ..engine.pipeline import verdict_checks
from ..model.servo import LAG_LIMIT

__all__ = ["pick_sets", "validate_sweep", "CONFUSION_KEYS"]

CONFUSION_KEYS = ("feasible_stable", "feasible_upset", "infeasible_stable", "infeasible_upset")


def pick_sets(cfg, store, n: int, seed: int = 0):
    """``[(gait index, set index, stored feasible)]``: ``n`` sets spread evenly over the gaits,
    half feasible and half reachable-infeasible within each (the other pool fills a short one),
    drawn with a fixed seed; plus the count of unreachable sets per gait (never picked)."""
    rng = np.random.default_rng(seed)
    G = len(cfg.gaits)
    per = [n // G + (1 if g < n % G else 0) for g in range(G)]
    picks, unreachable = [], {}
    for gi, k in enumerate(per):
        m = store.read_gait(gi, ("feasible", "reachable"))
        feas = np.asarray(m["feasible"], bool)
        reach = np.asarray(m["reachable"], bool)
        unreachable[cfg.gaits[gi]] = int((~reach).sum())
        pools = [np.flatnonzero(feas), np.flatnonzero(~feas & reach)]
        want = [k - k // 2, k // 2]
        for a, b in ((0, 1), (1, 0)):
            if want[a] > pools[a].size:
                want[b] += want[a] - pools[a].size
                want[a] = pools[a].size
        want = [min(w, p.size) for w, p in zip(want, pools)]
        for pool, w, f in zip(pools, want, (True, False)):
            for i in np.sort(rng.choice(pool, size=w, replace=False)) if w else ():
                picks.append((gi, int(i), f))
    return picks, unreachable


def validate_sweep(sweep_dir, n: int, backend: str = "auto", current=None, cycles: int = 2,
                   seed: int = 0, slip_limit: float = SLIP_LIMIT, batch: int = 64,
                   settle_s: float = 1.0, log=None) -> tuple[dict, dict]:
    """Validate ``n`` sets of the finished sweep in ``sweep_dir``; ``current`` = (speed m/s,
    direction rad) replaces the sweep's own current (static verdicts recomputed under it).
    Returns (the ``validation.json`` dict, the ``validation.npz`` arrays)."""

    from ..model.dynamics import load_dynamics
    from ..model.robot import load_robot
    from ..sweep import open_finished

    log = log or (lambda s: None)
    t0 = time.perf_counter()
    cfg, store, _ = open_finished(sweep_dir)
    picks, unreachable = pick_sets(cfg, store, n, seed)
    if not picks:
        raise ValueError("no set to validate: the sweep has no reachable set")
    robot = load_robot(cfg.robot)
    rows = _plan_picks(cfg, robot, picks, current, cycles, log)
    t_plan = time.perf_counter() - t0
    model = ReplayModel(robot, load_dynamics(cfg.robot), cfg.ground.heightmap)
    t1 = time.perf_counter()
    dyn = _replay_rows(model, rows, backend, batch, settle_s, log)
    t_replay = time.perf_counter() - t1
    sim_s = sum(settle_s + r["plan"].duration for r in rows)
    feas = np.array([bool(r["static"]["feasible"]) for r in rows])
    outcome = np.array([_outcome(d, slip_limit) for d in dyn])
    diverged = outcome == "diverged"
    tipped = np.array([bool(d["tipped"]) for d in dyn]) & ~diverged
    slip = np.array([float(d["slip_max"]) for d in dyn])
    upset = np.isin(outcome, UPSETS)
    gidx = np.array([r["gait"] for r in rows])
    margins = {k: np.array([float(r["static"][k]) for r in rows])
               for k in ("ssm_min", "ssm_fluid_min", "nesm_fluid_min", "nesm_min", "speed",
                         "joint_speed_ratio", "mu_required_max", "torque_ratio_max", "joint_lag_max")}
    within = np.array([bool(r["static"]["within_limits"]) for r in rows])
    # why a set is statically infeasible (a set may fail several criteria), by the checks of its
    # verdict: a margin, or the joint speeds (the predicted tracking error under "contact", the
    # planned speeds under "margins")
    checks = verdict_checks({**margins, "reachable": np.ones(len(rows), bool), "within_limits": within},
                            cfg.verdict, float(robot.friction), xp=np)
    margin_fail = ~(checks["ssm"] & checks["ssm_fluid"])
    speed_fail = ~checks["joint_lag" if cfg.verdict == "contact" else "joint_speed"]
    summary = {
        "n": len(rows), "requested": int(n),
        **_confusion_summary(cfg, feas[~diverged], upset[~diverged], tipped[~diverged], (slip > slip_limit)[~diverged],
                             gidx[~diverged], {k: v[~diverged] for k, v in margins.items()}, within[~diverged],
                             margin_fail[~diverged], speed_fail[~diverged]),
        "outcomes": {k: int((outcome == k).sum()) for k in OUTCOMES},
        "diverged_not_judged": int(diverged.sum()),
        "unreachable_not_replayed": unreachable,
        "backend": dyn[0]["backend"], "slip_limit_m": slip_limit, "cycles": cycles, "seed": seed,
        "settle_s": settle_s,
        "contact_models": _contact_models([r for r, dv in zip(rows, diverged) if not dv],
                                          (slip > slip_limit)[~diverged], float(robot.friction)),
        "servo_lag": _lag_models(margins["joint_lag_max"], np.array([float(d["joint_error_max"]) for d in dyn])),
        "current": None if current is None else {"speed": current[0], "direction_rad": current[1]},
        "sweep": str(sweep_dir), "sweep_file": cfg.file,
        "timing": {"plan_s": t_plan, "replay_s": t_replay, "simulated_s": sim_s,
                   "sim_s_per_wall_s": sim_s / max(t_replay, 1e-9)},
    }
    arrays = {
        "gait": gidx, "gait_names": np.array(cfg.gaits), "index": np.array([r["index"] for r in rows]),
        "static_feasible": feas, "stored_feasible": np.array([r["stored_feasible"] for r in rows]),
        "within_limits": within, "margin_infeasible": margin_fail,
        **margins,
        "slip_max": slip, "tipped": tipped, "upset": upset, "outcome": outcome, "diverged": diverged,
        **{f"run_{k}_max": np.array([r[f"run_{k}_max"] for r in rows]) for k in _RUN_CONTACT},
        **{k: np.array([float(d[k]) for d in dyn]) for k in _REPLAY_ERRORS},
        "current_speed": np.array([r["values"]["current_speed"] for r in rows]),
        "current_direction": np.array([r["values"]["current_direction"] for r in rows]),
    }
    for a in cfg.axes:
        arrays[a.canonical] = np.array([r["values"][a.canonical] for r in rows])
    return summary, arrays


# the replay's own figures of each set, kept in the validation arrays
_REPLAY_ERRORS = ("target_lag_max", "joint_error_max", "body_error_max", "attitude_error_max", "roll_pitch_max")


def _replay_rows(model, rows: list, backend: str, batch: int, settle_s: float, log) -> list:
    """The replays of the planned ``rows`` in batches of ``batch`` worlds, logging progress."""
    dyn = []
    for lo in range(0, len(rows), batch):
        dyn += replay(model, [r["plan"] for r in rows[lo:lo + batch]], backend, settle_s=settle_s)
        log(f"replayed {min(lo + batch, len(rows))} of {len(rows)} sets")
    return dyn


def _plan_picks(cfg, robot, picks: list, current, cycles: int, log) -> list:
    """Each picked set's values, static metrics (the sweep's kernel, under ``current`` where given)
    and replay plan (two cycles from standstill, planned in the sweep's precision)."""
    from ..engine.params import terrain_of, to_model
    from ..engine.run import Segment, simulate_run
    from ..sweep import evaluate_sets, set_values

    robot_plan = robot.astype(cfg.dtype)  # planned in the sweep's precision
    rows = []  # per pick: gait, index, values, static metrics, plan
    for gi in range(len(cfg.gaits)):
        mine = [p for p in picks if p[0] == gi]
        if not mine:
            continue
        idx = np.array([p[1] for p in mine])
        full = set_values(cfg, idx)
        if current is not None:
            full["current_speed"][:] = current[0]
            full["current_direction"][:] = current[1]
        static = evaluate_sets(cfg, gi, full)
        for j, (g, i, stored) in enumerate(mine):
            one = {k: np.asarray(v[j], cfg.dtype) for k, v in full.items()}
            gp, cur = to_model(one, np.dtype(cfg.dtype))
            # the sweep's ground: its slope direction relative to the set's walking direction
            ground = terrain_of(one, gp.stride, cfg.ground.heightmap, np.dtype(cfg.dtype)) if cfg.on_terrain else None
            res = simulate_run(robot_plan, [Segment("walk", gp, cfg.gaits[gi], cfg.motion, cycles)],
                               cfg.samples_per_phase, cur, terrain=ground, attitude=cfg.ground.attitude)
            plan = plan_from_run(res.arrays, (float(full["current_speed"][j]),
                                              float(full["current_direction"][j])), ground)
            rows.append(dict(gait=gi, index=i, stored_feasible=stored,
                             **{f"run_{k}_max": float(np.max(res.arrays[k])) for k in _RUN_CONTACT},
                             values={k: float(v[j]) for k, v in full.items()},
                             static={k: np.asarray(v[j]) for k, v in static.items()},
                             plan=plan))
        log(f"planned {len(mine)} sets of gait {cfg.gaits[gi]}")
    return rows


_RUN_CONTACT = ("mu_required", "mu_optimal", "mu_stiffness", "torque_ratio")  # per sample in a planned run


def _contact_models(rows: list, slid, friction: float) -> dict:
    """Which contact-force model predicts the replay: per model — ``verdict``: the verdict's
    (normal forces from the legs' stiffness, tangential at the sliding limit), ``stiffness``: the
    stiffness-weighted forces alone, ``optimal``: the least friction any distribution needs —
    over the planned runs, the share of sets where "needs more than ``friction``" equals "a
    standing foot slid beyond the slip limit" (``slid``; the diverged left out)."""
    import jax

    out = {}
    for name, key in (("verdict", "run_mu_required_max"), ("stiffness", "run_mu_stiffness_max"),
                      ("optimal", "run_mu_optimal_max")):
        if name == "optimal" and not jax.config.jax_enable_x64:  # its cone programme needs float64
            out[name] = {"agreement": float("nan"), "skipped": "needs float64 (jax_enable_x64)"}
            continue
        slides = np.array([r[key] > friction for r in rows])
        out[name] = {"agreement": float((slides == slid).mean()),
                     "predicted_slide_slid": int((slides & slid).sum()),
                     "predicted_slide_held": int((slides & ~slid).sum()),
                     "predicted_hold_slid": int((~slides & slid).sum()),
                     "predicted_hold_held": int((~slides & ~slid).sum())}
    return out


def _lag_models(static, replayed) -> dict:
    """The sweep kernel's predicted joint tracking error (``joint_lag_max``: the targets' lag and
    the servos' own, two periodic cycles at the plan's samples) against the replay's simulated
    one (``joint_error_max``: every record of the planned run from standstill): the share of sets
    where both say alike whether it exceeds ``LAG_LIMIT``, and the largest difference, rad."""
    return {"agreement": float(((static > LAG_LIMIT) == (replayed > LAG_LIMIT)).mean()),
            "max_abs_difference_rad": float(np.max(np.abs(static - replayed), initial=0.0)),
            "limit_rad": LAG_LIMIT}


def _confusion_summary(cfg, feas, upset, tipped, slipped, gidx, margins: dict, within, margin_fail,
                       speed_fail) -> dict:
    """The static verdict against the physics: the confusion (all sets and per gait), the
    agreement, why the infeasible sets are infeasible, and the largest margins that still upset."""

    def confusion(sel):
        return {"feasible_stable": int((sel & feas & ~upset).sum()),
                "feasible_upset": int((sel & feas & upset).sum()),
                "infeasible_stable": int((sel & ~feas & ~upset).sum()),
                "infeasible_upset": int((sel & ~feas & upset).sum())}

    wrong_feasible = feas & upset
    return {
        "confusion": confusion(np.ones(len(feas), bool)),
        "agreement": float(((feas & ~upset) | (~feas & upset)).mean()),
        "static_feasible_upset_rate": float(wrong_feasible.sum() / max(feas.sum(), 1)),
        "per_gait": {g: {**confusion(gidx == gi), "n": int((gidx == gi).sum())}
                     for gi, g in enumerate(cfg.gaits)},
        "upset_reasons": {"tipped": int(tipped.sum()), "slipped_only": int((~tipped & slipped).sum())},
        "infeasible_because": {
            "margin": int((~feas & margin_fail).sum()), "joint_speed": int((~feas & speed_fail).sum()),
            "joint_speed_only": int((~feas & speed_fail & ~margin_fail & within).sum()),
            "joint_limits": int((~feas & ~within).sum())},
        "margin_infeasible": {"stable": int((margin_fail & ~upset).sum()),
                              "upset": int((margin_fail & upset).sum())},
        "largest_margin_upset": {k: (float(margins[k][wrong_feasible].max()) if wrong_feasible.any() else None)
                                 for k in ("ssm_fluid_min", "nesm_fluid_min")},
    }
