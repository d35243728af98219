"""``crabgait_jax.gaits`` is :mod:`crabgait_jax.gait.gaits` (the same module object), kept at the top
because users' scripts import it by this name."""

import sys

from .gait import gaits as _module

sys.modules[__name__] = _module
