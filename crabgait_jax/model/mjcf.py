"""MJCF export of a Robot and the MuJoCo MJX kinematics backend.

The model: the root body ``body`` is the body frame B at the world origin (no free joint: the
model is for kinematics, inertia and viewing); each leg is a chain of four bodies with hinge
joints ``leg{i}_j{k}`` (i 1..6, k 1..4) whose ranges are the config's joint limits; the foot tip is
the site ``foot_{i}``. Masses and inertias come from the config (``inertiafromgeom="false"``);
geoms are visual only (no contacts).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from ..model.robot import NUM_JOINTS, NUM_LEGS, Robot
from ..model.spatial import quat_multiply, quat_x, quat_z

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..model.dynamics import Dynamics

__all__ = ["to_mjcf", "mjx_model", "mjx_forward_kinematics", "joint_names", "site_names", "set_floor_heights"]

_MIN_MASS = 1e-6


def joint_names() -> list[str]:
    return [f"leg{i}_j{k}" for i in range(1, NUM_LEGS + 1) for k in range(1, NUM_JOINTS + 1)]


def site_names() -> list[str]:
    return [f"foot_{i}" for i in range(1, NUM_LEGS + 1)]


def _f(x) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(np.asarray(x, np.float64)))


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


HFIELD_BASE = 0.5  # m: the height field's solid depth below its lowest point


def to_mjcf(robot: Robot, dynamics: "Dynamics | None" = None, heightmap=None, floor_normal=None,
            floor_heights=None) -> str:
    """The robot as an MJCF XML string (loads with ``mujoco.MjModel.from_xml_string``).

    Without ``dynamics``: the kinematic model (root body fixed at the origin, visual geoms).
    With a :class:`~crabgait_jax.model.dynamics.Dynamics`: the dynamic model for replay — the same
    chains and inertias under a free joint ``root``, a ground plane ``floor`` at z = 0, a contact
    sphere ``foot{i}`` at each foot tip and the hull box ``hull`` colliding with the floor only
    (friction, solref and impratio from ``[contact]``, elliptic friction cones), a position servo ``leg{i}_j{k}`` (force limited to ``[servo].torque_limits``) on every walking
    joint (kp, kv from ``[servo]``, control range = the joint limits), joint armature and damping,
    a touch sensor ``touch_{i}`` per foot (its normal force), the ``implicitfast`` integrator at
    ``[servo].timestep``, and no MuJoCo fluid model (buoyancy and drag are applied by
    :mod:`crabgait_jax.model.hydro` as external forces).

    ``heightmap`` (a :class:`crabgait_jax.model.terrain.HeightMap`; with ``dynamics`` only): the
    floor is the height field ``seabed`` over the map's extent (geom ``floor``, type ``hfield``,
    rows along y) of ``floor_heights`` (any grid over the map's extent; default the map's own) —
    its lowest point and span are the XML's (MuJoCo fixes the world's geoms when it compiles),
    its elevations set on the compiled model (:func:`set_floor_heights`). ``floor_normal`` (3 numbers, with ``dynamics`` and no
    map): the plane ``floor`` turned about G's origin to this normal (its ``zaxis``).
    """
    r = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), robot)
    bx, by, bz = r.body_size / 2
    rad = max(float(r.leg_diameter) / 2, 0.01)
    dyn = dynamics
    g = float(r.gravity)
    if dyn is None:
        option = f'  <option gravity="0 0 {-g!r}"/>'
        floor = '    <geom name="floor" type="plane" pos="0 0 -0.6" size="4 4 0.1" rgba="0.3 0.35 0.4 1"/>'
        root, hull_contact = "", ""
    else:
        fr = f'friction="{dyn.friction!r} 0.005 0.0001" solref="{_f(dyn.solref)}"'
        option = (f'  <option timestep="{dyn.timestep!r}" gravity="0 0 {-g!r}" integrator="implicitfast" '
                  f'cone="elliptic" impratio="{dyn.impratio!r}" density="0" viscosity="0"/>')
        # floor: contype 1 / conaffinity 2; feet and hull: contype 2 / conaffinity 1, so they touch
        # the floor and never each other
        if heightmap is None:
            turn = "" if floor_normal is None else f' zaxis="{_f(floor_normal)}"'
            floor = (f'    <geom name="floor" type="plane" pos="0 0 0"{turn} size="50 50 0.1" '
                     f'rgba="0.3 0.35 0.4 1" contype="1" conaffinity="2" condim="3" {fr}/>')
        else:
            x0, x1, y0, y1 = heightmap.extent()
            lo, _ = _levels(heightmap.heights if floor_heights is None else floor_heights)
            floor = (f'    <geom name="floor" type="hfield" hfield="seabed" pos="{_f([(x0 + x1) / 2, (y0 + y1) / 2, lo])}" '
                     f'rgba="0.3 0.35 0.4 1" contype="1" conaffinity="2" condim="3" {fr}/>')
        root = '      <freejoint name="root"/>'
        hull_contact = f' contype="2" conaffinity="1" condim="3" {fr}'
    out = [
        f'<mujoco model="{robot.name}">',
        '  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>',
        option,
        '  <visual><global offwidth="1280" offheight="960"/></visual>',
        "  <default><geom contype=\"0\" conaffinity=\"0\" rgba=\"0.85 0.45 0.15 1\"/></default>",
        *(_hfield_asset(heightmap, heightmap.heights if floor_heights is None else floor_heights)
          if dyn is not None and heightmap is not None else []),
        "  <worldbody>",
        '    <light pos="0 0 4" dir="0 0 -1"/>',
        floor,
        '    <body name="body" pos="0 0 0">',
        *([root] if root else []),
        f'      <inertial pos="{_f(r.body_com)}" mass="{float(r.body_mass)!r}" '
        f'diaginertia="{_f(r.body_inertia)}"/>',
        f'      <geom name="hull" type="box" size="{_f([bx, by, bz])}" rgba="0.9 0.7 0.2 1"{hull_contact}/>',
    ]
    for i in range(NUM_LEGS):
        out += _leg_xml(r, i, dyn, rad, hull_contact)
    out += ["    </body>", "  </worldbody>"]
    if dyn is not None:
        out += _servos_and_sensors_xml(r, dyn)
    out += ["</mujoco>", ""]
    return "\n".join(out)


def _levels(heights):
    """The lowest height and the span of a height field (at least 1 µm), m."""
    lo = float(np.min(heights))
    return lo, max(float(np.max(heights)) - lo, 1e-6)


def _hfield_asset(hm, heights) -> list:
    x0, x1, y0, y1 = hm.extent()
    ny, nx = np.shape(heights)
    _, span = _levels(heights)
    return ["  <asset>",
            f'    <hfield name="seabed" nrow="{ny}" ncol="{nx}" size="{_f([(x1 - x0) / 2, (y1 - y0) / 2, span, HFIELD_BASE])}"/>',
            "  </asset>"]


def set_floor_heights(m, heights) -> None:
    """Set the height field of a model compiled from :func:`to_mjcf` with these
    ``floor_heights`` to ``heights (ny, nx)`` m in G (rows along y): MuJoCo's elevations are the
    geom's z plus ``hfield_size z · data``, data in [0, 1]."""
    lo, span = _levels(heights)
    g = m.geom("floor").id
    if abs(m.geom_pos[g, 2] - lo) > 1e-9 or abs(m.hfield_size[0, 2] - span) > 1e-9:
        raise ValueError("set_floor_heights: the model was compiled for other heights (to_mjcf's floor_heights)")
    m.hfield_data[:] = ((np.asarray(heights, np.float64) - lo) / span).reshape(-1)


