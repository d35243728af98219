"""The evaluation pipeline of one parameter set: trajectory → IK → centre of mass → loads →
margins → cycle reductions. Pure functions of arrays; ``vmap`` them over parameter sets.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp

from ._fusion import keep, runtime_one
from .gaits import Schedule
from .ik import closed_form_soa, ik_verdict
from .kinematics import joint_thetas, leg_chain_soa
from .loads import Current, loads_soa, net_load
from .margins import SOFT_MIN_TEMPERATURE, all_margins, all_margins_soa, hard_min, soft_min
from .robot import Robot
from .spatial import rpy_matrix
from .trajectory import (GaitParams, cycle_kinematics, cycle_tables, gait_trajectory,
                         joint_speeds_periodic, mean_speed)

__all__ = ["sample_margins", "cycle_metrics", "cycle_metrics_batch", "METRIC_NAMES", "MARGIN_NAMES"]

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
    """Scalar verdicts of one steady-state cycle (one parameter set; ``vmap`` for batches, or
    :func:`cycle_metrics_batch` for the same values, faster).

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
    return _cycle_verdicts(robot, schedule, params, m, tr.q, tr.reachable, tr.residual,
                           samples_per_phase, temperature)


def _cycle_verdicts(robot: Robot, schedule: Schedule, params: GaitParams, m: dict, q, reachable,
                    residual, samples_per_phase: int, temperature: float) -> dict:
    """Cycle reductions of one parameter set: margins ``m`` of ``(K,)``, ``q (K, 6, 4)``,
    ``reachable`` and ``residual (K, 6)`` → the scalar metrics of :func:`cycle_metrics`."""
    qd = joint_speeds_periodic(q, params.period, samples_per_phase)
    qd_abs = jnp.max(jnp.abs(qd), axis=-3)  # (6, 4)
    ratio = jnp.max(qd_abs / robot.qd_max)
    reachable = jnp.all(reachable)
    out = dict(
        speed=mean_speed(schedule, params),
        ssm_min=hard_min(m["ssm"]), ssm_fluid_min=hard_min(m["ssm_fluid"]),
        nesm_min=hard_min(m["nesm"]), force_angle_min=hard_min(m["force_angle"]),
        longitudinal_min=hard_min(m["longitudinal"]),
        ssm_soft=soft_min(m["ssm"], temperature), ssm_fluid_soft=soft_min(m["ssm_fluid"], temperature),
        nesm_soft=soft_min(m["nesm"], temperature),
        force_angle_soft=soft_min(m["force_angle"], temperature),
        reachable=reachable,
        within_limits=jnp.all((q >= robot.q_min[None]) & (q <= robot.q_max[None])),
        joint_speed_max=jnp.max(qd_abs), joint_speed_ratio=ratio,
        ik_residual_max=jnp.max(residual),
    )
    # smooth companions for gradient-based tuning (soft maxima over the cycle)
    over = jnp.maximum(q - robot.q_max[None], 0.0) + jnp.maximum(robot.q_min[None] - q, 0.0)
    out["limit_violation_soft"] = soft_max_excess(over.reshape(-1), 0.01)
    ratio_all = (jnp.abs(qd) / robot.qd_max[None]).reshape(-1)
    out["joint_speed_ratio_soft"] = -soft_min(-ratio_all, 0.005)
    out["ik_residual_soft"] = soft_max_excess(jnp.maximum(residual - 1e-4, 0.0).reshape(-1), 0.01)
    out["feasible"] = (reachable & out["within_limits"] & (ratio <= 1.0) & (out["ssm_min"] > 0)
                       & (out["ssm_fluid_min"] > 0))
    return out


