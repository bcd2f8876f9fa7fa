"""Joint paths with a nominal time law (path-velocity decomposition)."""

from cellctl.planning.path import JointPath, PathPoint

__all__ = ["JointPath", "PathPoint"]
