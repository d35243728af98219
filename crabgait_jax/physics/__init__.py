"""Rigid-body physics: a planned run replayed in MuJoCo C or MJX with the same water loads
(:mod:`.replay`), and a finished sweep's sets replayed against their static verdicts (:mod:`.validate`).

May import: :mod:`crabgait_jax.sweep`, :mod:`crabgait_jax.engine` and below.
"""
