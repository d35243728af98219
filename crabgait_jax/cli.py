"""``crabgait``: the command-line front end — the only module that parses flags and prints.

Bad input of any kind ends with one line on stderr naming the field and the value, exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from ._atomic import savez, write_text
from ._optional import require
from .config import ConfigError

EXIT_DONE, EXIT_NOT_A_SUCCESS, EXIT_BAD_INPUT = 0, 1, 2
EXIT_CODES = """exit codes:
  0  done
  1  a result that is not a success (an infeasible optimum, an unreachable run)
  2  bad input (a file, field, flag or value; one line on stderr names it), or a missing
     optional dependency"""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own errors: one line, exit 2
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _floats(text: str, n: int | None, flag: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        raise ConfigError(f"{flag} = {text!r}: expected {n or 'some'} comma-separated numbers") from None
    if n is not None and len(vals) != n:
        raise ConfigError(f"{flag} = {text!r}: expected {n} comma-separated numbers, got {len(vals)}")
    if not all(math.isfinite(v) for v in vals):
        raise ConfigError(f"{flag} = {text!r}: numbers must be finite")
    return vals


def _out_dir(path, flag: str = "--out", create: bool = True) -> Path:
    """Make (or reuse) the output folder ``path`` (``create=False``: only check that it could
    be); every way that can fail is one line naming the flag and the value."""
    p = Path(path)
    _no_file_above(p, flag, path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{flag} = {str(path)!r}: is a file, expected a folder")
    if not create:
        return p
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"{flag} = {str(path)!r}: cannot create the folder ({e.strerror or e})") from None
    if not os.access(p, os.W_OK | os.X_OK):
        raise ConfigError(f"{flag} = {str(path)!r}: the folder is not writable")
    return p


def _no_file_above(p: Path, flag: str, shown) -> None:
    for parent in p.parents:
        if parent.exists() and not parent.is_dir():
            raise ConfigError(f"{flag} = {str(shown)!r}: lies below the file {parent}, expected a folder there")


def _out_file(path, flag: str = "--out") -> Path:
    """Check that ``path`` can be written as a file (its folder made); one line otherwise."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{flag} = {str(path)!r}: is a directory, expected a file name")
    if p.name in ("", ".", ".."):
        raise ConfigError(f"{flag} = {str(path)!r}: expected a file name")
    _no_file_above(p, flag, path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"{flag} = {str(path)!r}: cannot create its folder ({e.strerror or e})") from None
    if not os.access(p.parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ConfigError(f"{flag} = {str(path)!r}: not writable")
    return p


def _positive(x: float, flag: str, strict=True) -> float:
    if not math.isfinite(x) or (x <= 0 if strict else x < 0):
        raise ConfigError(f"{flag} = {x!r}: expected a {'positive' if strict else 'non-negative'} finite number")
    return x


def _current_flag(text):
    """``--current SPEED,DIR_DEG`` → (speed m/s, direction rad), or None when not given."""
    if text is None:
        return None
    sp, dr = _floats(text, 2, "--current")
    _positive(sp, "--current speed", strict=False)
    return sp, math.radians(dr)


_PLATFORMS = ("cpu", "cuda", "gpu", "rocm", "tpu", "metal")
_STATE = {"cache": True, "cache_dir": None}


def _platform() -> str:
    """The JAX platform(s) the CLI runs on: ``JAX_PLATFORMS``, else ``CRABGAIT_PLATFORM``, else
    cpu (a comma-separated list is JAX's order of preference)."""
    env = "JAX_PLATFORMS" if os.environ.get("JAX_PLATFORMS") else "CRABGAIT_PLATFORM"
    value = os.environ.get(env) or "cpu"
    names = [v.strip() for v in value.split(",")]
    if not all(names) or any(n not in _PLATFORMS for n in names):
        raise ConfigError(f"{env} = {value!r}: expected one of {list(_PLATFORMS)} "
                          "(or a comma-separated list of them)")
    return ",".join(names)


def _setup_jax(x64: bool, cpu_devices: int | None = None):
    """Apply the platform choice, precision, CPU device count and the compile cache — all before
    JAX starts a backend (the package imports JAX, but a backend starts only on first use, so a
    configuration update still takes effect here; an environment variable set now would not)."""
    import jax

    plat = _platform()
    if jax.config.jax_platforms != plat:
        jax.config.update("jax_platforms", plat)
    jax.config.update("jax_enable_x64", bool(x64))
    if cpu_devices:
        jax.config.update("jax_num_cpu_devices", int(cpu_devices))
    if _STATE["cache"]:
        from .compile_cache import enable

        _STATE["cache_dir"] = enable()
    try:
        jax.devices()
    except (RuntimeError, AssertionError, ValueError) as e:  # JAX ends an unusable choice either way
        why = (str(e).splitlines() or ["not installed or no device"])[0]
        raise ConfigError(f"platform {plat!r} (JAX_PLATFORMS / CRABGAIT_PLATFORM): no such JAX "
                          f"backend here ({why})") from None
    return jax


def _host_devices(value: str, chunk_size: int) -> int | None:
    """``--host-devices``: the number of JAX CPU devices to split this machine into, or ``None``
    to leave JAX's own choice (``XLA_FLAGS`` already forcing a count; under ``auto``, another
    platform or a multi-host run)."""
    from .sweep import CALL_SETS

    n = None
    if value != "auto":
        try:
            n = int(value)
        except ValueError:
            n = 0
        if n < 1:
            raise ConfigError(f"--host-devices = {value!r}: expected a positive integer or 'auto'")
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return None
    if n is not None:
        return n
    if _platform() != "cpu" or os.environ.get("CRABGAIT_COORDINATOR"):
        return None
    from .provenance import usable_cores

    cores = usable_cores()
    # one device per core, but no more devices than a chunk has blocks of CALL_SETS sets
    return max(1, min(cores, chunk_size // CALL_SETS))


def _version_text() -> str:
    from .compile_cache import cache_dir, describe
    from .provenance import git_revision, versions

    v = versions()
    lines = [f"crabgait_jax {v.get('crabgait_jax')} (git {git_revision()})"]
    lines += [f"  {k} {val}" for k, val in v.items() if k != "crabgait_jax"]
    try:
        plat = _platform()
    except ConfigError as e:
        plat = f"invalid: {e}"
    lines.append(f"platform: {plat}")
    lines.append(describe(cache_dir() if _STATE["cache"] else None))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------
# demo: the kinematics demo
# ------------------------------------------------------------------------------------------

def cmd_demo(args) -> int:
    out = _out_dir(args.out)
    _setup_jax(True)
    import jax.numpy as jnp

    from . import forward_kinematics, load_robot, solve_ik, to_mjcf
    from .provenance import to_json

    robot = load_robot(args.robot)
    t0 = time.perf_counter()
    feet = np.asarray(forward_kinematics(robot, robot.q_nominal))
    print(f"robot {robot.name}: {len(robot.leg_names)} legs x 4 joints, "
          f"{float(robot.total_mass):.1f} kg in air, displaced volume {float(robot.total_volume):.3f} m^3")
    print("nominal stance feet in B [m]:")
    for i, n in enumerate(robot.leg_names):
        print(f"  leg {i + 1} ({n}): x={feet[i, 0]:+.4f} y={feet[i, 1]:+.4f} z={feet[i, 2]:+.4f}")
    from .ik import sample_workspace_q

    q = jnp.asarray(sample_workspace_q(robot, 256, seed=0))
    f = forward_kinematics(robot, q)
    res = solve_ik(robot, f)
    err = float(jnp.max(jnp.linalg.norm(forward_kinematics(robot, res.q) - f, axis=-1)))
    rate = float(jnp.mean(res.reachable))
    print(f"IK round trip q -> FK -> IK -> FK on {q.shape[0]} random stances: max foot error "
          f"{err:.2e} m, reachable {100 * rate:.1f} %")
    xml = to_mjcf(robot)
    write_text(out / f"{robot.name}.xml", xml)
    mujoco = require("mujoco", "checking the exported MJCF")

    m = mujoco.MjModel.from_xml_string(xml)
    print(f"MJCF: {out / (robot.name + '.xml')} ({m.njnt} joints, {m.nsite} foot sites, "
          f"{float(np.sum(m.body_mass)):.1f} kg)")
    summary = {"feet_nominal": feet, "ik_round_trip_max_error_m": err, "ik_reachable": rate,
               "mjcf": str(out / f"{robot.name}.xml"), "seconds": time.perf_counter() - t0}
    write_text(out / "demo.json", to_json(summary))
    return 0


def cmd_export_mjcf(args) -> int:
    out = _out_file(args.out)
    _setup_jax(True)
    from . import load_robot, to_mjcf

    robot = load_robot(args.robot)
    if args.dynamic:
        from .dynamics import load_dynamics

        xml = to_mjcf(robot, load_dynamics(args.robot))
    else:
        xml = to_mjcf(robot)
    mujoco = require("mujoco", "checking the exported MJCF")
    mujoco.MjModel.from_xml_string(xml)  # refuse to write a model MuJoCo cannot load
    write_text(out, xml)
    print(f"wrote {out}")
    return 0


# ------------------------------------------------------------------------------------------
# schedule
# ------------------------------------------------------------------------------------------

def cmd_schedule(args) -> int:
    from .gaits import get_schedule

    period = _positive(args.period, "--period")
    s = get_schedule(args.gait, args.motion, args.gaits)
    js = s.to_json(period)
    if args.json:
        print(json.dumps(js))
        return 0
    print(f"gait {s.gait} ({js['type']}), {s.motion}: L_pair = {js['L_pair']}, S = {js['S']}")
    print(f"{s.num_phases} phases x T = {period:g} s -> cycle {js['cycle_time']:g} s")
    for i, ph in enumerate(js["phases"]):
        what = f"swing legs {ph['swing']}" if ph["swing"] else "all feet down"
        body = f", body moves {ph['body_fraction'] * 100:.0f} % of the stride" if ph["body"] else ""
        print(f"  phase {i + 1}: S = {s.S[i]}: {what}{body}")
    return 0


# ------------------------------------------------------------------------------------------
# simulate
# ------------------------------------------------------------------------------------------

def _run_from_flags(args):
    from .gaits import MOTIONS, get_schedule
    from .run import Segment
    from .trajectory import gait_params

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
    from .config import MISSING, Ctx, read_toml
    from .gaits import MOTIONS, get_schedule
    from .params import read_values, to_model
    from .run import Segment

    raw = read_toml(path)
    ctx = Ctx(Path(path).name)
    ctx.table(raw, required=("segments",), optional=("robot", "samples_per_phase", "dt", "defaults",
                                                     "current", "gaits"))
    values = {}

    def read(c: Ctx, tbl, allowed_extra=()):
        return read_values(c, tbl, skip=allowed_extra, stride_vector=True)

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
    return segs, float(segs[0].params.period), spp, dt, robot, cur0, raw


def cmd_simulate(args) -> int:
    out = _out_file(args.out)
    _setup_jax(True)
    import jax.numpy as jnp

    from . import load_robot
    from .loads import Current
    from .run import save_run_npz, simulate_run, unreachable_report

    cfg_raw = None
    robot_name = args.robot
    cur = None
    spp = None
    dt = args.dt
    if args.config:
        segs, period, spp, dt_cfg, robot_name, cur, cfg_raw = _run_from_config(args.config, args)
        dt = dt if dt is not None else dt_cfg
    else:
        segs, period = _run_from_flags(args)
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
    res = simulate_run(robot, segs, spp, cur, gaits_path=args.gaits)
    wall = time.perf_counter() - t0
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
                                                    "direction_rad": float(cur.direction)}}
    a = res.arrays
    save_run_npz(out, robot, res, config)
    print(f"wrote {out}: {len(a['t'])} samples over {a['t'][-1]:.2f} s ({wall:.2f} s wall); "
          f"min ssm {np.min(a['ssm']):.3f} m, min ssm_fluid {np.min(a['ssm_fluid']):.3f} m, "
          f"min nesm {np.min(a['nesm']):.3f} m, min nesm_fluid {np.min(a['nesm_fluid']):.3f} m, "
          f"min force angle {np.degrees(np.min(a['force_angle'])):.1f} deg")
    return 0


def cmd_plot(args) -> int:
    _setup_jax(True)
    from . import load_robot
    from .plots import plot_run

    from .run import load_run_npz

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


# ------------------------------------------------------------------------------------------

class _Version(argparse._VersionAction):
    """argparse's version action, its text made when asked (it runs git and reads the cache)."""

    def __call__(self, parser, namespace, values, option_string=None):
        if getattr(namespace, "no_cache", False):
            _STATE["cache"] = False
        parser._print_message(_version_text() + "\n", sys.stdout)
        parser.exit()


_LIST_FLAGS = ("--current", "--stride", "--hold-posture", "--posture", "--centre")


def _join_negative_lists(argv: list[str]) -> list[str]:
    """``--current -1,0`` → ``--current=-1,0``: argparse takes a value that starts with ``-``
    and holds a comma for a flag; a comma-separated list of numbers never is one."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in _LIST_FLAGS and i + 1 < len(argv) and re.match(r"^-\.?\d", argv[i + 1]):
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        out.append(a)
        i += 1
    return out


def _common() -> argparse.ArgumentParser:
    """Options every subcommand takes (after its name as well as before it)."""
    c = argparse.ArgumentParser(add_help=False)
    c.add_argument("--no-cache", dest="sub_no_cache", action="store_true",
                   help="do not use the persistent compilation cache (also CRABGAIT_CACHE_DIR=off)")
    return c


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="crabgait", description="Static gaits of the subsea hexapod Crabster (CR200): "
                "kinematics, gaits, stability margins, sweeps, tuning, benchmarks.",
                epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action=_Version,
                   help="print package and dependency versions, the platform and the compile cache")
    p.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache (also CRABGAIT_CACHE_DIR=off)")
    sub = p.add_subparsers(dest="cmd", parser_class=_Parser, metavar="COMMAND")

    d = sub.add_parser("demo", parents=[_common()], help="kinematics demo: FK of the nominal stance, IK round trip, MJCF export")
    d.add_argument("--robot", default="cr200", help="robot TOML, or a shipped name (default cr200)")
    d.add_argument("--out", default="results/demo", help="output folder (default results/demo)")
    d.set_defaults(func=cmd_demo)

    e = sub.add_parser("export-mjcf", parents=[_common()], help="write the robot as a MuJoCo MJCF model")
    e.add_argument("--robot", default="cr200", help="robot TOML, or a shipped name (default cr200)")
    e.add_argument("--out", default="cr200.xml", help="MJCF file to write (default cr200.xml)")
    e.add_argument("--dynamic", action="store_true",
                   help="the replay model: free joint, floor, foot contacts, servos, touch sensors "
                        "(from the robot's [contact] and [servo] tables)")
    e.set_defaults(func=cmd_export_mjcf)

    s = sub.add_parser("schedule", parents=[_common()], help="print a gait's expanded cycle")
    s.add_argument("gait", help="gait name: 5d, 5c, 4d, 4c, 3d, 3c (or one of --gaits)")
    s.add_argument("--motion", default="straight", choices=["straight", "rotation"],
                   help="straight (omni-directional) or rotation walking (default straight)")
    s.add_argument("--json", action="store_true", help="print exactly one JSON object")
    s.add_argument("--period", type=float, default=2.0, help="phase time T [s] (default 2)")
    s.add_argument("--gaits", default=None, help="gaits TOML (default configs/gaits.toml)")
    s.set_defaults(func=cmd_schedule)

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

    for register in _EXTRA:
        register(sub)
    return p


def cmd_sweep(args) -> int:
    from .sweep import format_best_table, load_sweep_config, run_sweep

    cfg = load_sweep_config(args.config)
    _out_dir(args.out)
    cpu_devices = _host_devices(args.host_devices, cfg.chunk_size)
    from ._plot_worker import PlotWorkers
    from .sweep import default_plot_workers

    # started first: their matplotlib import runs beside JAX's start-up and the sweep
    with PlotWorkers(default_plot_workers()) as workers:
        _setup_distributed()
        _setup_jax(cfg.dtype == "float64", cpu_devices)
        progress = None if not args.quiet else False
        if os.environ.get("CI"):
            progress = False
        print(f"sweep {cfg.file}: {cfg.total} parameter sets ({len(cfg.gaits)} gaits x {cfg.per_gait}), "
              f"chunks of {cfg.chunk_size}, {cfg.dtype} -> {args.out}", flush=True)
        summary = run_sweep(cfg, args.out, overwrite=args.overwrite, progress=progress, plot_workers=workers)
    comp = sum(summary["compile_s"].values())
    if "best_feasible" not in summary:  # a multi-host run's other processes: process 0 reports
        print(f"process {os.environ.get('CRABGAIT_PROCESS_ID')}: {summary['computed_chunks']} chunks "
              f"computed with process 0, compile {comp:.1f} s, run {summary['run_s']:.1f} s")
        return 0
    print(f"done: {summary['computed_chunks']} of {summary['chunks']} chunks computed "
          f"({summary['chunks'] - summary['computed_chunks']} resumed), compile {comp:.1f} s, "
          f"run {summary['run_s']:.1f} s, wall {summary['wall_s']:.1f} s on {summary['devices']} device(s)")
    from .compile_cache import describe

    print(describe(_STATE["cache_dir"]))
    print(format_best_table(summary))
    plots = ", heatmaps/, pareto.png" if summary.get("plots") == "written" else ""
    if plots == "":
        print(f"crabgait sweep: {summary.get('plots')}", file=sys.stderr)
    print(f"wrote {Path(args.out) / 'results.npz'}, summary.json{plots}")
    return 0


def _setup_distributed():
    """Multi-host: CRABGAIT_COORDINATOR=host:port, CRABGAIT_NUM_PROCESSES, CRABGAIT_PROCESS_ID."""
    coord = os.environ.get("CRABGAIT_COORDINATOR")
    if coord:
        import jax

        vals = {}
        for name in ("CRABGAIT_NUM_PROCESSES", "CRABGAIT_PROCESS_ID"):
            text = os.environ.get(name, "")
            try:
                vals[name] = int(text)
            except ValueError:
                raise ConfigError(f"{name} = {text!r}: expected an integer (CRABGAIT_COORDINATOR "
                                  "is set, so this is a multi-host run)") from None
        n, i = vals["CRABGAIT_NUM_PROCESSES"], vals["CRABGAIT_PROCESS_ID"]
        if n < 1 or not 0 <= i < n:
            raise ConfigError(f"CRABGAIT_PROCESS_ID = {i}, CRABGAIT_NUM_PROCESSES = {n}: expected "
                              "0 <= id < number of processes")
        # a peer that dies is noticed by its missing heartbeats: every process then stops
        # (non-zero exit) within about this many seconds instead of waiting in a collective
        beat = os.environ.get("CRABGAIT_HEARTBEAT_S", "20")
        try:
            beat_s = int(beat)
        except ValueError:
            raise ConfigError(f"CRABGAIT_HEARTBEAT_S = {beat!r}: expected whole seconds") from None
        jax.distributed.initialize(coordinator_address=coord, num_processes=n, process_id=i,
                                   heartbeat_timeout_seconds=max(beat_s, 2))


def _register_sweep(sub):
    w = sub.add_parser("sweep", parents=[_common()], help="run (or resume) a parameter sweep: margins, heatmaps, Pareto fronts")
    w.add_argument("config", help="sweep TOML, or a shipped name (default, smoke)")
    w.add_argument("--out", required=True, help="results folder (resumes what is there)")
    w.add_argument("--overwrite", action="store_true", help="replace a sweep of another config in --out")
    w.add_argument("--quiet", action="store_true", help="no progress bar")
    w.add_argument("--host-devices", default="1", metavar="N|auto",
                   help="on CPU, split the machine into N JAX devices, each running its shard "
                        "(auto: one per core, at most chunk_size / 512; ignored when XLA_FLAGS "
                        "forces a device count, and auto is 1 for multi-host runs). Results are "
                        "bit-identical for any N. One device per core runs 1.3 x faster on 2 cores, "
                        "but each device compiles its own copy of the kernel (about 8 s per gait): "
                        "worth it past about 10^6 sets per gait")
    w.set_defaults(func=cmd_sweep)


def cmd_optimize(args) -> int:
    from ._plot_worker import PlotWorkers
    from .optimize import load_optimize_config
    from .sweep import default_plot_workers

    cfg = load_optimize_config(args.config)
    out = _out_dir(args.out)
    # the convergence plot is drawn by a worker process started now: its matplotlib import runs
    # beside JAX's start-up, its drawing beside the writing of the other files (≈ 1-2 s of a warm
    # run measured; a worker that cannot start or fails leaves the plot to this process)
    with PlotWorkers(min(default_plot_workers(), 1)) as workers:  # one plot: one worker
        _setup_jax(cfg.dtype == "float64")
        quiet = args.quiet or bool(os.environ.get("CI"))
        log = (lambda s: None) if quiet else (lambda s: print(s, flush=True))
        print(f"optimize {cfg.file}: {cfg.objective} on {cfg.margin}, {len(cfg.gaits)} gait(s), "
              f"{cfg.starts} starts x {cfg.steps} steps ({cfg.optimizer}, {cfg.schedule} lr "
              f"{cfg.learning_rate}) -> {out}", flush=True)
        code = _optimize_gaits(cfg, out, log, workers)
    print(f"wrote {out / 'best.json'}, history.npz, convergence.png, best_<gait>.npz")
    return code


def _optimize_gaits(cfg, out, log, workers) -> int:
    """:func:`cmd_optimize`'s work: each gait's optimisation and run file, then ``best.json``,
    ``history.npz`` and the convergence plot (by ``workers``, beside the files); the exit code."""
    from ._threads import in_thread
    from .optimize import optimize_gait
    from .provenance import provenance, to_json
    from .robot import load_robot
    from .run import save_run_npz

    results, hist = {}, {}
    robot = load_robot(cfg.robot)
    for g in cfg.gaits:
        r = optimize_gait(cfg, g, log)
        h, run = r.pop("history"), r.pop("run")
        for k, v in h.items():
            hist[f"{g}_{k}"] = v
        for k in ("all_params", "all_feasible", "all_objective_hard"):
            v = r.pop(k)
            if isinstance(v, dict):
                for name, arr in v.items():
                    hist[f"{g}_final_{name}"] = arr
            else:
                hist[f"{g}_{k.replace('all_', 'final_')}"] = v
        results[g] = r
        verdict = "feasible" if r["feasible"] else "NO FEASIBLE START: least-violating shown"
        print(f"{g}: {verdict}; speed {r['speed']:.4f} m/s, {cfg.margin}_min "
              f"{r['margins_hard_min'][cfg.margin]:.3f} m, params "
              + ", ".join(f"{k}={v:.4g}" for k, v in r["params"].items())
              + f" ({r['feasible_starts']}/{cfg.starts} starts feasible, {r['wall_s']:.1f} s)", flush=True)
        save_run_npz(out / f"best_{g}.npz", robot, run,
                     {"robot": cfg.robot, "from": "optimize", "gait": g, "params_si": r["params_si"],
                      "optimize_config": cfg.canonical(), "samples_per_phase": cfg.samples_per_phase})
    drawn = in_thread(workers.run, [("convergence", (out / "convergence.png", hist, list(cfg.gaits)), {})],
                      name="crabgait-plot")
    best = {"results": results, **provenance(cfg.canonical())}
    write_text(out / "best.json", to_json(best))
    savez(out / "history.npz", **hist)
    drawn.result()
    return 0 if all(r["feasible"] for r in results.values()) else 1


def _register_optimize(sub):
    o = sub.add_parser("optimize", parents=[_common()], help="tune gait parameters with optax under margin and joint constraints")
    o.add_argument("config", help="optimisation TOML, or a shipped name (speed, smoke)")
    o.add_argument("--out", required=True, help="results folder: best.json, history.npz, plots")
    o.add_argument("--quiet", action="store_true", help="no per-step progress lines")
    o.set_defaults(func=cmd_optimize)


def cmd_bench(args) -> int:
    _out_dir(args.out)
    _setup_jax(False)
    from .bench import format_table, run_bench

    res = run_bench(args.quick, args.out, log=lambda s: print(s, flush=True))
    print(format_table(res))
    m = res["machine"]
    print(f"machine: {m['platform']}, {m['cpu_count']} CPUs, JAX backend {m['jax_backend']}")
    print(f"wrote {Path(args.out) / 'bench.json'} and scaling.png")
    return 0


def _register_bench(sub):
    b = sub.add_parser("bench", parents=[_common()], help="side-by-side benchmark: FK, IK, pipeline, compile, scaling, devices")
    b.add_argument("--quick", action="store_true", help="small sizes (about 2.5 minutes on a 2-core CPU)")
    b.add_argument("--out", default="results/bench", help="output folder (default results/bench)")
    b.set_defaults(func=cmd_bench)


# ------------------------------------------------------------------------------------------
# replay / validate: the plan under rigid-body physics
# ------------------------------------------------------------------------------------------

def _replay_setup(backend: str, x64_cpu: bool):
    """Start JAX and resolve ``auto``: MuJoCo C on CPU (float64 loads), MJX when JAX runs on a GPU."""
    require("mujoco", "physics replay")
    jax = _setup_jax(False)
    from .replay import auto_backend

    resolved = auto_backend() if backend == "auto" else backend
    if resolved == "mujoco" and x64_cpu:
        jax.config.update("jax_enable_x64", True)
    return resolved


def cmd_replay(args) -> int:
    from .run import load_run_npz

    arrays = load_run_npz(args.run)
    cur = _current_flag(args.current)
    _positive(args.settle, "--settle", strict=False)
    backend = _replay_setup(args.backend, True)
    from .dynamics import load_dynamics
    from .plots import replay_plot
    from .provenance import provenance, to_json
    from .replay import ReplayModel, plan_from_run, replay
    from .robot import load_robot
    from .run import unreachable_report

    meta = arrays.get("meta") or {}
    robot_name = args.robot or (meta.get("config") or {}).get("robot") or "cr200"
    robot = load_robot(robot_name)
    bad = unreachable_report(robot, arrays, limit=1)
    if bad:
        raise ConfigError(f"{args.run}: an unreachable run ({bad[0]}): there is no planned motion "
                          "to replay")
    out = _out_dir(args.out)
    plan = plan_from_run(arrays, cur)
    model = ReplayModel(robot, load_dynamics(robot_name))
    t0 = time.perf_counter()
    rep = replay(model, [plan], backend, settle_s=args.settle)[0]
    wall = time.perf_counter() - t0
    keys = ("t", "body_pose", "body_pose_plan", "feet_ground", "feet_ground_plan", "contact_plan",
            "contact_force", "tipped", "slip_max", "slip_per_leg", "body_error_max",
            "attitude_error_max", "roll_pitch_max", "hull_clearance_min", "record_t",
            "record_body_pose", "record_contact_force")
    scalars = {k: (bool(rep[k]) if k == "tipped" else float(rep[k]))
               for k in ("tipped", "slip_max", "body_error_max", "attitude_error_max",
                         "roll_pitch_max", "hull_clearance_min")}
    summary = {**scalars, "backend": backend, "run": str(args.run), "robot": robot_name,
               "current": {"speed": plan.current_speed, "direction_rad": plan.current_direction},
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
    return 0


def cmd_validate(args) -> int:
    from .sweep import open_finished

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
    from .plots import calibration_plot
    from .provenance import provenance, to_json
    from .validate import validate_sweep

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
    print(f"wrote {out / 'validation.json'}, validation.npz, calibration.png")
    return 0


def _register_replay(sub):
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


_EXTRA: list = [_register_sweep, _register_optimize, _register_bench, _register_replay]


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_negative_lists(list(sys.argv[1:] if argv is None else argv)))
    _STATE["cache"] = not (args.no_cache or getattr(args, "sub_no_cache", False))
    if not getattr(args, "cmd", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"crabgait {args.cmd}: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except OSError as e:  # what the checks up front cannot see coming: a full disk, a lost mount
        what = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"crabgait {args.cmd}: {what}{e.strerror or e} (nothing half-written is kept)",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"crabgait {args.cmd}: interrupted", file=sys.stderr)
        return 130


def entry():
    """The ``crabgait`` program (and ``python -m crabgait_jax.cli``): :func:`main`, then the
    process ends without Python's teardown — tearing JAX's backend, LLVM's compiled code and the
    loaded modules down costs ≈ 0.35 s after the last file is written (measured on the default
    sweep), which a command-line user waits through for nothing. Every file a command writes is
    complete before ``main`` returns (atomic writes, joined threads, ended plot workers); the
    output streams are flushed here. The normal exit (atexit handlers, module teardown) is kept
    where something relies on it: while a thread other than a daemon is still running (a compile
    that an error cut short, whose compile-cache entry is written non-atomically: the normal exit
    waits for it), under a tracer, profiler or coverage, in a multi-host run (JAX shuts the
    coordination service down at exit), or with ``CRABGAIT_CLEAN_EXIT=1``."""
    import threading

    code = main()
    busy = [t for t in threading.enumerate()
            if t is not threading.main_thread() and t.is_alive() and not t.daemon]
    clean = (busy or os.environ.get("CRABGAIT_CLEAN_EXIT", "") not in ("", "0")
             or os.environ.get("CRABGAIT_COORDINATOR")
             or sys.gettrace() is not None or sys.getprofile() is not None or "coverage" in sys.modules)
    if clean:
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (``| head``): nothing more can be said
            pass
    os._exit(code)


if __name__ == "__main__":
    entry()
