"""``crabgait_jax.margins`` is :mod:`crabgait_jax.stability.margins` (the same module object), kept at the top
because users' scripts import it by this name."""

import sys

from .stability import margins as _module

sys.modules[__name__] = _module
