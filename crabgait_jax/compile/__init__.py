"""Compiler infrastructure, applied from the engine: the persistent compilation cache
(:mod:`.cache`), per-program XLA options (:mod:`.options`), the fusion policy the engine sets while it
traces (:mod:`.policy`), traced kernels kept between runs (:mod:`.kernel_store`), the device single-device
work commits to (:mod:`.devices`), a task in a thread (:mod:`.threads`).

May import: :mod:`crabgait_jax.io`.
"""
