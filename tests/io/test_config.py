"""Robot config validation: every malformed file is refused with one line naming file, field,
value and expectation; the CLI prints that line and exits 2 without a traceback."""

import copy
import math
import subprocess
import sys
import tomllib

import pytest

from crabgait_jax.io.config import ConfigError, config_dir
from crabgait_jax.model.robot import robot_from_dict

RAW = tomllib.loads((config_dir() / "robot" / "cr200.toml").read_text())


def _mutate(fn):
    raw = copy.deepcopy(RAW)
    fn(raw)
    return raw


def _set(path, value):
    def f(raw):
        node = raw
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
    return f


def _del(path):
    def f(raw):
        node = raw
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]
    return f


CASES = [
    # (id, mutation, expected substrings)
    ("missing field", _del(["body", "mass"]), ["cr200.toml: body.mass", "missing"]),
    ("wrong type", _set(["body", "mass"], "heavy"), ["body.mass = 'heavy'", "expected a number"]),
    ("wrong length", _set(["body", "com"], [0.0, 0.0]), ["body.com = [0.0, 0.0]", "expected 3 numbers"]),
    ("nan", _set(["body", "volume"], math.nan), ["body.volume = nan", "finite"]),
    ("inf", _set(["water", "density"], math.inf), ["water.density = inf", "finite"]),
    ("negative mass", _set(["body", "mass"], -5.0), ["body.mass = -5.0", "positive"]),
    ("negative link length", lambda r: r["legs"][2].__setitem__(
        "dh", [[0.0, 0.0, -0.15, 1.5707963267948966], [0.0, 0.0, 0.5, 0.0], [0.0, 0.0, 0.75, 0.0],
               [0.0, 0.0, 0.15, 0.0]]), ["legs[3].dh[1]", "negative link length"]),
    ("limits crossed", lambda r: r["legs"][2].__setitem__(
        "joint_limits", [[-1.0, 1.0], [1.2, 0.4], [-2.8, -0.6], [-1.6, 1.2]]),
     ["cr200.toml: legs[3].joint_limits[2] = [1.2, 0.4]: lower limit above upper"]),
    ("nominal outside limits", lambda r: r["legs"][0].__setitem__(
        "nominal_q", [0.0, 1.5, -2.0, -0.35]), ["legs[1].nominal_q[2] = 1.5", "outside joint limits"]),
    ("duplicate leg id", lambda r: r["legs"][1].__setitem__("id", 1), ["legs[2].id = 1", "duplicate"]),
    ("unknown key", _set(["body", "colour"], "yellow"), ["body.colour = 'yellow'", "unknown key"]),
    ("unknown top-level key", _set(["wheels"], 4), ["wheels = 4", "unknown key"]),
    ("wrong leg count", lambda r: r["legs"].pop(), ["legs", "expected 6 [[legs]] tables, got 5"]),
    ("negative speed limit", _set(["leg_defaults", "joint_speed_limits"], [0.8, -0.8, 0.8, 1.0]),
     ["leg_defaults.joint_speed_limits[2] = -0.8", "positive"]),
    ("bad ik rule", _set(["ik", "rule"], "magic"), ["ik.rule = 'magic'", "expected one of"]),
    ("negative volume", lambda r: r["leg_defaults"].__setitem__("link_volumes", [0.002, -0.006, 0.008, 0.002]),
     ["leg_defaults.link_volumes[2] = -0.006", "non-negative"]),
    ("bool as number", _set(["water", "gravity"], True), ["water.gravity = True", "expected a number"]),
    ("no friction", _set(["contact", "friction"], 0.0), ["contact.friction = 0.0", "positive"]),
    ("too much friction", _set(["contact", "friction"], 2.5), ["contact.friction = 2.5", "at most 2.0"]),
    ("zero torque limit", _set(["servo", "torque_limits"], [600.0, 0.0, 600.0, 300.0]),
     ["servo.torque_limits[2] = 0.0", "positive"]),
]


@pytest.mark.parametrize("name,mutate,expected", CASES, ids=[c[0] for c in CASES])
def test_bad_robot_config(name, mutate, expected):
    raw = _mutate(mutate)
    with pytest.raises(ConfigError) as e:
        robot_from_dict(raw, file="cr200.toml")
    msg = str(e.value)
    assert "\n" not in msg
    for s in expected:
        assert s in msg, msg


