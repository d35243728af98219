"""``crabgait_jax.store`` is :mod:`crabgait_jax.sweep.store` (the same module object), kept at the top
because users' scripts import it by this name."""

import sys

from .sweep import store as _module

sys.modules[__name__] = _module
