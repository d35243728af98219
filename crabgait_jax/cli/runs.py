"""``crabgait simulate`` and ``plot``: runs of segments (gaits, transitions, posture) to a run
``.npz``, and its pictures."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
import numpy as np
from ..io.config import ConfigError
from .common import EXIT_NOT_A_SUCCESS, _common, _current_flag, _floats, _out_dir, _out_file, _positive, _setup_jax


def _run_from_flags(args):
    from ..gait.gaits import MOTIONS, get_schedule
    from ..engine.run import Segment
    from ..gait.trajectory import gait_params

    period = _positive(args.period, "--period")
    lift = _positive(args.lift, "--lift")
    height = _positive(args.body_height, "--body-height")
    stride = _floats(args.stride, 2, "--stride")
    if not math.isfinite(args.turn):
        raise ConfigError(f"--turn = {args.turn!r}: expected a finite number (deg per cycle)")
    hold = _floats(args.hold_posture, 6, "--hold-posture")
    hold = [math.radians(v) for v in hold[:3]] + hold[3:]
    centre = _floats(args.centre, 3, "--centre")
    base = dict(stride=stride, turn=math.radians(args.turn), period=period, lift=lift,
                body_height=height, posture=hold, centre=centre)
    if args.posture:
        segs = []
        for text in args.posture:
            v = _floats(text, 6, "--posture")
            post = [math.radians(x) for x in v[:3]] + v[3:]
            segs.append(Segment("posture", gait_params(**{**base, "posture": post})))
        return segs, period
    if not args.gait:
        raise ConfigError("--gait: required (or --posture for a posture-only run, or --config)")
    if args.cycles < 1:
        raise ConfigError(f"--cycles = {args.cycles}: expected at least 1")
    segs = []
    entries = [(args.gait, args.cycles, args.motion)]
    for text in args.then or []:
        parts = text.split(":")
        if len(parts) not in (2, 3):
            raise ConfigError(f"--then = {text!r}: expected GAIT:CYCLES or GAIT:CYCLES:MOTION")
        try:
            n = int(parts[1])
        except ValueError:
            raise ConfigError(f"--then = {text!r}: cycles {parts[1]!r} is not an integer") from None
        if n < 1:
            raise ConfigError(f"--then = {text!r}: expected at least 1 cycle")
        motion = parts[2] if len(parts) == 3 else "straight"
        if motion not in MOTIONS:
            raise ConfigError(f"--then = {text!r}: motion {motion!r} is not one of {list(MOTIONS)}")
        entries.append((parts[0], n, motion))
    for g, n, motion in entries:
        get_schedule(g, motion, args.gaits)  # validates the name
        # straight segments walk the stride without turning; rotation segments turn in place
        prm = {**base, "turn": 0.0} if motion == "straight" else {**base, "stride": [0.0, 0.0]}
        segs.append(Segment("walk", gait_params(**prm), g, motion, n))
    return segs, period


def _run_from_config(path, args):
    from ..io.config import MISSING, Ctx, read_toml
    from ..gait.gaits import MOTIONS, get_schedule
    from ..engine.ground import FLAT, read_terrain
    from ..engine.params import TERRAIN_PARAMS, read_values, to_model
    from ..engine.run import Segment

    raw = read_toml(path)
    ctx = Ctx(Path(path).name)
    ctx.table(raw, required=("segments",), optional=("robot", "samples_per_phase", "dt", "defaults",
                                                     "current", "gaits", "terrain"))
    values = {}

    def read(c: Ctx, tbl, allowed_extra=()):
        v = read_values(c, tbl, skip=allowed_extra, stride_vector=True)
        for k in tbl:
            if k.removesuffix("_deg") in TERRAIN_PARAMS:
                c.sub(k).fail(tbl[k], "the ground is the run's, not a segment's: set it in [terrain] (slope_deg, "
                                      "slope_direction_deg in G) or with --slope")
        return v

    if "defaults" in raw:
        values.update(read(ctx.sub("defaults"), raw["defaults"]))
    if "current" in raw:
        values.update(read(ctx.sub("current"), raw["current"]))
    segs_raw = raw["segments"]
    if not isinstance(segs_raw, list) or not segs_raw:
        ctx.sub("segments").fail(segs_raw, "expected a non-empty array of [[segments]] tables")
    segs = []
    for i, s in enumerate(segs_raw):
        sc = ctx.sub("segments").sub(i + 1)
        if not isinstance(s, dict):
            sc.fail(s, "expected a table")
        kind = sc.sub("kind").string(s.get("kind", "walk"), ("walk", "posture"))
        v = {**values, **read(sc, s, allowed_extra=("kind", "gait", "motion", "cycles"))}
        gp, cur = to_model(v)
        if kind == "posture":
            segs.append(Segment("posture", gp))
            continue
        if "gait" not in s:
            sc.sub("gait").fail(MISSING, "missing required field")
        motion = sc.sub("motion").string(s.get("motion", "straight"), MOTIONS)
        cycles = sc.sub("cycles").integer(s.get("cycles", 1), lo=1)
        try:
            get_schedule(s["gait"], motion, args.gaits)
        except ConfigError as e:
            sc.sub("gait").fail(s["gait"], str(e).split(": ", 1)[-1])
        segs.append(Segment("walk", gp, s["gait"], motion, cycles))
    spp = raw.get("samples_per_phase")
    dt = raw.get("dt")
    if spp is not None:
        spp = ctx.sub("samples_per_phase").integer(spp, lo=1, hi=10000)
    elif dt is not None:
        dt = ctx.sub("dt").number(dt, positive=True)
    robot = raw.get("robot", args.robot)
    _, cur0 = to_model(values)
    ground = read_terrain(ctx.sub("terrain"), raw["terrain"], Path(path).parent) if "terrain" in raw else FLAT
    return segs, float(segs[0].params.period), spp, dt, robot, cur0, raw, ground


def cmd_simulate(args) -> int:
    out = _out_file(args.out)
    _setup_jax(True)
    import jax.numpy as jnp

    from .. import load_robot
    from ..model.loads import Current
    from ..engine.run import save_run_npz, simulate_run, unreachable_report

    cfg_raw = None
    robot_name = args.robot
    cur = None
    spp = None
    dt = args.dt
    from ..engine.ground import FLAT, parse_slope_flag

    ground = FLAT
    if args.config:
        segs, period, spp, dt_cfg, robot_name, cur, cfg_raw, ground = _run_from_config(args.config, args)
        dt = dt if dt is not None else dt_cfg
    else:
        segs, period = _run_from_flags(args)
    ground = _ground_flags(args, ground, parse_slope_flag)
    if args.current is not None:
        sp, dr = _current_flag(args.current)
        cur = Current(jnp.asarray(sp), jnp.asarray(dr))
    if spp is None:
        if dt is None:
            spp = 16
        else:
            _positive(dt, "--dt")
            if dt > period:
                raise ConfigError(f"--dt = {dt!r}: longer than the period T = {period!r} s")
            spp = max(1, int(round(period / dt)))
    robot = load_robot(robot_name)
    t0 = time.perf_counter()
    res = simulate_run(robot, segs, spp, cur, gaits_path=args.gaits, terrain=ground.terrain(),
                       attitude=ground.attitude)
    wall = time.perf_counter() - t0
    _check_on_map(ground, res.arrays)
    bad = unreachable_report(robot, res, limit=0)
    for line in bad:
        print(f"crabgait simulate: {line}", file=sys.stderr)
    if bad and not args.allow_unreachable:
        print("crabgait simulate: unreachable poses (no file written; --allow-unreachable writes it "
              "anyway)", file=sys.stderr)
        return EXIT_NOT_A_SUCCESS
    config = {"robot": robot_name, "robot_fingerprint": robot.fingerprint(),
              "samples_per_phase": spp, "argv": sys.argv[1:], "run_config": cfg_raw,
              "segments": [{"kind": s.kind, "gait": s.gait, "motion": s.motion, "cycles": s.cycles,
                            "params": {k: np.asarray(v).tolist() for k, v in vars(s.params).items()}}
                           for s in segs],
              "current": None if cur is None else {"speed": float(cur.speed),
                                                    "direction_rad": float(cur.direction)},
              "terrain": None if ground.flat else ground.describe()}
    a = res.arrays
    save_run_npz(out, robot, res, config)
    print(f"wrote {out}: {len(a['t'])} samples over {a['t'][-1]:.2f} s ({wall:.2f} s wall); "
          f"min ssm {np.min(a['ssm']):.3f} m, min ssm_fluid {np.min(a['ssm_fluid']):.3f} m, "
          f"min nesm {np.min(a['nesm']):.3f} m, min nesm_fluid {np.min(a['nesm_fluid']):.3f} m, "
          f"min force angle {np.degrees(np.min(a['force_angle'])):.1f} deg, "
          f"max required friction {np.max(a['mu_required']):.3f} (of {float(robot.friction):.2f}; the least "
          f"any distribution needs {np.max(a['mu_optimal']):.3f}), max torque ratio {np.max(a['torque_ratio']):.3f}; "
          f"friction and torque limits met together by some distribution at "
          f"{int(np.sum(a['friction_torque_ok']))} of {len(a['t'])} samples")
    return 0


def _ground_flags(args, ground, parse_slope_flag):
    """The run's ground: the config's ``[terrain]``, its plane replaced by ``--slope`` and its
    attitude by ``--attitude`` where given."""
    import dataclasses

    if getattr(args, "slope", None) is not None:
        g = parse_slope_flag(args.slope)
        ground = dataclasses.replace(ground, slope=g.slope, direction=g.direction)
    if getattr(args, "attitude", None) is not None:
        ground = dataclasses.replace(ground, attitude=args.attitude)
    return ground


def _check_on_map(ground, arrays):
    """Refuse a run whose feet leave its height map (one line naming leg, time and position)."""
    from ..model.terrain import outside_map

    hm = ground.heightmap
    if hm is None:
        return
    f = arrays["feet_ground"]
    out = outside_map(hm, f[..., 0], f[..., 1])
    if out.any():
        k, leg = np.argwhere(out)[0]
        x0, x1, y0, y1 = hm.extent()
        raise ConfigError(f"terrain.heightmap = {hm.source!r}: leg {leg + 1}'s foot is planned at "
                          f"({f[k, leg, 0]:.3f}, {f[k, leg, 1]:.3f}) m at t = {arrays['t'][k]:.3f} s, outside the map "
                          f"(x {x0:g} to {x1:g} m, y {y0:g} to {y1:g} m; {int(out.sum())} foot samples outside)")


def cmd_plot(args) -> int:
    _setup_jax(True)
    from .. import load_robot
    from ..viz.plots import plot_run

    from ..engine.run import load_run_npz

    _out_dir(args.out, create=False)
    arrays = load_run_npz(args.run)
    meta = arrays.pop("meta")
    robot_name = args.robot or (meta.get("config") or {}).get("robot") or "cr200"
    robot = load_robot(robot_name)
    out = _out_dir(args.out)
    paths = plot_run(robot, arrays, [str(x) for x in arrays["gait_names"]], out,
                     animate=not args.no_animation)
    for p in paths:
        print(f"wrote {p}")
    return 0


def register(sub):
    m = sub.add_parser("simulate", parents=[_common()], help="simulate a run (segments of gaits, posture) to .npz")
    m.add_argument("--config", help="run TOML with [[segments]] (see configs/runs/)")
    m.add_argument("--robot", default="cr200", help="robot TOML, or a shipped name (default cr200)")
    m.add_argument("--gaits", default=None, help="gaits TOML (default configs/gaits.toml)")
    m.add_argument("--gait", help="gait of the first segment: 5d, 5c, 4d, 4c, 3d, 3c")
    m.add_argument("--motion", default="straight", choices=["straight", "rotation"],
                   help="motion of the first segment (default straight)")
    m.add_argument("--cycles", type=int, default=1, help="cycles of the first segment (default 1)")
    m.add_argument("--then", action="append", metavar="G:N[:MOTION]",
                   help="a further segment (repeatable), e.g. 4c:1 or 3c:2:rotation")
    m.add_argument("--stride", default="0.3,0.0", metavar="X,Y", help="m per cycle (default 0.3,0)")
    m.add_argument("--turn", type=float, default=15.0, metavar="DEG",
                   help="turn per cycle of rotation segments [deg] (default 15); straight segments do not turn")
    m.add_argument("--period", type=float, default=2.0, metavar="T", help="phase time [s]")
    m.add_argument("--lift", type=float, default=0.2, metavar="H", help="foot lift [m]")
    m.add_argument("--body-height", type=float, default=0.6, metavar="Z", help="body height [m]")
    m.add_argument("--hold-posture", default="0,0,0,0,0,0", metavar="R,P,Y,X,Y,Z",
                   help="posture held while walking (deg, m)")
    m.add_argument("--posture", action="append", metavar="R,P,Y,X,Y,Z",
                   help="posture-only run: move to this posture (deg, m) over one period; repeatable")
    m.add_argument("--centre", default="0,0,0", metavar="X,Y,Z", help="rotation centre R in B [m]")
    m.add_argument("--current", default=None, metavar="SPEED,DIR_DEG",
                   help="current speed [m/s] and direction it flows to [deg from +x, CCW]")
    m.add_argument("--slope", default=None, metavar="DEG,DIR_DEG",
                   help="walk on a plane through G's origin rising at DEG toward DIR_DEG (from +x of G, CCW); "
                        "replaces the config's [terrain] plane")
    m.add_argument("--attitude", default=None, choices=["level", "follow"],
                   help="the body on terrain: level (default, the paper's) or parallel to the feet's ground")
    m.add_argument("--dt", type=float, default=None, help="sample interval [s] (default T/16)")
    m.add_argument("--out", default="run.npz", help="run file to write (default run.npz)")
    m.add_argument("--allow-unreachable", action="store_true",
                   help="write the run even where the IK finds no pose (exit 0 then)")
    m.set_defaults(func=cmd_simulate)

    pl = sub.add_parser("plot", parents=[_common()], help="plot a run .npz: gait diagram, joint 2, stick figures, GIF")
    pl.add_argument("run", help="a run .npz written by crabgait simulate")
    pl.add_argument("--out", default="plots", help="output folder (default plots)")
    pl.add_argument("--robot", default=None, help="robot TOML or name (default: the run's own)")
    pl.add_argument("--no-animation", action="store_true", help="skip the GIF (the slowest part)")
    pl.set_defaults(func=cmd_plot)