def test_shipped_config_loads(robot):
    assert robot.name == "cr200"
    assert robot.leg_names == ("L1", "L2", "L3", "R4", "R5", "R6")
    assert float(robot.total_mass) == pytest.approx(620.0)
    assert robot.closed_form
    # joint 2 at 45 deg in the basic stance (published)
    assert float(robot.q_nominal[0, 1]) == pytest.approx(math.pi / 4)


def test_cli_bad_config_one_line_exit_2(tmp_path):
    text = (config_dir() / "robot" / "cr200.toml").read_text()
    bad = tmp_path / "cr200.toml"
    bad.write_text(text.replace("[-0.6, 1.4],", "[1.2, 0.4],", 1))
    p = subprocess.run([sys.executable, "-m", "crabgait_jax.cli", "export-mjcf", "--robot", str(bad),
                        "--out", str(tmp_path / "x.xml")], capture_output=True, text=True)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    lines = [ln for ln in p.stderr.strip().splitlines() if ln]
    assert len(lines) == 1, p.stderr
    assert "cr200.toml: leg_defaults.joint_limits[2] = [1.2, 0.4]: lower limit above upper" in lines[0]


@pytest.mark.parametrize("path,value,needle", [
    (("body", "mass"), 1e308, "body.mass = 1e+308: expected at most 100000.0 (kg: 1 g to 100 t"),
    (("leg_defaults", "dh"), [[0.0, 0.0, 0.15, 1.5707963267948966], [0.0, 0.0, 1e6, 0.0],
                              [0.0, 0.0, 0.75, 0.0], [0.0, 0.0, 0.15, 0.0]],
     "leg_defaults.dh[2][3] = 1000000.0: expected at most 20.0 (m: a link up to 20 m"),
    (("water", "gravity"), 1000.0, "water.gravity = 1000.0: expected at most 30.0"),
    (("water", "density"), 1e-9, "water.density = 1e-09: expected at least 0.1"),
    (("drag", "body_cd"), 50.0, "drag.body_cd = 50.0: expected at most 10.0"),
    (("body", "volume"), 1e9, "body.volume = 1000000000.0: expected at most 1000.0"),
    (("leg_defaults", "joint_speed_limits"), [0.8, 0.8, 0.8, 1e9],
     "leg_defaults.joint_speed_limits[4] = 1000000000.0: expected at most 100.0"),
])
def test_physically_absurd_robot_refused(path, value, needle):
    with pytest.raises(ConfigError) as e:
        robot_from_dict(_mutate(_set(path, value)), file="cr200.toml")
    assert needle in str(e.value) and "\n" not in str(e.value)


def _random_robot(draw):
    """A robot with every quantity drawn within its plausibility range (log-uniform for the
    scales), keeping the nominal stance within the joint limits."""
    from hypothesis import strategies as st

    from crabgait_jax.model.robot import PLAUSIBLE

    def log(kind, lo=None):
        a, b, _ = PLAUSIBLE[kind]
        a = max(a, lo or 1e-6)
        return min(b, max(a, math.exp(draw(st.floats(math.log(a), math.log(b))))))

    raw = copy.deepcopy(RAW)
    raw["body"]["mass"] = log("mass")
    raw["body"]["volume"] = log("volume", 1e-4)
    raw["body"]["inertia"] = [log("inertia", 1e-6) for _ in range(3)]
    raw["body"]["com"] = [draw(st.floats(-0.5, 0.5)) for _ in range(3)]
    raw["water"]["density"] = log("density")
    raw["water"]["gravity"] = log("gravity")
    raw["drag"]["body_cd"] = draw(st.floats(*PLAUSIBLE["cd"][:2]))
    raw["drag"]["leg_cd"] = draw(st.floats(*PLAUSIBLE["cd"][:2]))
    raw["drag"]["leg_diameter"] = draw(st.floats(*PLAUSIBLE["diameter"][:2]))
    scale = math.exp(draw(st.floats(math.log(0.05), math.log(10.0))))  # the whole leg's size
    d = raw["leg_defaults"]
    d["dh"] = [[r[0], r[1], r[2] * scale, r[3]] for r in d["dh"]]
    d["link_masses"] = [log("link_mass", 1e-6) for _ in range(4)]
    d["link_volumes"] = [log("link_volume", 1e-6) for _ in range(4)]
    d["link_coms"] = [[c * scale for c in row] for row in d["link_coms"]]
    for leg in raw["legs"]:
        leg["base_position"] = [c * min(scale, 5.0) for c in leg["base_position"]]
    return robot_from_dict(raw, file="random.toml")


