"""The control loop's pure parts: the state machine and path tracking (no I/O, no clock)."""

from cellctl.control.state_machine import IllegalTransition, LoopState, StateMachine
from cellctl.control.tracking import PathTracker, TrackingCommand

__all__ = ["IllegalTransition", "LoopState", "PathTracker", "StateMachine", "TrackingCommand"]
