"""``crabgait_jax.ik`` is :mod:`crabgait_jax.model.ik` (the same module object), kept at the top
because users' scripts import it by this name."""

import sys

from .model import ik as _module

sys.modules[__name__] = _module
