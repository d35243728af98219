"""``crabgait_jax.trajectory`` is :mod:`crabgait_jax.gait.trajectory` (the same module object), kept at the top
because users' scripts import it by this name."""

import sys

from .gait import trajectory as _module

sys.modules[__name__] = _module
