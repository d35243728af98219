"""The flat parameter namespace shared by run, sweep and optimisation configs.

Every continuous parameter has one name, one SI unit and a default. Angles are radians; each angle
also accepts a ``<name>_deg`` alias in degrees (converted on reading). :func:`to_model` turns a
dict of flat values (scalars or equal-shaped arrays) into :class:`GaitParams` and a
:class:`Current` for the pipeline.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..io.config import Ctx
from ..model.loads import Current
from ..gait.trajectory import GaitParams
from ..model.terrain import SLOPE_MAX

__all__ = ["ParamSpec", "PARAMS", "TERRAIN_PARAMS", "terrain_of", "canonical_name", "to_model", "defaults", "check_value",
           "read_values", "known_names", "resolve_name", "from_model", "config_unit", "axis_label",
           "long_name"]


class ParamSpec(NamedTuple):
    unit: str
    default: float
    lo: float | None = None  # inclusive lower bound of valid values
    hi: float | None = None
    angle: bool = False
    strict_lo: bool = False  # lower bound exclusive
    doc: str = ""
    strict_hi: bool = False  # upper bound exclusive


CURRENT_MAX = 5.0  # m/s: the load model's range of current speeds

PARAMS: dict[str, ParamSpec] = {
    "stride": ParamSpec("m", 0.3, 0.0, None, doc="stride length per cycle"),
    "stride_direction": ParamSpec("rad", 0.0, None, None, True,
                                  doc="stride direction in the heading frame (0 forward, pi/2 left)"),
    "turn": ParamSpec("rad", 0.0, None, None, True, doc="body turn per cycle about its z axis"),
    "period": ParamSpec("s", 2.0, 0.0, None, strict_lo=True, doc="phase duration T"),
    "lift": ParamSpec("m", 0.2, 0.0, None, strict_lo=True, doc="swing-foot lift height"),
    "body_height": ParamSpec("m", 0.6, 0.0, None, strict_lo=True, doc="body centre above ground"),
    "roll": ParamSpec("rad", 0.0, -math.pi / 2, math.pi / 2, True, doc="held roll about R"),
    "pitch": ParamSpec("rad", 0.0, -math.pi / 2, math.pi / 2, True, doc="held pitch about R"),
    "yaw": ParamSpec("rad", 0.0, -math.pi, math.pi, True, doc="held yaw about R"),
    "surge": ParamSpec("m", 0.0, doc="held forward offset"),
    "sway": ParamSpec("m", 0.0, doc="held left offset"),
    "heave": ParamSpec("m", 0.0, doc="held up offset"),
    "centre_x": ParamSpec("m", 0.0, doc="rotation centre R in B, x"),
    "centre_y": ParamSpec("m", 0.0, doc="rotation centre R in B, y"),
    "centre_z": ParamSpec("m", 0.0, doc="rotation centre R in B, z"),
    # up to 5 m/s (10 knots, twice the strongest tidal streams a seabed robot meets): the load
    # model's quadratic drag and rigid legs are not a model of anything faster
    "current_speed": ParamSpec("m/s", 0.0, 0.0, CURRENT_MAX, doc="current speed at the reference height"),
    "current_direction": ParamSpec("rad", 0.0, None, None, True,
                                   doc="where the water flows to, from +x of G, counter-clockwise"),
    # the ground: a plane through G's origin (crabgait_jax.model.terrain); 0 is today's level floor
    "slope": ParamSpec("rad", 0.0, 0.0, SLOPE_MAX, True, strict_hi=True,
                       doc="ground slope, the plane's steepest angle (below 60 deg)"),
    "slope_direction": ParamSpec("rad", 0.0, None, None, True,
                                 doc="where the ground rises to, counter-clockwise from the walking direction "
                                     "(sweeps, optimiser) or from +x of G (runs)"),
}
TERRAIN_PARAMS = ("slope", "slope_direction")  # not the gait's: the kernel's ground (to_model leaves them)


def canonical_name(name: str) -> tuple[str, float] | None:
    """``(canonical name, factor to SI)`` for a flat name or its ``_deg`` alias; None if unknown."""
    if name in PARAMS:
        return name, 1.0
    if name.endswith("_deg") and name[:-4] in PARAMS and PARAMS[name[:-4]].angle:
        return name[:-4], math.pi / 180.0
    return None


def config_unit(name: str) -> str:
    """The unit of a parameter as a config writes it: ``"deg"`` for a ``_deg`` alias, else its SI
    unit (``""`` for an unknown name)."""
    if name.endswith("_deg") and name[:-4] in PARAMS:
        return "deg"
    spec = PARAMS.get(name)
    return spec.unit if spec is not None else ""


def axis_label(name: str) -> str:
    """``"stride [m]"``, ``"body height [m]"``, ``"current direction [deg]"``: a parameter in words
    with its config unit."""
    base = (name[:-4] if name.endswith("_deg") and name[:-4] in PARAMS else name).replace("_", " ")
    unit = config_unit(name)
    return f"{base} [{unit}]" if unit else base


def long_name(name: str) -> str:
    """What a parameter (or its ``_deg`` alias) is, in words."""
    cn = canonical_name(name)
    return PARAMS[cn[0]].doc if cn else name


def known_names() -> list[str]:
    return sorted(list(PARAMS) + [f"{k}_deg" for k, s in PARAMS.items() if s.angle])


def resolve_name(ctx, key: str, value, seen=(), kind: str = "parameter", twice: str = "is given twice"):
    """:func:`canonical_name` of a config key, failing at ``ctx`` (naming ``value``) when the name is
    unknown or its canonical name is already in ``seen``: ``(canonical name, factor to SI)``."""
    cn = canonical_name(key)
    if cn is None:
        ctx.fail(value, f"unknown {kind} (expected one of {known_names()})")
    if cn[0] in seen:
        ctx.fail(value, f"{cn[0]} {twice}")
    return cn


def check_value(ctx: Ctx, name: str, value, shown=None) -> float:
    """Validate one value of parameter ``name`` (canonical, SI) at ``ctx``; returns it as float.
    ``shown``: the value as the config wrote it (a ``_deg`` alias's degrees), named in the error."""
    spec = PARAMS[name]
    x = ctx.number(value)
    shown = value if shown is None else shown
    if spec.lo is not None and (x <= spec.lo if spec.strict_lo else x < spec.lo):
        ctx.fail(shown, f"{name} must be {'>' if spec.strict_lo else '>='} {spec.lo} {spec.unit}")
    if spec.hi is not None and (x >= spec.hi if spec.strict_hi else x > spec.hi):
        bound = f"{spec.hi:.6g} {spec.unit} ({math.degrees(spec.hi):.6g} deg)" if spec.angle else f"{spec.hi} {spec.unit}"
        ctx.fail(shown, f"{name} must be {'<' if spec.strict_hi else '<='} {bound}")
    return x


def read_values(ctx: Ctx, table, skip=(), stride_vector: bool = False) -> dict[str, float]:
    """Validate a table of flat parameter values (``[fixed]``, ``[defaults]``, a segment) into
    ``{canonical name: SI value}``; ``stride = [x, y]`` is accepted when ``stride_vector``."""
    if not isinstance(table, dict):
        ctx.fail(table, "expected a table of parameter values")
    out = {}
    for k, v in table.items():
        if k in skip:
            continue
        c = ctx.sub(k)
        if stride_vector and k == "stride" and isinstance(v, list):
            xy = c.vector(v, 2)
            out["stride"] = math.hypot(*xy)
            out["stride_direction"] = math.atan2(xy[1], xy[0])
            continue
        name, factor = resolve_name(c, k, v, out)
        out[name] = check_value(c, name, c.number(v) * factor, v)
    return out


def defaults() -> dict[str, float]:
    return {k: s.default for k, s in PARAMS.items()}


def to_model(flat: dict, dtype=None) -> tuple[GaitParams, Current]:
    """Flat values (any equal batch shape; missing names take defaults) → (GaitParams, Current)."""
    dt = dtype or jnp.result_type(float)
    vals = {k: jnp.asarray(flat.get(k, s.default), dt) for k, s in PARAMS.items()}
    shape = jnp.broadcast_shapes(*(v.shape for v in vals.values()))
    v = {k: jnp.broadcast_to(x, shape) for k, x in vals.items()}
    stride = jnp.stack([v["stride"] * jnp.cos(v["stride_direction"]),
                        v["stride"] * jnp.sin(v["stride_direction"])], -1)
    posture = jnp.stack([v["roll"], v["pitch"], v["yaw"], v["surge"], v["sway"], v["heave"]], -1)
    centre = jnp.stack([v["centre_x"], v["centre_y"], v["centre_z"]], -1)
    gp = GaitParams(stride=stride, turn=v["turn"], period=v["period"], lift=v["lift"],
                    body_height=v["body_height"], posture=posture, centre=centre)
    return gp, Current(v["current_speed"], v["current_direction"])


def terrain_of(flat: dict, stride, heightmap=None, dtype=None):
    """The kernel's ground from flat values (``slope``, ``slope_direction`` relative to the
    walking direction, the direction of ``stride (..., 2)`` in the heading frame — the heading
    where it is zero — of a cycle that starts at heading 0): a
    :class:`crabgait_jax.model.terrain.Terrain` with its direction in G, on the fixed
    ``heightmap`` (a :class:`crabgait_jax.model.terrain.HeightMap`) where one is given."""
    from ..model.terrain import Terrain

    dt = dtype or jnp.result_type(float)
    slope = jnp.asarray(flat.get("slope", 0.0), dt)
    rel = jnp.asarray(flat.get("slope_direction", 0.0), dt)
    walking = jnp.arctan2(stride[..., 1], stride[..., 0])
    heights, cell, origin = (None, 1.0, (0.0, 0.0)) if heightmap is None else \
        (jnp.asarray(heightmap.heights, dt), heightmap.cell, heightmap.origin)
    return Terrain(jnp.broadcast_to(slope, walking.shape), rel + walking, heights, cell, origin)


def from_model(gp: GaitParams, cur: Current) -> dict[str, np.ndarray]:
    """Inverse of :func:`to_model` (stride as length and direction)."""
    s = np.asarray(gp.stride)
    p = np.asarray(gp.posture)
    c = np.asarray(gp.centre)
    return {
        "stride": np.hypot(s[..., 0], s[..., 1]), "stride_direction": np.arctan2(s[..., 1], s[..., 0]),
        "turn": np.asarray(gp.turn), "period": np.asarray(gp.period), "lift": np.asarray(gp.lift),
        "body_height": np.asarray(gp.body_height), "roll": p[..., 0], "pitch": p[..., 1],
        "yaw": p[..., 2], "surge": p[..., 3], "sway": p[..., 4], "heave": p[..., 5],
        "centre_x": c[..., 0], "centre_y": c[..., 1], "centre_z": c[..., 2],
        "current_speed": np.asarray(cur.speed), "current_direction": np.asarray(cur.direction),
    }
