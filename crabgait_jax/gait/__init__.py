"""Gaits in time: leg-pair and gait-schedule vectors (:mod:`.gaits`, eq 4-5), the cosine foot
and body trajectories of one cycle (:mod:`.trajectory`, eq 6-11), posture about a movable rotation
centre (:mod:`.posture`, eq 12-16).

May import: :mod:`crabgait_jax.model` and below.
"""
