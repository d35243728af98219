"""Vectorisable float32 ``sin``/``cos``, ``atan2`` and ``arccos`` for the batch-minor hot path.

XLA CPU (jaxlib 0.10) emits ``exp``, ``log``, ``sqrt`` and division as vector code, but ``atan2``
and ``acos`` as scalar library calls and ``sin``/``cos`` with a slow general range reduction
(``crabgait bench`` times jnp's beside these; ``docs/performance.md``). The kernel takes a dozen
of these per leg and sample.

Here they are written from multiplies, adds, selects, one division and one square root, which XLA
vectorises and fuses: Cody–Waite range reduction by π/2 and minimax polynomials on [−π/4, π/4]
(Cephes ``sinf``/``cosf``), and ``atan`` on [0, tan π/8] after the octant reduction (Cephes
``atanf``). Accuracy, float32 (tested against NumPy float64): ``sin_cos`` ≤ 2.5e-7 absolute for
|x| ≤ 100, ``atan2`` ≤ 4e-7 rad, ``arccos`` ≤ 5e-7 rad. NaN in, NaN out; ``atan2(±0, x)`` and
the signs of the quadrants follow NumPy (subnormal inputs are flushed to zero, as XLA CPU
does). Float64 inputs take ``jnp``'s own functions (exact to rounding), so float64 results (and
tests) are unchanged. All are differentiable (autodiff through the polynomials: the derivatives
to the same relative accuracy, tested).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["sin_cos", "atan2", "arccos"]


def _fast(x) -> bool:
    return jnp.asarray(x).dtype == jnp.float32


def sin_cos(x):
    """``(sin x, cos x)`` (same shape as ``x``)."""
    if not _fast(x):
        return jnp.sin(x), jnp.cos(x)
    n = jnp.round(x * np.float32(2.0 / np.pi))
    # x − n π/2 in three parts (exact products for |n| < 2^9 of the first two)
    r = ((x - n * np.float32(1.5703125)) - n * np.float32(4.837512969970703125e-4)) \
        - n * np.float32(7.54978995489188216e-8)
    z = r * r
    s = r + r * z * (np.float32(-1.6666654611e-1) + z * (np.float32(8.3321608736e-3)
                                                         + z * np.float32(-1.9515295891e-4)))
    c = 1.0 - 0.5 * z + z * z * (np.float32(4.166664568298827e-2) + z * (
        np.float32(-1.388731625493765e-3) + z * np.float32(2.443315711809948e-5)))
    q = n - 4.0 * jnp.floor(n * 0.25)  # quadrant 0..3 (as a float: selects stay vectorised)
    swap = (q == 1.0) | (q == 3.0)
    sin = jnp.where(swap, c, s)
    cos = jnp.where(swap, s, c)
    sin = jnp.where(q >= 2.0, -sin, sin)
    cos = jnp.where((q == 1.0) | (q == 2.0), -cos, cos)
    return sin, cos


def _atan_unit(a):
    """``atan(a)`` for ``a`` in [0, 1]."""
    big = a > np.float32(0.4142135623730950)  # tan(π/8)
    t = jnp.where(big, (a - 1.0) / (a + 1.0), a)
    z = t * t
    p = ((np.float32(8.05374449538e-2) * z - np.float32(1.38776856032e-1)) * z
         + np.float32(1.99777106478e-1)) * z - np.float32(3.33329491539e-1)
    return jnp.where(big, np.float32(np.pi / 4), 0.0) + t + t * z * p


def atan2(y, x):
    """``atan2(y, x)`` in [−π, π] (broadcasting). One infinite input is handled as NumPy does;
    both infinite give NaN (NumPy: an odd multiple of π/4), which the kernel's finiteness checks
    then catch."""
    if not (_fast(x) and _fast(y)):
        return jnp.arctan2(y, x)
    y, x = jnp.broadcast_arrays(y, x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = _atan_unit(lo / jnp.where(hi > 0, hi, 1.0))
    a = jnp.where(ay > ax, np.float32(np.pi / 2) - a, a)
    a = jnp.where(jnp.signbit(x), np.float32(np.pi) - a, a)
    a = jnp.where(jnp.signbit(y), -a, a)
    return jnp.where(jnp.isnan(x) | jnp.isnan(y), jnp.nan, a)


def arccos(x):
    """``arccos x`` for ``x`` in [−1, 1] (NaN outside, as NumPy)."""
    if not _fast(x):
        return jnp.arccos(x)
    s = jnp.sqrt((1.0 - x) * (1.0 + x))  # NaN for |x| > 1
    return atan2(s, x)
