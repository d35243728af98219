"""The evaluation pipeline of one parameter set: trajectory → IK → centre of mass → loads →
margins → cycle reductions. Pure functions of arrays; ``vmap`` them over parameter sets.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from .gaits import Schedule
from .loads import Current, net_load
from .margins import SOFT_MIN_TEMPERATURE, all_margins, hard_min, soft_min
from .robot import Robot
from .trajectory import GaitParams, cycle_tables, gait_trajectory, joint_speeds_periodic, mean_speed

__all__ = ["sample_margins", "cycle_metrics", "METRIC_NAMES", "MARGIN_NAMES"]

MARGIN_NAMES = ("ssm", "ssm_fluid", "nesm", "force_angle", "longitudinal")
METRIC_NAMES = (
    "speed", "ssm_min", "ssm_fluid_min", "nesm_min", "force_angle_min", "longitudinal_min",
    "ssm_soft", "ssm_fluid_soft", "nesm_soft", "force_angle_soft", "reachable",
    "within_limits", "joint_speed_max", "joint_speed_ratio", "ik_residual_max", "feasible",
)


def soft_max_excess(x, temperature):
    """Smooth maximum of non-negative excesses ``x (n,)``: ``τ (log Σ exp(x/τ) − log n)``, which is 0
    when nothing is exceeded and within ``τ log n`` below the hard maximum otherwise."""
    return temperature * (jax.nn.logsumexp(x / temperature) - jnp.log(x.shape[0]))


def sample_margins(robot: Robot, q, body_pose, feet_ground, contact, cur: Current, direction):
    """Per-sample margins for ``q (..., 6, 4)``, ``body_pose (..., 6)``, ``feet_ground (..., 6, 3)``,
    ``contact (..., 6)`` (a NumPy ``(K, 6)`` schedule takes the static fast path), motion
    ``direction (..., 2)`` in G. Returns a dict of ``(...)`` arrays
    (``ssm``, ``ssm_fluid``, ``nesm``, ``force_angle``, ``longitudinal``) and ``com_ground (..., 3)``.
    """
    loads = net_load(robot, q, body_pose, cur)
    feet_g = jnp.where(contact[..., None], feet_ground.at[..., 2].set(0.0), feet_ground)
    return dict(com_ground=loads.com, **all_margins(feet_g, contact, loads.com, loads, direction))


def motion_direction(params: GaitParams, body_yaw):
    """Direction of motion in G ``(..., 2)``: the stride, or the heading when the stride is zero."""
    c, s = jnp.cos(body_yaw), jnp.sin(body_yaw)
    sx, sy = params.stride[..., 0], params.stride[..., 1]
    d = jnp.stack([c * sx - s * sy, s * sx + c * sy], -1)
    n = jnp.sqrt(jnp.sum(d * d, -1, keepdims=True))
    head = jnp.stack([c, s], -1)
    return jnp.where(n > 1e-9, d / jnp.maximum(n, 1e-9), head)


@partial(jax.jit, static_argnames=("schedule", "samples_per_phase", "temperature", "ik", "static_support"))
def cycle_metrics(robot: Robot, schedule: Schedule, params: GaitParams, cur: Current,
                  samples_per_phase: int = 16, temperature: float = SOFT_MIN_TEMPERATURE,
                  ik: str = "auto", static_support: bool = True) -> dict:
    """Scalar verdicts of one steady-state cycle (one parameter set; ``vmap`` for batches).

    ``*_min`` hard cycle minima, ``*_soft`` soft minima (temperature ``temperature``),
    ``reachable`` IK reachable at every sample, ``within_limits``, ``joint_speed_max`` rad/s,
    ``joint_speed_ratio`` max |q̇| / limit, ``feasible`` = reachable ∧ within speed limits ∧
    ``ssm_min > 0`` ∧ ``ssm_fluid_min > 0``.

    ``static_support``: evaluate the margins per support pattern of the schedule (fewer
    operations, larger program: the fastest for sweeps) or with the contact flags as data (the
    same values; a smaller program, which compiles faster under forward-mode differentiation).
    """
    tr = gait_trajectory(robot, schedule, params, samples_per_phase, ik)
    yaw = tr.body_pose[..., 0, 5] - params.posture[2]
    direction = jnp.broadcast_to(motion_direction(params, yaw), tr.body_pose.shape[:-1] + (2,))
    contact = cycle_tables(schedule, samples_per_phase).contact  # NumPy: margins per support pattern
    if not static_support:
        contact = jnp.asarray(contact)
    m = sample_margins(robot, tr.q, tr.body_pose, tr.feet_ground, contact, cur, direction)
    qd = joint_speeds_periodic(tr.q, params.period, samples_per_phase)
    qd_abs = jnp.max(jnp.abs(qd), axis=-3)  # (6, 4)
    ratio = jnp.max(qd_abs / robot.qd_max)
    reachable = jnp.all(tr.reachable)
    out = dict(
        speed=mean_speed(schedule, params),
        ssm_min=hard_min(m["ssm"]), ssm_fluid_min=hard_min(m["ssm_fluid"]),
        nesm_min=hard_min(m["nesm"]), force_angle_min=hard_min(m["force_angle"]),
        longitudinal_min=hard_min(m["longitudinal"]),
        ssm_soft=soft_min(m["ssm"], temperature), ssm_fluid_soft=soft_min(m["ssm_fluid"], temperature),
        nesm_soft=soft_min(m["nesm"], temperature),
        force_angle_soft=soft_min(m["force_angle"], temperature),
        reachable=reachable,
        within_limits=jnp.all((tr.q >= robot.q_min[None]) & (tr.q <= robot.q_max[None])),
        joint_speed_max=jnp.max(qd_abs), joint_speed_ratio=ratio,
        ik_residual_max=jnp.max(tr.residual),
    )
    # smooth companions for gradient-based tuning (soft maxima over the cycle)
    over = jnp.maximum(tr.q - robot.q_max[None], 0.0) + jnp.maximum(robot.q_min[None] - tr.q, 0.0)
    out["limit_violation_soft"] = soft_max_excess(over.reshape(-1), 0.01)
    ratio_all = (jnp.abs(qd) / robot.qd_max[None]).reshape(-1)
    out["joint_speed_ratio_soft"] = -soft_min(-ratio_all, 0.005)
    out["ik_residual_soft"] = soft_max_excess(jnp.maximum(tr.residual - 1e-4, 0.0).reshape(-1), 0.01)
    out["feasible"] = (reachable & out["within_limits"] & (ratio <= 1.0) & (out["ssm_min"] > 0)
                       & (out["ssm_fluid_min"] > 0))
    return out
