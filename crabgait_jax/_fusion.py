"""Control over what XLA CPU keeps in memory in the batch-minor (structure-of-arrays) kernels.

XLA CPU fuses cheap element-wise producers — ``sin``, ``cos``, ``multiply``, ``add``, ``select`` —
into *every* consumer fusion, so a value used by many consumers (a joint's sine, a rotation
entry of the leg chain) is recomputed in each of them; with the chain's depth that is tens of
times the arithmetic of the chain. It does not duplicate "expensive" ops such as ``divide``:
their result is computed once and kept in memory. :func:`keep` divides by a run-time 1.0 of the
value's own shape, so the values it is given are computed once, at the cost of one division per
element. (Dividing by a broadcast scalar 1.0 is not enough: XLA rewrites it as a multiplication by
the reciprocal, which it duplicates again — measured: the load moments then re-summed all 24 link
terms in each of their fusions, and the kernel ran 1.7 x slower.)
(``lax.optimization_barrier`` would say the same but XLA CPU removes it before fusion.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["runtime_one", "keep"]


def runtime_one(anchor):
    """Exactly 1.0, computed at run time from an element of ``anchor`` (so XLA cannot fold it;
    non-finite values are masked, so it is 1.0 whatever the data)."""
    a = jnp.ravel(anchor)[0]
    return 1.0 + 0.0 * jnp.where(jnp.isfinite(a), a, 0.0)


def keep(tree, one):
    """``tree`` unchanged in value (``x / 1.0``), materialised once by XLA; ``one`` ``None``: as is.
    Non-float leaves (masks) pass unchanged."""
    if one is None:
        return tree

    def one_like(v):  # 1.0 of v's shape that XLA cannot rewrite as a broadcast scalar
        return one.astype(v.dtype) + 0.0 * jnp.where(jnp.isfinite(v), v, 0.0)

    return jax.tree.map(lambda v: v / one_like(v) if jnp.issubdtype(v.dtype, jnp.floating) else v, tree)
