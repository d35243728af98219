"""The robot and its physics at one instant: the ``Robot`` pytree and its validation
(:mod:`.robot`, :mod:`.dynamics`), rotations (:mod:`.spatial`), DH forward kinematics (:mod:`.kinematics`),
the complete and the numerical IK (:mod:`.ik`), gravity, buoyancy and current loads (:mod:`.loads`,
:mod:`.hydro`), the servos' speed limit as a lag (:mod:`.servo`), the robot as MJCF (:mod:`.mjcf`);
float32 transcendentals (:mod:`.fastmath`) and
per-leg broadcasting (:mod:`.batching`).

May import: :mod:`crabgait_jax.io`, :mod:`crabgait_jax.compile` (the policy hook only).
"""