def _leg_xml(r, i: int, dyn, rad: float, hull_contact: str) -> list:
    """The MJCF lines of leg ``i``'s chain (NumPy robot ``r``): bodies, hinges with the joint
    limits as ranges, inertias, capsules, the foot site, and with ``dyn`` the foot's contact sphere
    and touch site."""
    out = []
    ind = "      "
    out.append(f'{ind}<body name="leg{i + 1}_base" pos="{_f(r.base_pos[i])}">')
    depth = 1
    for k in range(NUM_JOINTS):
        th0 = r.dh_theta[i, k] + (r.base_yaw[i] if k == 0 else 0.0)
        if k == 0:
            pos, quat = np.zeros(3), quat_z(th0)
        else:
            pos = np.array([r.dh_a[i, k - 1], 0.0, r.dh_d[i, k - 1]])
            quat = quat_multiply(quat_x(r.dh_alpha[i, k - 1]), quat_z(th0))
        a, d, al = r.dh_a[i, k], r.dh_d[i, k], r.dh_alpha[i, k]
        end = np.array([a, 0.0, d])
        com = end + _rx(al) @ r.link_com[i, k]
        mass = max(float(r.link_mass[i, k]), _MIN_MASS)
        inertia = np.maximum(r.link_inertia[i, k], _MIN_MASS)
        pad = ind + "  " * depth
        joint_dyn = ("" if dyn is None else
                     f' armature="{dyn.armature[k]!r}" damping="{dyn.damping[k]!r}"')
        out += [
            f'{pad}<body name="leg{i + 1}_link{k + 1}" pos="{_f(pos)}" quat="{_f(quat)}">',
            f'{pad}  <joint name="leg{i + 1}_j{k + 1}" type="hinge" axis="0 0 1" '
            f'range="{_f([r.q_min[i, k], r.q_max[i, k]])}"{joint_dyn}/>',
            f'{pad}  <inertial pos="{_f(com)}" quat="{_f(quat_x(al))}" mass="{mass!r}" '
            f'diaginertia="{_f(inertia)}"/>',
            f'{pad}  <geom type="capsule" fromto="0 0 0 {_f(end)}" size="{_f(rad)}"/>',
        ]
        if k == NUM_JOINTS - 1:
            out.append(f'{pad}  <site name="foot_{i + 1}" pos="{_f(end)}" size="0.03"/>')
            if dyn is not None:
                # the sphere's centre one radius back along the link from the tip, so its
                # lowest point is the tip while the foot link points down
                fr_ = dyn.foot_radius
                back = end - fr_ * end / max(float(np.linalg.norm(end)), 1e-9)
                out += [
                    f'{pad}  <geom name="foot{i + 1}" type="sphere" pos="{_f(back)}" size="{fr_!r}" '
                    f'rgba="0.2 0.2 0.2 1"{hull_contact}/>',
                    f'{pad}  <site name="touch_site_{i + 1}" pos="{_f(back)}" size="{1.5 * fr_!r}" '
                    'rgba="0 0 0 0"/>',
                ]
        depth += 1
    for k in reversed(range(NUM_JOINTS)):
        out.append(ind + "  " * (k + 1) + "</body>")
    out.append(f"{ind}</body>")
    return out


