"""The optional parts (extras) and one clear line when one is missing."""

from __future__ import annotations

import importlib

from ..io.config import ConfigError

__all__ = ["MissingExtra", "require"]

EXTRAS = {"matplotlib": "plots", "PIL": "plots", "mujoco": "mujoco"}


class MissingExtra(ConfigError):
    """An optional dependency is not installed; ``str(err)`` says which extra brings it."""


def require(module: str, what: str):
    """Import ``module`` (needed for ``what``) or raise :class:`MissingExtra` naming the extra."""
    try:
        return importlib.import_module(module)
    except ImportError:
        top = module.split(".")[0]
        extra = EXTRAS.get(top, "all")
        raise MissingExtra(f"{what} needs {top}, which is not installed: "
                           f"pip install 'crabgait_jax[{extra}]'") from None
