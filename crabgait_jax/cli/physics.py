"""``crabgait replay`` and ``validate``: planned runs and a finished sweep's sets under
rigid-body physics."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
import numpy as np
from ..io.atomic import savez, write_text
from ..io.optional import require
from ..io.config import ConfigError
from .common import _common, _current_flag, _out_dir, _positive, _setup_jax


def _replay_setup(backend: str, x64_cpu: bool):
    """Start JAX and resolve ``auto``: MuJoCo C on CPU (float64 loads), MJX when JAX runs on a GPU."""
    require("mujoco", "physics replay")
    jax = _setup_jax(False)
    from ..physics.replay import auto_backend

    resolved = auto_backend() if backend == "auto" else backend
    if resolved == "mujoco" and x64_cpu:
        jax.config.update("jax_enable_x64", True)
    return resolved


def cmd_replay(args) -> int:
    from ..engine.run import load_run_npz

    cur = _current_flag(args.current)  # the flags first: refused before any file is read
    _positive(args.settle, "--settle", strict=False)
    arrays = load_run_npz(args.run)
    backend = _replay_setup(args.backend, True)
    from ..model.dynamics import load_dynamics
    from ..viz.plots import replay_plot
    from ..io.provenance import provenance, to_json
    from ..physics.replay import ReplayModel, heightmap_of, plan_from_run, replay
    from ..model.robot import load_robot
    from ..engine.run import unreachable_report

    meta = arrays.get("meta") or {}
    robot_name = args.robot or (meta.get("config") or {}).get("robot") or "cr200"
    robot = load_robot(robot_name)
    bad = unreachable_report(robot, arrays, limit=1)
    if bad:
        raise ConfigError(f"{args.run}: an unreachable run ({bad[0]}): there is no planned motion "
                          "to replay")
    out = _out_dir(args.out)
    plan = plan_from_run(arrays, cur)
    if plan.ground is not None and backend == "mjx":
        raise ConfigError(f"{args.run}: walks on terrain ({meta['config']['terrain']}); the MJX replay runs on the "
                          "level floor only: use --backend mujoco")
    model = ReplayModel(robot, load_dynamics(robot_name), heightmap_of(plan.ground))
    t0 = time.perf_counter()
    rep = replay(model, [plan], backend, settle_s=args.settle)[0]
    wall = time.perf_counter() - t0
    keys = ("t", "body_pose", "body_pose_plan", "feet_ground", "feet_ground_plan", "contact_plan",
            "contact_force", "tipped", "diverged", "slip_max", "slip_per_leg", "body_error_max",
            "attitude_error_max", "roll_pitch_max", "hull_clearance_min", "record_t",
            "record_body_pose", "record_contact_force")
    scalars = {k: (bool(rep[k]) if k in ("tipped", "diverged") else float(rep[k]))
               for k in ("tipped", "diverged", "slip_max", "body_error_max", "attitude_error_max",
                         "roll_pitch_max", "hull_clearance_min")}
    summary = {**scalars, "outcome": rep["outcome"], "backend": backend, "run": str(args.run), "robot": robot_name,
               "current": {"speed": plan.current_speed, "direction_rad": plan.current_direction},
               "terrain": (meta.get("config") or {}).get("terrain"),
               "settle_s": args.settle, "duration_s": plan.duration, "wall_s": wall,
               "contact_force_mean_sum_N": float(np.mean(np.sum(rep["contact_force"], 1))),
               **provenance({"run_meta": meta.get("config"), "argv": sys.argv[1:]})}
    savez(out / "replay.npz", **{k: np.asarray(rep[k]) for k in keys},
          leg_names=np.array(robot.leg_names), meta=np.array(to_json(summary)))
    write_text(out / "summary.json", to_json(summary))
    replay_plot(out / "replay.png", rep, title=f"Replay of {Path(args.run).name} ({backend}, current "
                f"{plan.current_speed:.2f} m/s to {math.degrees(plan.current_direction):.0f} deg)")
    print(f"replayed {plan.duration:.2f} s (+{args.settle:.2f} s settling) on {backend} in {wall:.1f} s: "
          f"tipped {scalars['tipped']}, slip_max {scalars['slip_max'] * 100:.2f} cm, body error max "
          f"{scalars['body_error_max'] * 100:.2f} cm, attitude error max "
          f"{math.degrees(scalars['attitude_error_max']):.2f} deg, feet carry "
          f"{summary['contact_force_mean_sum_N']:.0f} N")
    print(f"wrote {out / 'replay.npz'}, summary.json, replay.png")
    if rep["outcome"] == "diverged":
        print(f"{args.run}: the replay diverged (the integration is not physics: its servo gains, armature "
              "and timestep, [servo] in the robot TOML, cannot be integrated stably): no verdict", file=sys.stderr)
        return 1
    print(f"outcome: {rep['outcome']}")
    return 0


def cmd_validate(args) -> int:
    from ..sweep import open_finished

    open_finished(args.sweep_dir)  # a bad folder is one line before anything starts
    if args.sample < 1:
        raise ConfigError(f"--sample = {args.sample}: expected at least 1 set")
    if args.cycles < 1:
        raise ConfigError(f"--cycles = {args.cycles}: expected at least 1")
    _positive(args.slip_limit, "--slip-limit")
    if args.batch < 1:
        raise ConfigError(f"--batch = {args.batch}: expected at least 1 world per batch")
    cur = _current_flag(args.current)
    out = _out_dir(args.out)
    backend = _replay_setup(args.backend, False)
    from ..viz.plots import calibration_plot
    from ..io.provenance import provenance, to_json
    from ..physics.validate import validate_sweep

    log = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    summary, arrays = validate_sweep(args.sweep_dir, args.sample, backend, cur, args.cycles,
                                     args.seed, args.slip_limit, batch=args.batch, log=log)
    summary.update(provenance({"argv": sys.argv[1:]}))
    write_text(out / "validation.json", to_json(summary))
    savez(out / "validation.npz", **arrays, meta=np.array(to_json(summary)))
    calibration_plot(out / "calibration.png",
                     {k: arrays[k] for k in ("ssm_fluid_min", "nesm_fluid_min")}, arrays["upset"],
                     arrays["static_feasible"],
                     title=f"Static verdict against physics ({summary['n']} sets, {backend})")
    c = summary["confusion"]
    print(f"validated {summary['n']} sets on {backend}: static feasible -> stable {c['feasible_stable']}, "
          f"upset {c['feasible_upset']}; static infeasible -> stable {c['infeasible_stable']}, "
          f"upset {c['infeasible_upset']} (agreement {summary['agreement'] * 100:.0f} %)")
    o = summary["outcomes"]
    print("outcomes: " + ", ".join(f"{k} {v}" for k, v in o.items())
          + (" (diverged: not physics, left out of the agreement)" if o["diverged"] else ""))
    cm = summary["contact_models"]
    print("friction needed > [contact].friction against the replay: " + ", ".join(
        f"{k} {100 * v['agreement']:.1f} %" for k, v in cm.items()))
    sl = summary["servo_lag"]
    print(f"servo lag beyond 5 deg, the kernel's against the replay's: {100 * sl['agreement']:.1f} % alike "
          f"(largest difference {math.degrees(sl['max_abs_difference_rad']):.2f} deg)")
    print(f"wrote {out / 'validation.json'}, validation.npz, calibration.png")
    return 0


def register(sub):
    r = sub.add_parser("replay", parents=[_common()],
                       help="replay a simulate run under rigid-body physics in water (MuJoCo C or MJX)")
    r.add_argument("run", help="a run .npz written by crabgait simulate")
    r.add_argument("--out", required=True, help="folder: replay.npz, summary.json, replay.png")
    r.add_argument("--backend", default="auto", choices=["auto", "mujoco", "mjx"],
                   help="mujoco (C, threads), mjx (JAX) or auto: MJX when JAX sees a GPU, else MuJoCo C")
    r.add_argument("--current", default=None, metavar="SPEED,DIR_DEG",
                   help="current speed [m/s] and direction it flows to [deg]; default: the run's own")
    r.add_argument("--robot", default=None, help="robot TOML or name (default: the run's own)")
    r.add_argument("--settle", type=float, default=1.0, metavar="S",
                   help="seconds to settle on the start pose before tracking the plan (default 1)")
    r.set_defaults(func=cmd_replay)
    v = sub.add_parser("validate", parents=[_common()],
                       help="replay sets of a finished sweep: how often the static verdict is right")
    v.add_argument("sweep_dir", help="a finished crabgait sweep folder")
    v.add_argument("--sample", type=int, required=True, metavar="N",
                   help="sets to validate, stratified over gaits and feasible / infeasible")
    v.add_argument("--out", required=True, help="folder: validation.json, validation.npz, calibration.png")
    v.add_argument("--backend", default="auto", choices=["auto", "mujoco", "mjx"],
                   help="mujoco (C, threads), mjx (JAX, vmap over worlds) or auto (MJX on a GPU)")
    v.add_argument("--current", default=None, metavar="SPEED,DIR_DEG",
                   help="replace the sweep's current (static verdicts are recomputed under it)")
    v.add_argument("--cycles", type=int, default=2, help="cycles per replayed run (default 2: start-up and steady)")
    v.add_argument("--slip-limit", type=float, default=0.05, metavar="M",
                   help="a standing foot drifting further is an upset (default 0.05 m)")
    v.add_argument("--seed", type=int, default=0, help="seed of the stratified pick (default 0)")
    v.add_argument("--batch", type=int, default=64, metavar="W",
                   help="worlds replayed together (default 64; memory grows with W x run length)")
    v.add_argument("--quiet", action="store_true", help="no progress lines")
    v.set_defaults(func=cmd_validate)
