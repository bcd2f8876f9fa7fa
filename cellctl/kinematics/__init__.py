"""The UR10e kinematic model: DH table, Pinocchio FK and Jacobians, collision capsules."""

from cellctl.kinematics.model import (
    CapsuleState,
    Kinematics,
    Limits,
    RobotModel,
    build_ur10e,
    default_limits,
)

__all__ = ["CapsuleState", "Kinematics", "Limits", "RobotModel", "build_ur10e", "default_limits"]
