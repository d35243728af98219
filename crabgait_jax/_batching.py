"""Batch handling at the API edge: per-sample cores, ``jnp.vectorize``d over any leading dims.

Cores are written for one robot configuration (no batch dims), so they stay correct under
``jax_numpy_rank_promotion="raise"``; the public functions accept ``(..., core shape)``.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp

__all__ = ["batched"]


def batched(signature: str):
    """Decorate ``core(robot, *arrays)`` so every array argument may carry leading batch dims."""

    def deco(core):
        vec = jnp.vectorize(core, excluded=frozenset({0}), signature=signature)

        @functools.wraps(core)
        def wrapper(robot, *args):
            return vec(robot, *(jnp.asarray(a) for a in args))

        return wrapper

    return deco
