"""The servos' speed limit: the lag of rate-limited targets, by hand, and the sweep kernel's
per-sample recursion against the replay's dense target table."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crabgait_jax.model.servo import cycle_lag_max, rate_limited


def test_lag_by_hand():
    """Steps (1, 1, −1, −1) a cycle, at most 0.6 a step: lag 0.4, 0.8, then the plan turns and
    the gap closes half-way through the step (0.8 at 1.6 a step), the rest of it at −0.4 a step:
    −0.2, then −0.6; cycle 2: 0.25, 0.65, −0.2375, −0.6375 — the largest 0.8; a padded copy
    (valid False) changes nothing; within the limit, 0."""
    steps = np.array([1.0, 1.0, -1.0, -1.0])
    assert float(cycle_lag_max(steps, 0.6)) == pytest.approx(0.8, abs=1e-15)
    padded = np.array([1.0, 1.0, 5.0, -1.0, -1.0])
    ok = np.array([True, True, False, True, True])
    assert float(cycle_lag_max(padded, 0.6, ok)) == pytest.approx(0.8, abs=1e-15)
    assert float(cycle_lag_max(steps, 1.0)) == 0.0
    assert float(cycle_lag_max(steps, 0.6, cycles=1)) == pytest.approx(0.8, abs=1e-15)
    # the servos' own lag at each sample added before the maximum: |−0.6375| + 0.3 at the last
    off = np.array([0.0, 0.0, 0.0, 0.3])
    assert float(cycle_lag_max(steps, 0.6, offset=off)) == pytest.approx(0.9375, abs=1e-12)
    from crabgait_jax.model.servo import lag_step

    e = 0.0
    for dq, want in zip([1.0, 1.0, -1.0, -1.0] * 2, [0.4, 0.8, -0.2, -0.6, 0.25, 0.65, -0.2375, -0.6375]):
        e = float(lag_step(e, dq, 0.6))
        assert e == pytest.approx(want, abs=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(3, 12), st.sampled_from([10, 100, 400]))
def test_samples_recursion_equals_dense_targets(seed, K, sub):
    """The kernel's closed form at the plan's samples against the replay's targets at every step
    of the plan interpolated linearly between them (``sub`` steps a sample), over two cycles of a
    random periodic plan of 3 joints: within two of the table's steps (its discrete tracking
    overshoots where the plan turns by at most a step each time; measured ≤ 1.2)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(0.0, 1.0, (K, 3))
    limit = rng.uniform(0.2, 1.5, 3)  # a sample step's most
    plan = np.concatenate([q, q, q[:1]])  # two cycles, back to the start
    t = np.arange(len(plan))
    dense_t = np.linspace(0.0, t[-1], (len(plan) - 1) * sub + 1)
    want = np.stack([np.interp(dense_t, t, plan[:, j]) for j in range(3)], -1)[None]
    _, dense = rate_limited(want, limit / sub)
    steps = np.roll(q, -1, 0) - q
    lag = np.asarray(cycle_lag_max(steps, limit)).max()
    assert lag == pytest.approx(dense[0], abs=2.0 * limit.max() / sub)
