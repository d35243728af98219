"""Static stability: support edges and the margins (SSM, fluid SSM, longitudinal, NESM,
energy margin under water, force angle) in :mod:`.margins`; the standing feet's contact forces
(the friction they need, the stiffness-weighted distribution, the joint torques) in
:mod:`.contact`.

May import: :mod:`crabgait_jax.model` and below.
"""
