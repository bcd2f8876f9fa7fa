"""The assembly task: scenario, fused-command effects, re-planning, the robot side of the dialogue."""
