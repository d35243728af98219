"""Batch handling at the API edge: per-sample cores, ``jnp.vectorize``d over any leading dims.

Cores are written for one robot configuration (no batch dims), so they stay correct under
``jax_numpy_rank_promotion="raise"``; the public functions accept ``(..., core shape)``.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

__all__ = ["batched", "per_leg", "pad_index"]


def batched(signature: str):
    """Decorate ``core(robot, *arrays)`` so every array argument may carry leading batch dims."""

    def deco(core):
        vec = jnp.vectorize(core, excluded=frozenset({0}), signature=signature)

        @functools.wraps(core)
        def wrapper(robot, *args):
            return vec(robot, *(jnp.asarray(a) for a in args))

        return wrapper

    return deco


def per_leg(c, like):
    """A per-leg constant ``(6,)`` (or a scalar) shaped to broadcast against a structure-of-arrays
    value ``like (6, *batch)``, in its dtype."""
    c = jnp.asarray(c, like.dtype)
    return c.reshape(c.shape + (1,) * (like.ndim - c.ndim))


def pad_index(start: int, size: int, n: int) -> np.ndarray:
    """Indices ``start … start + size − 1`` into ``n`` items, those past the end repeating the
    last: a fixed-size call padded with copies of a real item (finite, in the domain), whose
    results past ``n`` are dropped."""
    return np.minimum(np.arange(start, start + size), n - 1)
