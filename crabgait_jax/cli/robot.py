"""``crabgait demo``, ``export-mjcf`` and ``schedule``: the robot model and a gait's cycle."""

from __future__ import annotations

import json
import time
import numpy as np
from ..io.atomic import write_text
from ..io.optional import require
from .common import _common, _out_dir, _out_file, _positive, _setup_jax


def cmd_demo(args) -> int:
    out = _out_dir(args.out)
    _setup_jax(True)
    import jax.numpy as jnp

    from .. import forward_kinematics

    from .. import load_robot

    from .. import solve_ik

    from .. import to_mjcf
    from ..io.provenance import to_json

    robot = load_robot(args.robot)
    t0 = time.perf_counter()
    feet = np.asarray(forward_kinematics(robot, robot.q_nominal))
    print(f"robot {robot.name}: {len(robot.leg_names)} legs x 4 joints, "
          f"{float(robot.total_mass):.1f} kg in air, displaced volume {float(robot.total_volume):.3f} m^3")
    print("nominal stance feet in B [m]:")
    for i, n in enumerate(robot.leg_names):
        print(f"  leg {i + 1} ({n}): x={feet[i, 0]:+.4f} y={feet[i, 1]:+.4f} z={feet[i, 2]:+.4f}")
    from ..model.ik import sample_workspace_q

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
    from .. import load_robot
    from .. import to_mjcf

    robot = load_robot(args.robot)
    if args.dynamic:
        from ..model.dynamics import load_dynamics

        xml = to_mjcf(robot, load_dynamics(args.robot))
    else:
        xml = to_mjcf(robot)
    mujoco = require("mujoco", "checking the exported MJCF")
    mujoco.MjModel.from_xml_string(xml)  # refuse to write a model MuJoCo cannot load
    write_text(out, xml)
    print(f"wrote {out}")
    return 0


def cmd_schedule(args) -> int:
    from ..gait.gaits import get_schedule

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


def register(sub):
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
