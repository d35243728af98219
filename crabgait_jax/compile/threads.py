"""One task in a thread of its own: :func:`in_thread` returns its ``Future``, and the thread ends
with the task (no pool is left behind: :func:`crabgait_jax.cli.entry` takes the normal exit
while a thread other than a daemon still runs)."""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

__all__ = ["in_thread"]


def in_thread(fn, *args, name: str = "crabgait") -> Future:
    """Run ``fn(*args)`` in a new thread (named ``name``); ``.result()`` gives its value or
    raises its exception."""
    pool = ThreadPoolExecutor(1, thread_name_prefix=name)
    try:
        return pool.submit(fn, *args)
    finally:
        pool.shutdown(wait=False)  # the thread ends with its one task
