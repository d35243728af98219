"""``crabgait_jax.replay`` is :mod:`crabgait_jax.physics.replay` (the same module object), kept at the top
because users' scripts import it by this name."""

import sys

from .physics import replay as _module

sys.modules[__name__] = _module