def test_property_every_in_range_robot_is_finite_everywhere():
    """FK, IK, loads, margins and the cycle verdicts of random in-range robots never give NaN (and
    nothing infinite but the friction a robot that cannot stand needs)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from crabgait_jax import forward_kinematics, solve_ik
    from crabgait_jax.gaits import get_schedule
    from crabgait_jax.loads import Current, net_load
    from crabgait_jax.engine.pipeline import cycle_metrics
    from crabgait_jax.trajectory import gait_params

    sched = get_schedule("3c", "straight")
    gp = gait_params(stride=[0.3, 0.0], period=2.0, lift=0.2, body_height=0.6)
    cur = Current(jnp.asarray(1.0), jnp.asarray(math.pi))

    @settings(max_examples=20, deadline=None, derandomize=True)
    @given(st.data())
    def check(data):
        robot = data.draw(st.builds(lambda: None).flatmap(lambda _: st.composite(
            lambda draw: _random_robot(draw))()))
        feet = forward_kinematics(robot, robot.q_nominal)
        assert np.all(np.isfinite(feet))
        far = feet + jnp.asarray([[0.0, 0.0, -1e3]])  # unreachable: flagged, still finite
        for target in (feet, far):
            res = solve_ik(robot, target)
            assert np.all(np.isfinite(res.q)) and np.all(np.isfinite(res.residual))
        pose = jnp.asarray([0.0, 0.0, 0.6, 0.05, -0.05, 0.1])
        ld = net_load(robot, robot.q_nominal, pose, cur)
        for leaf in jax.tree.leaves(ld):
            assert np.all(np.isfinite(leaf))
        m = cycle_metrics(robot, sched, gp, cur, 4)
        # finite, but the friction the feet need, which is inf where they cannot hold the load
        bad = [k for k, v in m.items() if np.any(np.isnan(v)) or not (k.startswith("mu_required") or np.all(np.isfinite(v)))]
        assert not bad, (bad, float(robot.body_mass), float(robot.water_density))

    check()


def test_axis_labels_name_their_units():
    """Heatmap axes and store coordinates say what they are in: the config's units."""
    from crabgait_jax.engine.params import PARAMS, axis_label, config_unit, long_name

    assert axis_label("stride") == "stride [m]" and axis_label("body_height") == "body height [m]"
    assert axis_label("current_direction_deg") == "current direction [deg]"
    assert axis_label("turn") == "turn [rad]" and axis_label("period") == "period [s]"
    assert config_unit("pitch_deg") == "deg" and config_unit("current_speed") == "m/s"
    assert config_unit("no_such") == "" and axis_label("no_such") == "no such"
    for name, spec in PARAMS.items():
        assert axis_label(name).endswith(f"[{spec.unit}]") and long_name(name) == spec.doc


def test_contact_verdict_needs_its_fields():
    """A robot TOML without ``[contact].friction``, ``[servo].kp`` or ``[servo].torque_limits``
    loads (the replay and the margins have defaults), but a contact verdict on it is refused in
    one line naming the field; ``verdict = "margins"`` runs."""
    from crabgait_jax.model.robot import require_verdict_fields

    raw = _mutate(lambda r: r["servo"].pop("torque_limits"))
    robot = robot_from_dict(raw, file="mine.toml")
    assert robot.verdict_missing == ("servo.torque_limits",)
    with pytest.raises(ConfigError) as e:
        require_verdict_fields(robot, "contact")
    assert str(e.value).startswith("mine.toml: servo.torque_limits: missing: the contact verdict")
    require_verdict_fields(robot, "margins")
    require_verdict_fields(robot_from_dict(_mutate(lambda r: None), file="cr200.toml"), "contact")
