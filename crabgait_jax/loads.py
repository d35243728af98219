"""``crabgait_jax.loads`` is :mod:`crabgait_jax.model.loads` (the same module object), kept at the top
because users' scripts import it by this name."""

import sys

from .model import loads as _module

sys.modules[__name__] = _module
