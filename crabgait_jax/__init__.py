"""crabgait_jax: batched, differentiable static gaits of the subsea hexapod Crabster (CR200).

Data flow (one way): config → Robot → schedule → trajectory → IK → loads & margins →
cycle reductions → sweep / optimise → files & plots.
"""

__version__ = "0.1.0"

from .config import ConfigError
from .ik import IKResult, solve_ik, solve_ik_closed_form, solve_ik_numerical
from .kinematics import forward_kinematics, leg_frames, leg_jacobian, link_coms, robot_com
from .mjcf import to_mjcf
from .robot import Robot, load_robot

__all__ = [
    "__version__", "ConfigError", "Robot", "load_robot", "forward_kinematics", "leg_frames",
    "leg_jacobian", "link_coms", "robot_com", "solve_ik", "solve_ik_closed_form",
    "solve_ik_numerical", "IKResult", "to_mjcf",
]
