"""The assembly task: scenario, fused-command effects, re-planning, the robot's side of the dialogue.

- :mod:`~cellctl.task.scenario`: parts in bins, hand-over areas, the assembly order, the inventory;
- :mod:`~cellctl.task.poses`: joint poses of bins and areas (damped-least-squares IK);
- :mod:`~cellctl.task.layer`: :class:`TaskLayer`, what every fused command does;
- :mod:`~cellctl.task.conversation`: the task's prompts as voice-API robot events.

Re-planning around a person is :mod:`cellctl.planning.replan`.
"""

from cellctl.task.layer import Hold, Phase, RobotView, TaskEvent, TaskLayer
from cellctl.task.poses import IkError, TaskPoses, compute_poses, solve_ik
from cellctl.task.scenario import BinInventory, PartSensor, Scenario, Step

__all__ = [
    "BinInventory",
    "Hold",
    "IkError",
    "PartSensor",
    "Phase",
    "RobotView",
    "Scenario",
    "Step",
    "TaskEvent",
    "TaskLayer",
    "TaskPoses",
    "compute_poses",
    "solve_ik",
]
