"""``crabgait_jax.terrain`` is :mod:`crabgait_jax.model.terrain` (the same module object): the ground
model — a plane and a height map, heights, normals, the feet's plane, the body's tilt."""

import sys

from .model import terrain as _module

sys.modules[__name__] = _module
