"""The batched per-set pipeline (:mod:`.pipeline`: trajectory → IK → loads → margins → cycle
verdicts), the named parameters of sweeps and the optimiser (:mod:`.params`), the sweep kernel and its
sharded dispatch (:mod:`.kernel`), runs of segments simulated sample by sample (:mod:`.run`). The one
place where compiler policy (fusion barriers, the IK search's loop form, compile presets) is applied.

May import: :mod:`crabgait_jax.stability`, :mod:`crabgait_jax.gait` and below.
"""
