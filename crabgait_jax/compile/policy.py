"""The compile policy: how the engine has XLA compile the model's batch forms, set while it traces
them, so that no model function takes a compiler argument.

Two choices, held in a :class:`Policy`:

- ``materialise`` — fusion barriers. XLA CPU fuses cheap element-wise producers (``sin``,
  ``cos``, ``multiply``, ``add``, ``select``) into *every* consumer fusion, so a value used by
  many consumers (a joint's sine, a rotation entry of the leg chain) is recomputed in each of
  them. It does not duplicate ``divide``: its result is computed once and kept. Where the policy
  materialises, :func:`keep` divides a value by a run-time 1.0 of its own shape, so XLA keeps it
  in memory (dividing by a broadcast scalar 1.0 is not enough: XLA rewrites it as a
  multiplication by the reciprocal, which it duplicates again; ``lax.optimization_barrier`` is
  removed by XLA CPU before fusion). The values are unchanged (``x / 1.0``).
- ``ik_search_loop`` — the complete IK's search over its two yaw branches as two passes of one
  loop body instead of unrolled (:func:`crabgait_jax.model.ik.closed_form_soa`): the same choice,
  less code to compile, for programs compiled with XLA's loop emitters.

The model calls the hooks :func:`keep` and :func:`search_loop`; outside :func:`applied` they are
the identity and ``False``, and inside a function marked :func:`plain` (the per-sample forms)
:func:`keep` is the identity too. The engine enters :func:`applied` while it traces a program
(:mod:`crabgait_jax.engine.pipeline`, :mod:`crabgait_jax.engine.kernel`). What each choice
costs and saves is measured in ``docs/performance.md``.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["Policy", "applied", "plain", "keep", "search_loop", "runtime_one"]


@dataclasses.dataclass(frozen=True)
class Policy:
    materialise: bool = False
    ik_search_loop: bool = False


_ACTIVE: contextvars.ContextVar = contextvars.ContextVar("crabgait_jax_policy", default=(Policy(), None))


def runtime_one(anchor):
    """Exactly 1.0, computed at run time from an element of ``anchor`` (so XLA cannot fold it;
    non-finite values are masked, so it is 1.0 whatever the data)."""
    a = jnp.ravel(anchor)[0]
    return 1.0 + 0.0 * jnp.where(jnp.isfinite(a), a, 0.0)


@contextlib.contextmanager
def applied(anchor=None, **changes):
    """Trace the model inside this block under the active policy with ``changes``
    (``materialise=``, ``ik_search_loop=``). Materialising needs ``anchor``: any traced array of
    the program, from which the run-time 1.0 is computed (once per block)."""
    policy, one = _ACTIVE.get()
    new = dataclasses.replace(policy, **changes)
    if not new.materialise:
        one = None
    elif one is None or "materialise" in changes:
        if anchor is None:
            raise ValueError("materialise=True needs an anchor: a traced array of the program")
        one = runtime_one(anchor)
    token = _ACTIVE.set((new, one))
    try:
        yield new
    finally:
        _ACTIVE.reset(token)


def plain(fn):
    """``fn`` traced without fusion barriers wherever it is called: for the per-sample forms (array
    of structures), whose values no batch shares — the robot's nominal stance inside the batch
    pipeline is one."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with applied(materialise=False):
            return fn(*args, **kwargs)

    return wrapper


def search_loop() -> bool:
    """Whether the IK search is traced as a loop (the active policy's ``ik_search_loop``)."""
    return _ACTIVE.get()[0].ik_search_loop


def keep(tree):
    """``tree`` unchanged in value; materialised once by XLA where the active policy says so
    (``x / 1.0`` by a run-time 1.0 of each leaf's shape), else as is. Non-float leaves (masks) pass
    unchanged."""
    one = _ACTIVE.get()[1]
    if one is None:
        return tree

    def one_like(v):  # 1.0 of v's shape that XLA cannot rewrite as a broadcast scalar
        return one.astype(v.dtype) + 0.0 * jnp.where(jnp.isfinite(v), v, 0.0)

    return jax.tree.map(lambda v: v / one_like(v) if jnp.issubdtype(v.dtype, jnp.floating) else v, tree)