def _servos_and_sensors_xml(r, dyn) -> list:
    """The dynamic model's position servos ``leg{i}_j{k}`` (their force saturating at
    ``[servo].torque_limits``: MuJoCo's ``forcerange``) and touch sensors ``touch_{i}``."""
    out = []
    out.append("  <actuator>")
    for i in range(NUM_LEGS):
        for k in range(NUM_JOINTS):
            out.append(f'    <position name="leg{i + 1}_j{k + 1}" joint="leg{i + 1}_j{k + 1}" '
                       f'kp="{dyn.kp[k]!r}" kv="{dyn.kv[k]!r}" '
                       f'ctrlrange="{_f([r.q_min[i, k], r.q_max[i, k]])}" forcelimited="true" '
                       f'forcerange="{_f([-dyn.torque_limits[k], dyn.torque_limits[k]])}"/>')
    out += ["  </actuator>", "  <sensor>"]
    out += [f'    <touch name="touch_{i + 1}" site="touch_site_{i + 1}"/>' for i in range(NUM_LEGS)]
    out.append("  </sensor>")
    return out


_MJX_CACHE: dict = {}


def _import_mjx():
    """``mujoco.mjx``, imported with its stdout chatter (optional warp backend) swallowed."""
    import contextlib
    import io

    from ..io.optional import require

    with contextlib.redirect_stdout(io.StringIO()):
        return require("mujoco.mjx", "the MJX backend")


def mjx_model(robot: Robot):
    """(mujoco.MjModel, mjx.Model, qpos addresses (24,), foot site ids (6,)) for a concrete robot."""
    key = robot.fingerprint()
    if key not in _MJX_CACHE:
        mjx = _import_mjx()
        import mujoco

        m = mujoco.MjModel.from_xml_string(to_mjcf(robot))
        qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in joint_names()])
        sids = np.array([m.site(n).id for n in site_names()])
        _MJX_CACHE[key] = (m, mjx.put_model(m), qadr, sids)
    return _MJX_CACHE[key]


def mjx_forward_kinematics(robot: Robot, q):
    """Feet in B ``(..., 6, 3)`` by ``mujoco.mjx.kinematics`` on :func:`to_mjcf`'s model."""
    mjx = _import_mjx()
    _, mx, qadr, sids = mjx_model(robot)
    q = jnp.asarray(q)
    flat = q.reshape((-1, NUM_LEGS * NUM_JOINTS))
    d0 = mjx.make_data(mx)
    dtype = d0.qpos.dtype

    def one(qv):
        qpos = jnp.zeros_like(d0.qpos).at[qadr].set(qv.astype(dtype))
        d = mjx.kinematics(mx, d0.replace(qpos=qpos))
        return d.site_xpos[sids]

    feet = jax.vmap(one)(flat)
    return feet.reshape(q.shape[:-2] + (NUM_LEGS, 3)).astype(q.dtype)
