"""``crabgait_jax.kinematics`` is :mod:`crabgait_jax.model.kinematics` (the same module object), kept at the top
because users' scripts import it by this name."""

import sys

from .model import kinematics as _module

sys.modules[__name__] = _module
