"""Dynamic-model settings of a robot: foot contact and joint servos, from the robot TOML.

The same robot TOML as everything else is the one source of truth: its optional ``[contact]``
and ``[servo]`` tables hold what rigid-body replay needs beyond kinematics, inertia and loads
(:func:`crabgait_jax.model.mjcf.to_mjcf` with ``dynamics=`` builds the model from both). A robot file
without them gets the defaults below (CR200's, all ``[assumed]``: the paper gives none).

``[contact]``: ``friction`` (Coulomb, foot and hull on the sea floor), ``foot_radius`` (m, the
contact sphere whose lowest point is the foot tip), ``solref`` (MuJoCo's contact time constant
[s] and damping ratio), ``impratio`` (MuJoCo's ratio of frictional to normal constraint
impedance on its elliptic friction cones: MuJoCo's contacts are soft, and a foot under a steady
sideways load creeps, much less at 10 than at MuJoCo's default 1).
``[servo]``: per-joint position-servo gains ``kp`` (N m/rad) and ``kv`` (N m s/rad), rotor
``armature`` (kg m²) and joint ``damping`` (N m s/rad), ``torque_limits`` (N m, the most each
joint's actuator holds: what :func:`crabgait_jax.margins.joint_torques` is judged against), each 4
values for joints 1..4 of every leg; the physics ``timestep`` (s).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from ..io.config import Ctx, read_toml, resolve_config

__all__ = ["Dynamics", "dynamics_from_dict", "load_dynamics", "DEFAULTS"]

DEFAULTS = {
    "contact": {"friction": 0.6, "foot_radius": 0.04, "solref": [0.01, 1.0], "impratio": 10.0},
    "servo": {"kp": [40000.0, 60000.0, 40000.0, 8000.0], "kv": [1500.0, 2000.0, 1500.0, 200.0],
              "armature": [2.0, 2.0, 2.0, 0.5], "damping": [50.0, 50.0, 50.0, 10.0],
              "torque_limits": [600.0, 900.0, 600.0, 300.0], "timestep": 0.002},
}


@dataclasses.dataclass(frozen=True)
class Dynamics:
    """Contact and servo settings (plain floats; see the module docstring for units)."""

    friction: float = DEFAULTS["contact"]["friction"]
    foot_radius: float = DEFAULTS["contact"]["foot_radius"]
    solref: tuple = tuple(DEFAULTS["contact"]["solref"])
    impratio: float = DEFAULTS["contact"]["impratio"]
    kp: tuple = tuple(DEFAULTS["servo"]["kp"])
    kv: tuple = tuple(DEFAULTS["servo"]["kv"])
    armature: tuple = tuple(DEFAULTS["servo"]["armature"])
    damping: tuple = tuple(DEFAULTS["servo"]["damping"])
    torque_limits: tuple = tuple(DEFAULTS["servo"]["torque_limits"])
    timestep: float = DEFAULTS["servo"]["timestep"]


def dynamics_from_dict(raw: dict, file: str = "<robot>") -> Dynamics:
    """Validate the ``[contact]`` and ``[servo]`` tables of a parsed robot TOML (both optional)."""
    top = Ctx(file)
    out = {}
    if "contact" in raw:
        c = top.sub("contact")
        t = c.table(raw["contact"], optional=tuple(DEFAULTS["contact"]))
        if "friction" in t:
            out["friction"] = c.sub("friction").number(
                t["friction"], positive=True, hi=2.0,
                why="a Coulomb coefficient: sand on rock is 0.4-0.7, no natural pair reaches 2")
        if "foot_radius" in t:
            out["foot_radius"] = c.sub("foot_radius").number(t["foot_radius"], positive=True, hi=1.0)
        if "solref" in t:
            tc, ratio = c.sub("solref").vector(t["solref"], 2, positive=True, hi=10.0)
            out["solref"] = (tc, ratio)
        if "impratio" in t:
            out["impratio"] = c.sub("impratio").number(t["impratio"], lo=1.0, hi=1000.0)
    if "servo" in raw:
        c = top.sub("servo")
        t = c.table(raw["servo"], optional=tuple(DEFAULTS["servo"]))
        for k, kw in (("kp", dict(positive=True, hi=1e8)), ("kv", dict(nonneg=True, hi=1e7)),
                      ("armature", dict(nonneg=True, hi=1e4)), ("damping", dict(nonneg=True, hi=1e6)),
                      ("torque_limits", dict(positive=True, hi=1e6, why="N m: up to a large excavator's slew drive"))):
            if k in t:
                out[k] = tuple(c.sub(k).vector(t[k], 4, **kw))
        if "timestep" in t:
            out["timestep"] = c.sub("timestep").number(t["timestep"], positive=True, hi=0.02,
                                                       why="s; a walking robot needs at most 20 ms")
    return Dynamics(**out)


def load_dynamics(name_or_path: str | Path = "cr200") -> Dynamics:
    """The dynamic settings of a robot TOML (short name or path)."""
    path = resolve_config(name_or_path, "robot")
    return dynamics_from_dict(read_toml(path), path.name)
