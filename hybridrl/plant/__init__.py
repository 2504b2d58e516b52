"""The coupled plant: pure, batched torch functions of (params, state, input)."""

from .params import ArmParams, PROVENANCE, presets
from .kinematics import (bodies, collision_potential, collision_report, ee_jacobian,
                         forward_kinematics, joint_limits, max_reach, touching_angle)
from .dynamics import (coriolis, coriolis_matrix, derivative, elastic_force, energy, gravity,
                       join_state, mass_matrix, split_input, split_state)
from .integrate import step
from .urdf import export_urdf

__all__ = [
    "ArmParams", "PROVENANCE", "presets", "bodies", "collision_potential", "collision_report",
    "ee_jacobian", "forward_kinematics", "joint_limits", "max_reach", "touching_angle",
    "coriolis", "coriolis_matrix", "derivative", "elastic_force", "energy", "gravity",
    "join_state", "mass_matrix", "split_input", "split_state", "step", "export_urdf",
]
