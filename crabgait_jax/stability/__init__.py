"""Static stability: support edges and the margins (SSM, fluid SSM, longitudinal, NESM,
energy margin under water, force angle) in :mod:`.margins`.

May import: :mod:`crabgait_jax.model` and below.
"""
