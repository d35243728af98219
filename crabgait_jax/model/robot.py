"""The Robot: a frozen pytree dataclass of arrays, loaded and validated from TOML.

Numeric leaves are arrays (so a Robot passes through ``jit``/``vmap``/``grad``); the structure
(names, IK rule, source file) is static metadata. Arrays are indexed 0-based by leg (6) and joint
(4); users see legs 1..6 and joints 1..4.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..io.config import MISSING, Ctx, read_toml, resolve_config

__all__ = ["Robot", "load_robot", "robot_from_dict", "NUM_LEGS", "NUM_JOINTS", "LEG_NAMES"]

NUM_LEGS = 6
NUM_JOINTS = 4
LEG_NAMES = ("L1", "L2", "L3", "R4", "R5", "R6")
IK_RULES = ("foot_angle", "nominal")

# Physical plausibility: every robot quantity must lie in a range wide enough for any legged
# machine from a desk model to a large subsea crawler and narrow enough that float32 keeps its
# digits through FK, IK, loads and margins, so no accepted robot yields a NaN (property-tested in
# tests/test_config.py). (lo, hi, reason), SI units.
PLAUSIBLE = {
    "mass": (1e-3, 1e5, "kg: 1 g to 100 t; heavier, the load sums lose float32's digits"),
    "link_mass": (0.0, 1e4, "kg: a massless link up to 10 t"),
    "position": (-50.0, 50.0, "m: a point of the robot within 50 m of its body origin"),
    "length": (0.0, 20.0, "m: a link up to 20 m; longer, float32 feet lose millimetres"),
    "size": (1e-3, 100.0, "m: a hull edge from 1 mm to 100 m"),
    "inertia": (0.0, 1e7, "kg m^2: up to 100 t at 10 m"),
    "volume": (0.0, 1e3, "m^3: a hull displacing up to 1000 m^3"),
    "link_volume": (0.0, 10.0, "m^3: a link displacing up to 10 m^3"),
    "density": (0.1, 2000.0, "kg/m^3: from a gas to the densest brine"),
    "gravity": (0.1, 30.0, "m/s^2: from a small moon to beyond Jupiter"),
    "cd": (0.0, 10.0, "a drag coefficient: bluff bodies stay below about 2"),
    "diameter": (0.0, 5.0, "m: a leg up to 5 m thick"),
    "ref_height": (0.01, 100.0, "m above the floor where the current is measured"),
    "angle": (-2 * math.pi, 2 * math.pi, "rad: one turn either way"),
    "joint_speed": (1e-3, 100.0, "rad/s: from a crawl to a fast servo"),
}


def _r(kind: str, **kw) -> dict:
    """The :meth:`Ctx.number` keywords of a plausibility range (and any further checks)."""
    lo, hi, why = PLAUSIBLE[kind]
    return dict(lo=lo, hi=hi, why=why, **kw)

_ARRAY_FIELDS = (
    "base_pos", "base_yaw", "dh_theta", "dh_d", "dh_a", "dh_alpha", "q_min", "q_max", "qd_max",
    "q_nominal", "body_mass", "body_com", "body_inertia", "body_size", "body_volume", "body_cob",
    "link_mass", "link_com", "link_inertia", "link_volume", "water_density", "gravity",
    "body_cd", "body_cop", "leg_cd", "leg_diameter", "current_ref_height", "current_exponent",
    "foot_angle", "ik_tolerance", "ik_damping", "ik_nominal_weight", "friction", "servo_kp",
    "torque_limits", "servo_lag_time",
)
_META_FIELDS = ("name", "leg_names", "ik_rule", "ik_iterations", "closed_form", "source", "file",
                "verdict_missing")
# the robot-TOML fields the contact verdict reads (their defaults are CR200's assumptions: a
# verdict on another robot needs its own)
VERDICT_FIELDS = (("contact", "friction"), ("servo", "kp"), ("servo", "torque_limits"))


@dataclasses.dataclass(frozen=True)
class Robot:
    """Kinematic, inertial and hydrostatic model of a hexapod (shapes with 6 legs x 4 joints).

    Array fields: ``base_pos (6,3)`` leg base in B (eq 2); ``base_yaw (6,)`` added to joint 1's
    theta; ``dh_theta/dh_d/dh_a/dh_alpha (6,4)`` DH rows (eq 3); ``q_min/q_max/qd_max (6,4)``;
    ``q_nominal (6,4)``; ``body_mass ()``, ``body_com (3,)``, ``body_inertia (3,)``,
    ``body_size (3,)``, ``body_volume ()``, ``body_cob (3,)``; ``link_mass (6,4)``,
    ``link_com (6,4,3)`` and ``link_inertia (6,4,3)`` in each link's DH frame,
    ``link_volume (6,4)``; water and drag constants (scalars / ``(3,)``); IK settings; the
    contact verdict's ``friction ()`` (Coulomb, ``[contact].friction``), ``servo_kp (4,)`` (N m/rad,
    ``[servo].kp``), ``torque_limits (4,)`` (N m, ``[servo].torque_limits``) and
    ``servo_lag_time (4,)`` (s, ``(kv + damping) / kp`` of ``[servo]``: how far a servo tracking a
    joint speed q̇ stays behind, per rad/s), per joint — read by
    :func:`crabgait_jax.model.dynamics.dynamics_from_dict`, the replay's one source.
    """

    base_pos: jax.Array
    base_yaw: jax.Array
    dh_theta: jax.Array
    dh_d: jax.Array
    dh_a: jax.Array
    dh_alpha: jax.Array
    q_min: jax.Array
    q_max: jax.Array
    qd_max: jax.Array
    q_nominal: jax.Array
    body_mass: jax.Array
    body_com: jax.Array
    body_inertia: jax.Array
    body_size: jax.Array
    body_volume: jax.Array
    body_cob: jax.Array
    link_mass: jax.Array
    link_com: jax.Array
    link_inertia: jax.Array
    link_volume: jax.Array
    water_density: jax.Array
    gravity: jax.Array
    body_cd: jax.Array
    body_cop: jax.Array
    leg_cd: jax.Array
    leg_diameter: jax.Array
    current_ref_height: jax.Array
    current_exponent: jax.Array
    foot_angle: jax.Array
    ik_tolerance: jax.Array
    ik_damping: jax.Array
    ik_nominal_weight: jax.Array
    friction: jax.Array
    servo_kp: jax.Array
    torque_limits: jax.Array
    servo_lag_time: jax.Array
    # static structure
    name: str = "robot"
    leg_names: tuple = LEG_NAMES
    ik_rule: str = "foot_angle"
    ik_iterations: int = 40
    closed_form: bool = True  # DH structure admits the closed-form IK (alpha = [+-pi/2, 0, 0, 0])
    source: str = ""
    file: str = "<robot>"
    verdict_missing: tuple = ()  # the VERDICT_FIELDS its TOML does not give ("contact.friction", ...)

    @property
    def total_mass(self) -> jax.Array:
        return self.body_mass + jnp.sum(self.link_mass)

    @property
    def total_volume(self) -> jax.Array:
        return self.body_volume + jnp.sum(self.link_volume)

    def astype(self, dtype) -> "Robot":
        """The same robot with every floating array leaf cast to ``dtype``."""
        return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), self)

    def fingerprint(self) -> str:
        """A short hash of every numeric value and the static structure (for results files)."""
        h = hashlib.sha256()
        for f in _ARRAY_FIELDS:
            h.update(np.asarray(getattr(self, f), np.float64).tobytes())
        h.update(json.dumps([self.name, self.ik_rule, self.ik_iterations]).encode())
        return h.hexdigest()[:16]


jax.tree_util.register_dataclass(Robot, data_fields=list(_ARRAY_FIELDS), meta_fields=list(_META_FIELDS))


_TOP = ("name", "body", "water", "drag", "ik", "leg_defaults", "legs")
_LEG_KEYS_REQ = ("id", "base_position", "base_yaw")
_LEG_FIELDS = (
    "dh", "joint_limits", "joint_speed_limits", "nominal_q", "link_masses", "link_coms",
    "link_inertias", "link_volumes",
)


def load_robot(name_or_path: str | Path = "cr200", dtype=None) -> Robot:
    """Load and validate a robot TOML by short name (``"cr200"``) or path.

    Raises :class:`ConfigError` with a single line naming file, field, value and expectation.
    """
    path = resolve_config(name_or_path, "robot")
    raw = read_toml(path)
    robot = robot_from_dict(raw, file=path.name, source=str(path))
    if dtype is not None:
        robot = robot.astype(dtype)
    return robot


def robot_from_dict(raw: dict, file: str = "<robot>", source: str = "") -> Robot:
    """Validate an already-parsed robot table (see ``configs/robot/cr200.toml`` for the layout)."""
    top = Ctx(file)
    top.table(raw, required=_TOP, optional=("contact", "servo"))
    from ..model.dynamics import dynamics_from_dict

    # the dynamic tables, validated with everything else: the replay's settings, and the contact
    # verdict's friction, servo stiffness and torque limits
    dyn = dynamics_from_dict(raw, file)
    name = top.sub("name").string(raw["name"])

    phys = _physical_tables(top, raw)
    ik = _ik_table(top, raw)
    names, per_leg = _legs(top, raw)
    dh = np.asarray(per_leg["dh"], np.float64)  # (6,4,4)
    lim = np.asarray(per_leg["joint_limits"], np.float64)
    a = lambda x: np.asarray(x, np.float64)  # noqa: E731
    fields = dict(
        base_pos=a(per_leg["base_pos"]), base_yaw=a(per_leg["base_yaw"]),
        dh_theta=dh[..., 0], dh_d=dh[..., 1], dh_a=dh[..., 2], dh_alpha=dh[..., 3],
        q_min=lim[..., 0], q_max=lim[..., 1], qd_max=a(per_leg["joint_speed_limits"]),
        q_nominal=a(per_leg["nominal_q"]),
                link_mass=a(per_leg["link_masses"]), link_com=a(per_leg["link_coms"]),
        link_inertia=a(per_leg["link_inertias"]), link_volume=a(per_leg["link_volumes"]),
        foot_angle=a(np.full(NUM_LEGS, ik["foot_angle"])), ik_tolerance=a(ik["tolerance"]),
        ik_damping=a(ik["damping"]), ik_nominal_weight=a(ik["nominal_weight"]),
        friction=a(dyn.friction), servo_kp=a(dyn.kp), torque_limits=a(dyn.torque_limits),
        servo_lag_time=(a(dyn.kv) + a(dyn.damping)) / a(dyn.kp),
        **{k: a(v) for k, v in phys.items()},
    )
    alpha = dh[..., 3]
    closed = bool(ik["rule"] == "foot_angle" and np.allclose(np.abs(alpha[:, 0]), math.pi / 2, atol=1e-12)
                  and np.allclose(alpha[:, 1:], 0.0, atol=1e-12))
    # (cast on the host to JAX's float and placed with device_put: jnp.asarray of a NumPy array
    # runs a small compiled program per shape, ≈ 15 ms each at start-up; the same values)
    fdt = jax.dtypes.canonicalize_dtype(np.float64)
    return Robot(**{k: jax.device_put(np.asarray(v, fdt)) for k, v in fields.items()}, name=name,
                 leg_names=tuple(names), ik_rule=ik["rule"], ik_iterations=ik["iterations"], closed_form=closed,
                 source=source, file=file,
                 verdict_missing=tuple(f"{t}.{k}" for t, k in VERDICT_FIELDS if k not in raw.get(t, {})))


def require_verdict_fields(robot: Robot, verdict: str) -> None:
    """Refuse a contact verdict (``verdict = "contact"``) on a robot whose TOML does not give the
    friction, servo stiffness and torque limits it judges by: one line naming the field."""
    if verdict == "contact" and robot.verdict_missing:
        field = robot.verdict_missing[0]
        Ctx(robot.file).sub(field).fail(MISSING, "missing: the contact verdict (verdict = 'contact') judges by "
                                        "it; give it, or set verdict = 'margins' for the margins alone")


def _physical_tables(top: Ctx, raw: dict) -> dict:
    """``[body]``, ``[water]`` and ``[drag]`` validated: the Robot fields they give."""
    body_c = top.sub("body")
    body = body_c.table(raw["body"], required=("mass", "com", "inertia", "size", "volume",
                                               "centre_of_buoyancy"))
    body_mass = body_c.sub("mass").number(body["mass"], **_r("mass", positive=True))
    body_com = body_c.sub("com").vector(body["com"], 3, **_r("position"))
    body_inertia = body_c.sub("inertia").vector(body["inertia"], 3, **_r("inertia", positive=True))
    body_size = body_c.sub("size").vector(body["size"], 3, **_r("size", positive=True))
    body_volume = body_c.sub("volume").number(body["volume"], **_r("volume", nonneg=True))
    body_cob = body_c.sub("centre_of_buoyancy").vector(body["centre_of_buoyancy"], 3, **_r("position"))

    water_c = top.sub("water")
    water = water_c.table(raw["water"], required=("density", "gravity"))
    density = water_c.sub("density").number(water["density"], **_r("density", positive=True))
    gravity = water_c.sub("gravity").number(water["gravity"], **_r("gravity", positive=True))

    drag_c = top.sub("drag")
    drag = drag_c.table(raw["drag"], required=("body_cd", "centre_of_pressure", "leg_cd",
                                               "leg_diameter", "reference_height",
                                               "profile_exponent"))
    body_cd = drag_c.sub("body_cd").number(drag["body_cd"], **_r("cd", nonneg=True))
    body_cop = drag_c.sub("centre_of_pressure").vector(drag["centre_of_pressure"], 3, **_r("position"))
    leg_cd = drag_c.sub("leg_cd").number(drag["leg_cd"], **_r("cd", nonneg=True))
    leg_diameter = drag_c.sub("leg_diameter").number(drag["leg_diameter"], **_r("diameter", nonneg=True))
    ref_h = drag_c.sub("reference_height").number(drag["reference_height"], **_r("ref_height", positive=True))
    expo = drag_c.sub("profile_exponent").number(drag["profile_exponent"], nonneg=True, hi=1.0)

    return dict(body_mass=body_mass, body_com=body_com, body_inertia=body_inertia, body_size=body_size,
                body_volume=body_volume, body_cob=body_cob, water_density=density, gravity=gravity,
                body_cd=body_cd, body_cop=body_cop, leg_cd=leg_cd, leg_diameter=leg_diameter,
                current_ref_height=ref_h, current_exponent=expo)


def _ik_table(top: Ctx, raw: dict) -> dict:
    """``[ik]`` validated, its defaults filled in."""
    ik_c = top.sub("ik")
    ik = ik_c.table(raw["ik"], required=("rule",),
                    optional=("foot_angle", "tolerance", "max_iterations", "damping",
                              "nominal_weight"))
    rule = ik_c.sub("rule").string(ik["rule"], IK_RULES)
    if rule == "foot_angle" and "foot_angle" not in ik:
        ik_c.sub("foot_angle").fail(MISSING, "missing: rule 'foot_angle' needs the angle (rad)")
    foot_angle = ik_c.sub("foot_angle").number(ik.get("foot_angle", -math.pi / 2),
                                               lo=-math.pi, hi=math.pi)
    tol = ik_c.sub("tolerance").number(ik.get("tolerance", 1e-6), positive=True)
    iters = ik_c.sub("max_iterations").integer(ik.get("max_iterations", 40), lo=1, hi=1000)
    damping = ik_c.sub("damping").number(ik.get("damping", 1e-3), positive=True)
    nweight = ik_c.sub("nominal_weight").number(ik.get("nominal_weight", 0.05), nonneg=True)

    return dict(rule=rule, foot_angle=foot_angle, tolerance=tol, iterations=iters, damping=damping,
                nominal_weight=nweight)


def _legs(top: Ctx, raw: dict):
    """``[leg_defaults]`` and the six ``[[legs]]`` validated: the legs' names and every per-leg
    field as a list over the legs (each leg's own value, else the default)."""
    defaults_c = top.sub("leg_defaults")
    defaults = defaults_c.table(raw["leg_defaults"], optional=_LEG_FIELDS)

    legs_c = top.sub("legs")
    legs = raw["legs"]
    if not isinstance(legs, list) or not all(isinstance(x, dict) for x in legs):
        legs_c.fail(legs, "expected an array of [[legs]] tables")
    if len(legs) != NUM_LEGS:
        legs_c.fail(MISSING, f"expected {NUM_LEGS} [[legs]] tables, got {len(legs)}")

    per_leg: dict[str, list] = {k: [] for k in ("base_pos", "base_yaw", *_LEG_FIELDS)}
    names, seen_ids = [], {}
    for i, leg in enumerate(legs):
        lc = legs_c.sub(i + 1)
        lc.table(leg, required=_LEG_KEYS_REQ, optional=("name", *_LEG_FIELDS))
        lid = lc.sub("id").integer(leg["id"], lo=1, hi=NUM_LEGS)
        if lid in seen_ids:
            lc.sub("id").fail(lid, f"duplicate leg id (also legs[{seen_ids[lid]}])")
        if lid != i + 1:
            lc.sub("id").fail(lid, f"expected id {i + 1}: legs are listed in order 1..6 "
                                   "(L1-L3 left, R4-R6 right, front to rear)")
        seen_ids[lid] = i + 1
        names.append(lc.sub("name").string(leg.get("name", LEG_NAMES[i])))
        per_leg["base_pos"].append(lc.sub("base_position").vector(leg["base_position"], 3, **_r("position")))
        per_leg["base_yaw"].append(lc.sub("base_yaw").number(leg["base_yaw"], lo=-2 * math.pi,
                                                             hi=2 * math.pi))
        for f in _LEG_FIELDS:
            if f in leg:
                val, fc = leg[f], lc.sub(f)
            elif f in defaults:
                val, fc = defaults[f], defaults_c.sub(f)
            else:
                lc.sub(f).fail(MISSING, "missing required field (set it here or in [leg_defaults])")
            per_leg[f].append(_leg_field(fc, f, val))
        lims = np.asarray(per_leg["joint_limits"][-1])
        q0 = per_leg["nominal_q"][-1]
        qc = lc.sub("nominal_q") if "nominal_q" in leg else defaults_c.sub("nominal_q")
        for j in range(NUM_JOINTS):
            if not lims[j, 0] <= q0[j] <= lims[j, 1]:
                qc.sub(j + 1).fail(q0[j], f"nominal stance outside joint limits "
                                          f"[{lims[j, 0]!r}, {lims[j, 1]!r}]")

    return names, per_leg


def _leg_field(c: Ctx, f: str, v: Any):
    if f == "dh":
        rows = c.matrix(v, NUM_JOINTS, 4)
        for j, r in enumerate(rows):
            if r[2] < 0:
                c.sub(j + 1).fail(r, "negative link length a (expected [theta_offset, d, a >= 0, alpha])")
            rc = c.sub(j + 1)
            for k, kind in enumerate(("angle", "position", "length", "angle")):
                rc.sub(k + 1).number(r[k], **_r(kind))
        return rows
    if f == "joint_limits":
        rows = c.matrix(v, NUM_JOINTS, 2, **_r("angle"))
        for j, r in enumerate(rows):
            if r[0] > r[1]:
                c.sub(j + 1).fail(r, "lower limit above upper")
        return rows
    if f == "joint_speed_limits":
        return c.vector(v, NUM_JOINTS, **_r("joint_speed", positive=True))
    if f == "nominal_q":
        return c.vector(v, NUM_JOINTS, **_r("angle"))
    if f == "link_masses":
        return c.vector(v, NUM_JOINTS, **_r("link_mass", nonneg=True))
    if f == "link_volumes":
        return c.vector(v, NUM_JOINTS, **_r("link_volume", nonneg=True))
    if f == "link_coms":
        return c.matrix(v, NUM_JOINTS, 3, **_r("position"))
    if f == "link_inertias":
        return c.matrix(v, NUM_JOINTS, 3, **_r("inertia", nonneg=True))
    raise AssertionError(f)
