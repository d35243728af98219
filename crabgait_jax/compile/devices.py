"""The device that single-device work runs on — the optimiser's steps and kernel calls, the run
simulation's stored programs, a sweep's re-evaluation of chosen sets — chosen by one rule:
JAX's default device (``jax_default_device``, or ``with jax.default_device(...)``: a device or a
platform name), else the first device. (A sweep shards its calls over every device instead:
:mod:`crabgait_jax.sweep`.)

Work is committed to this device from its first input on: ``jax.jit`` compiles a program per
input placement, so host inputs and the previous program's outputs must land on the same one."""

from __future__ import annotations

__all__ = ["default_device", "in_thread_on_device"]


def default_device():
    """The device single-device work commits its inputs to (see the module's docstring), read
    now — in this thread: ``jax.default_device`` contexts are thread-local."""
    import jax

    dev = jax.config.jax_default_device
    if isinstance(dev, str):  # a platform name: its first device
        return jax.devices(dev)[0]
    return dev if dev is not None else jax.devices()[0]


def in_thread_on_device(fn, *args, name: str = "crabgait"):
    """:func:`crabgait_jax.compile.threads.in_thread` of ``fn(*args)`` under this thread's
    ``jax_default_device`` (a ``jax.default_device`` context does not reach another thread). The
    setting is part of ``jax.jit``'s cache key, so the thread takes the caller's very value — the
    context only where the caller's differs from the thread's own — and programs it compiles are
    the caller's next calls' (tested: each compiled once)."""
    import jax

    from ..compile.threads import in_thread

    want = jax.config.jax_default_device

    def on_device():
        if jax.config.jax_default_device == want:
            return fn(*args)
        with jax.default_device(want):
            return fn(*args)

    return in_thread(on_device, name=name)
