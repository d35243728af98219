"""The float32 sin/cos, atan2 and arccos of the hot path against NumPy float64.

Why they exist (reproduce): on jaxlib 0.10 CPU, ``jax.jit(jnp.arctan2)`` over 10^6 float32
elements takes ≈ 23 ns per element (a scalar library call), ``jnp.arccos`` ≈ 18 ns, ``jnp.sin``
≈ 3.6 ns, while ``jnp.exp`` takes ≈ 0.9 ns; ``crabgait_jax.model.fastmath``'s versions take 0.7, 1.5
and 0.5 (sin and cos together) ns (time ``jax.jit(f)(x).block_until_ready()``, medians of 15).
"""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from crabgait_jax.model import fastmath as fm

F32 = np.float32


def _err(got, want):
    return float(np.max(np.abs(np.asarray(got, np.float64) - want)))


def test_sin_cos_accuracy():
    x = np.random.default_rng(0).uniform(-100, 100, 1 << 18).astype(F32)
    x[:6] = [0.0, -0.0, np.pi / 2, -np.pi, 3 * np.pi / 4, 1e-30]
    s, c = jax.jit(fm.sin_cos)(x)
    assert s.dtype == c.dtype == jnp.float32
    x64 = x.astype(np.float64)
    assert _err(s, np.sin(x64)) <= 2.5e-7
    assert _err(c, np.cos(x64)) <= 2.5e-7


def test_atan2_accuracy_and_quadrants():
    rng = np.random.default_rng(1)
    yx = (rng.normal(size=(2, 1 << 18)) * 10.0 ** rng.uniform(-4, 4, (2, 1 << 18))).astype(F32)
    got = jax.jit(fm.atan2)(yx[0], yx[1])
    assert _err(got, np.arctan2(*yx.astype(np.float64))) <= 4e-7
    # the axes and signed zeros as NumPy
    y = np.array([0.0, -0.0, 0.0, -0.0, 1.0, -1.0, 0.0, 2.0, -3.0], F32)
    x = np.array([1.0, 1.0, -1.0, -1.0, 0.0, 0.0, 0.0, 2.0, -3.0], F32)
    np.testing.assert_allclose(np.asarray(fm.atan2(y, x)), np.arctan2(y, x), atol=3e-7, rtol=0)
    assert np.array_equal(np.signbit(np.asarray(fm.atan2(y, x))), np.signbit(np.arctan2(y, x)))


def test_arccos_accuracy_and_domain():
    u = np.random.default_rng(2).uniform(-1, 1, 1 << 18).astype(F32)
    u[:5] = [1.0, -1.0, 0.0, np.nextafter(F32(1), F32(0)), np.nextafter(F32(-1), F32(0))]
    assert _err(jax.jit(fm.arccos)(u), np.arccos(u.astype(np.float64))) <= 5e-7
    assert np.all(np.isnan(np.asarray(fm.arccos(np.array([1.5, -1.01], F32)))))


def test_nan_and_inf_propagate():
    bad = np.array([np.nan, np.inf, -np.inf], F32)
    assert np.all(np.isnan(np.asarray(fm.sin_cos(bad)[0])))
    assert np.all(np.isnan(np.asarray(fm.sin_cos(bad)[1])))
    assert np.all(np.isnan(np.asarray(fm.atan2(np.full(3, np.nan, F32), np.ones(3, F32)))))
    assert np.all(np.isnan(np.asarray(fm.atan2(np.ones(3, F32), np.full(3, np.nan, F32)))))
    assert np.isnan(float(fm.arccos(F32(np.nan))))
    # one infinite input as NumPy; both infinite: NaN (documented)
    inf = F32(np.inf)
    assert float(fm.atan2(inf, F32(1))) == np.float32(np.pi / 2)
    assert float(fm.atan2(F32(1), -inf)) == np.float32(np.pi)
    assert float(fm.atan2(F32(-2), inf)) == 0.0
    assert np.isnan(float(fm.atan2(inf, inf)))


def test_float64_is_jax_own():
    """Float64 takes jnp's functions: float64 results and tests do not move."""
    x = np.random.default_rng(3).uniform(-5, 5, (2, 64))
    s, c = fm.sin_cos(jnp.asarray(x[0]))
    assert np.array_equal(np.asarray(s), np.asarray(jnp.sin(x[0])))
    assert np.array_equal(np.asarray(c), np.asarray(jnp.cos(x[0])))
    assert np.array_equal(np.asarray(fm.atan2(jnp.asarray(x[0]), jnp.asarray(x[1]))),
                          np.asarray(jnp.arctan2(x[0], x[1])))
    u = np.clip(x[0] / 5, -1, 1)
    assert np.array_equal(np.asarray(fm.arccos(jnp.asarray(u))), np.asarray(jnp.arccos(u)))


def test_gradients_float32():
    """Autodiff through the polynomials: the derivatives of the functions to float32 accuracy."""
    x = np.random.default_rng(4).uniform(-6, 6, 256).astype(F32)
    ds = jax.vmap(jax.grad(lambda v: fm.sin_cos(v)[0]))(x)
    dc = jax.vmap(jax.grad(lambda v: fm.sin_cos(v)[1]))(x)
    assert _err(ds, np.cos(x.astype(np.float64))) <= 2e-6
    assert _err(dc, -np.sin(x.astype(np.float64))) <= 2e-6
    y = np.random.default_rng(5).uniform(-3, 3, (2, 256)).astype(F32)
    gy, gx = jax.vmap(jax.grad(fm.atan2, argnums=(0, 1)))(y[0], y[1])
    r2 = (y[0].astype(np.float64) ** 2 + y[1].astype(np.float64) ** 2)
    np.testing.assert_allclose(np.asarray(gy), y[1] / r2, rtol=2e-5, atol=2e-6)
    np.testing.assert_allclose(np.asarray(gx), -y[0] / r2, rtol=2e-5, atol=2e-6)
    u = np.random.default_rng(6).uniform(-0.95, 0.95, 256).astype(F32)
    ga = jax.vmap(jax.grad(fm.arccos))(u)
    np.testing.assert_allclose(np.asarray(ga), -1 / np.sqrt(1 - u.astype(np.float64) ** 2), rtol=2e-5)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e3, 1e3, width=32, allow_subnormal=False),
       st.floats(-1e3, 1e3, width=32, allow_subnormal=False))
def test_atan2_property(y, x):
    """Any float32 pair: within 4e-7 rad of NumPy float64 (3 ulp of π), and in [−π, π].
    (Subnormal inputs are excluded: XLA CPU flushes them to zero, as it does for jnp.arctan2.)"""
    got = float(fm.atan2(F32(y), F32(x)))
    assert -np.pi - 1e-6 <= got <= np.pi + 1e-6
    want = np.arctan2(np.float64(F32(y)), np.float64(F32(x)))
    assert abs(got - want) <= 4e-7 or abs(abs(got - want) - 2 * np.pi) <= 4e-7
