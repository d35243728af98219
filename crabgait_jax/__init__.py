"""crabgait_jax: batched, differentiable static gaits of the subsea hexapod Crabster (CR200).

Data flow (one way): config → Robot → schedule → trajectory → IK → loads & margins →
cycle reductions → sweep / optimise → files & plots.
"""

__version__ = "0.1.0"

# The public names load their modules on first use (PEP 562), so that importing a submodule that
# needs no JAX (the plot workers: :mod:`crabgait_jax.viz.plot_worker`) does not start JAX's import.
_EXPORTS = {
    "ConfigError": "io.config", "solve_ik": "model.ik", "solve_ik_closed_form": "model.ik",
    "solve_ik_numerical": "model.ik", "IKResult": "model.ik", "forward_kinematics": "model.kinematics",
    "leg_frames": "model.kinematics", "leg_jacobian": "model.kinematics", "link_coms": "model.kinematics",
    "robot_com": "model.kinematics", "to_mjcf": "model.mjcf", "Robot": "model.robot",
    "load_robot": "model.robot",
}

__all__ = [
    "__version__", "ConfigError", "Robot", "load_robot", "forward_kinematics", "leg_frames",
    "leg_jacobian", "link_coms", "robot_com", "solve_ik", "solve_ik_closed_form",
    "solve_ik_numerical", "IKResult", "to_mjcf",
]


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
