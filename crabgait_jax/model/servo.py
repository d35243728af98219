"""The position servos' speed limit: a servo target moves no faster than its joint's ``qd_max``,
so a plan that needs more arrives late, by the *lag* — the planned angle minus the target.

On a plan linear between its samples (as the replay interpolates it) the lag after each sample
step ``Δq_k = q_{k+1} − q_k``, the target moving at most ``s = qd_max · Δt`` a step, is a closed
form of the lag before it (:func:`lag_step`: the target closes the gap, then follows), and the
lag's largest value falls on a sample (within a step it moves linearly toward 0, then away),
from ``e = 0`` where the target starts on the plan. :func:`cycle_lag_max` runs it over whole
periodic cycles (what the sweep kernel judges); :func:`rate_limited` is the same limit on a
densely sampled target table (what the replay feeds its servos at every physics step, in NumPy;
a step there is the physics timestep, and the table's lag tends to the closed form's as it
shrinks). Tested together: on one plan the two agree to a fraction of the table's step
(``tests/model/test_servo.py``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["LAG_LIMIT", "lag_step", "cycle_lag_max", "rate_limited"]

#: rad: a joint this far off its planned angle could not follow the plan (the replay's
#: ``lagged``, ``LAG_JOINT``, on the simulated joints); the contact verdict's limit on the
#: predicted tracking error, ``joint_lag_max``
LAG_LIMIT = math.radians(5.0)


def _shrink(d, s):
    return d - jnp.clip(d, -s, s)


def lag_step(e, dq, s):
    """The lag after one sample step: from lag ``e`` the plan moves ``dq`` at a constant speed
    while the target moves at most ``s`` toward it — first closing the gap (the gap changes by
    ``dq − s·sign(e)``), and, where it closes within the step, following from there (the rest of
    the step at ``shrink(dq, s)``). Exact for a plan linear between its samples; broadcasts."""
    sg = jnp.where(e == 0, jnp.sign(dq), jnp.sign(e))
    rate = dq - s * sg
    closes = (sg * rate < 0) & (jnp.abs(e) < jnp.abs(rate))
    t = jnp.abs(e) / jnp.where(closes, jnp.abs(rate), 1.0)  # when the gap closes
    return jnp.where(closes, _shrink(dq, s) * (1.0 - t), e + rate)


def cycle_lag_max(steps, limit, valid=None, cycles: int = 2, offset=None):
    """The largest lag of rate-limited targets over ``cycles`` periodic cycles, from a target on
    the plan at the cycle's start.

    ``steps (K, ...)``: the plan's change from each sample to the next (the last to the cycle's
    first); ``limit (...)`` (broadcasting): the most a target moves in one sample step
    (``qd_max · Δt``); ``valid (K,)`` bool, optional: the steps of the cycle's own samples (a
    padded cycle's copies are skipped); ``offset (K, ...)``, optional: added to ``|e|`` after each
    step before the maximum (the servos' own lag at the sample the step ends on). Returns the
    largest ``|e_k| (+ offset)`` ``(...)``, in the steps' units. Two cycles give the steady
    state wherever the target catches up with the plan once a cycle (the recursion is monotone
    in its start: the second cycle starts behind the first); where it never does, the lag grows
    from cycle to cycle and its two-cycle value says so."""
    steps = jnp.asarray(steps)
    ok = jnp.ones(steps.shape[:1], bool) if valid is None else jnp.asarray(valid)
    extra = jnp.zeros_like(steps) if offset is None else jnp.broadcast_to(offset, steps.shape)
    xs = tuple(jnp.concatenate([v] * cycles) for v in (steps, ok, extra))

    def step(carry, x):
        e, top = carry
        dq, live, add = x
        e = jnp.where(live, lag_step(e, dq, limit), e)
        return (e, jnp.where(live, jnp.maximum(top, jnp.abs(e) + add), top)), None

    zero = jnp.zeros(jnp.broadcast_shapes(steps.shape[1:], jnp.shape(limit)), steps.dtype)
    (_, top), _ = jax.lax.scan(step, (zero, zero), xs)
    return top


def rate_limited(want, limit):
    """Targets that follow ``want (W, n, J)`` (``n`` steps, ``J`` joints) moving no more than
    ``limit (J,)`` a step, from ``want[:, 0]``: ``(targets (W, n, J), largest lag (W,))``, NumPy."""
    want = np.asarray(want, np.float64)
    out = np.empty_like(want)
    out[:, 0] = want[:, 0]
    for k in range(1, want.shape[1]):
        out[:, k] = out[:, k - 1] + np.clip(want[:, k] - out[:, k - 1], -limit, limit)
    return out, np.abs(out - want).max(axis=(1, 2))
