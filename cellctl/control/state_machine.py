"""The loop's explicit state machine: idle, moving, paused, stopping, fault.

Allowed transitions (anything else raises :class:`IllegalTransition`):

- idle → moving (a path or goto), idle → fault;
- moving → paused (pause), moving → stopping (stop), moving → idle (path done), moving → fault;
- paused → moving (resume), paused → stopping (stop), paused → fault;
- stopping → idle (at rest), stopping → fault;
- fault → moving / idle (only on an explicit resume once the robot reports it can move again,
  moving only if a path remains, and then gated by a fresh separation check; a fault is never
  left by itself).

Moving → moving (a new path replacing the current one) is a self-loop and allowed; other
self-loops are no-ops.
"""

from __future__ import annotations

from enum import IntEnum


class LoopState(IntEnum):
    IDLE = 0
    MOVING = 1
    PAUSED = 2
    STOPPING = 3
    FAULT = 4


ALLOWED: dict[LoopState, frozenset[LoopState]] = {
    LoopState.IDLE: frozenset({LoopState.MOVING, LoopState.FAULT}),
    LoopState.MOVING: frozenset({LoopState.PAUSED, LoopState.STOPPING, LoopState.IDLE, LoopState.FAULT}),
    LoopState.PAUSED: frozenset({LoopState.MOVING, LoopState.STOPPING, LoopState.FAULT}),
    LoopState.STOPPING: frozenset({LoopState.IDLE, LoopState.FAULT}),
    LoopState.FAULT: frozenset({LoopState.IDLE, LoopState.MOVING}),
}


class IllegalTransition(RuntimeError):
    """A transition that the table does not allow."""


class StateMachine:
    """Current state, the reason it was entered and a transition counter."""

    def __init__(self, initial: LoopState = LoopState.IDLE) -> None:
        self.state = initial
        self.reason = "start"
        self.transitions = 0

    def can(self, target: LoopState) -> bool:
        return target == self.state or target in ALLOWED[self.state]

    def to(self, target: LoopState, reason: str) -> bool:
        """Enter ``target``; returns True when the state changed. Raises on a forbidden change."""
        if target == self.state:
            return False
        if target not in ALLOWED[self.state]:
            raise IllegalTransition(f"{self.state.name.lower()} → {target.name.lower()} is not allowed ({reason})")
        self.state = target
        self.reason = reason
        self.transitions += 1
        return True