def cycle_metrics_batch(robot: Robot, schedule: Schedule, params: GaitParams, cur: Current,
                        samples_per_phase: int = 16,
                        temperature: float = SOFT_MIN_TEMPERATURE) -> dict:
    """:func:`cycle_metrics` of a batch of parameter sets (every leaf of ``params`` and ``cur``
    with one leading batch axis ``B``) → a dict of ``(B,)`` arrays: the same metrics, computed
    batch-minor (what the sweep kernel runs).

    The per-sample chain — closed-form IK, the leg chain, the IK residual check and the loads —
    runs in structure-of-arrays form on ``(6, B·K)`` arrays (one per coordinate, the samples as
    the minor axis), so XLA CPU emits it as wide element-wise loops, and the leg chain is
    evaluated once for the residual check and the loads (the per-set path evaluates it twice);
    the margins per support pattern run on coordinates-first ``(..., B, K)`` arrays
    (:func:`crabgait_jax.margins.all_margins_soa`). The cosine trajectories and the cycle
    reductions are the per-set code under ``vmap``. Robots without the closed-form IK take ``vmap(cycle_metrics)``.
    Agrees with ``vmap(cycle_metrics)`` to float rounding (tested).
    """
    if not robot.closed_form:
        return jax.vmap(lambda p, c: cycle_metrics(robot, schedule, p, c, samples_per_phase,
                                                   temperature))(params, cur)
    n = samples_per_phase
    kin = jax.vmap(lambda p: cycle_kinematics(robot, schedule, p, n))(params)
    fb, pose = kin["feet_body"], kin["body_pose"]  # (B, K, 6, 3), (B, K, 6)
    B, K = fb.shape[:2]
    N = B * K
    one = runtime_one(fb)  # see crabgait_jax._fusion: what XLA keeps in memory
    # targets as one contiguous (6, N) row per coordinate (a reshape after the transpose makes
    # XLA copy it once; a plain transpose would be sunk into every consumer as strided reads)
    x, y, z = keep(jnp.transpose(fb.reshape(N, 6, 3), (2, 1, 0)).reshape(3, 6 * N), one).reshape(3, 6, N)
    q, geom_ok = closed_form_soa(robot, x, y, z)
    qn = robot.q_nominal.astype(x.dtype)
    q = keep([jnp.where(jnp.isfinite(qk), qk, qn[:, k, None]) for k, qk in enumerate(q)], one)
    off = joint_thetas(robot, jnp.zeros_like(qn))
    origins, coms = leg_chain_soa(robot, [qk + off[:, k, None] for k, qk in enumerate(q)], one)
    foot = origins[4]
    residual, reachable = ik_verdict(robot, q, [foot[0] - x, foot[1] - y, foot[2] - z], geom_ok,
                                     legs_first=True)
    pose_n = pose.reshape(N, 6)
    Rm = rpy_matrix(pose_n[:, 3], pose_n[:, 4], pose_n[:, 5])  # the attitude's entries as (N,) rows
    R_rows = keep([[Rm[:, i, j] for j in range(3)] for i in range(3)], one)
    p_rows = keep([pose_n[:, i] for i in range(3)], one)
    speed, flow = keep([jnp.repeat(cur.speed, K), jnp.repeat(cur.direction, K)], one)
    ld = loads_soa(robot, origins, coms, R_rows, p_rows, speed, flow, one)
    sets = lambda v: [c.reshape(B, K) for c in v]  # noqa: E731
    yaw = pose[:, 0, 5] - params.posture[:, 2]
    d = motion_direction(params, yaw)  # (B, 2)
    direction = [jnp.broadcast_to(d[:, i, None], (B, K)) for i in range(2)]
    contact = cycle_tables(schedule, n).contact
    feet_g = jnp.where(contact[..., None], kin["feet_ground"].at[..., 2].set(0.0), kin["feet_ground"])
    m = all_margins_soa(jnp.transpose(feet_g, (2, 3, 0, 1)), contact, sets(ld.com), sets(ld.force),
                        sets(ld.moment), direction, one)
    q_set = jnp.transpose(jnp.stack(q, 0).reshape(4, 6, B, K), (2, 3, 1, 0))  # (B, K, 6, 4)
    legs = lambda v: jnp.transpose(v.reshape(6, B, K), (1, 2, 0))  # noqa: E731
    return jax.vmap(lambda pp, mm, qq, rr, ee: _cycle_verdicts(robot, schedule, pp, mm, qq, rr, ee, n,
                                                              temperature))(
        params, m, q_set, legs(reachable), legs(residual))
