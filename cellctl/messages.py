"""Small frozen values that cross process boundaries (loop ⇄ web, predictor, fusion, task).

All are plain dataclasses of builtins and tuples so that they pickle cheaply through the
non-blocking channels. Times are ``time.monotonic()`` seconds unless named otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum


class GestureId(IntEnum):
    """Gesture classes that feed the fusion (reference/fusion.md §3.2)."""

    NO_GESTURE = 0
    PAUSE = 1
    POINT_AT = 2
    STOP = 3


class VoiceId(IntEnum):
    """Voice commands (reference/fusion.md §3.3)."""

    NULL = 0
    EXPERIMENT_START = 1
    MOVED_OBJECT = 2
    PUT_OBJECT_IN_AREA = 3
    PUT_OBJECT_IN_GIVEN_AREA = 4
    PUT_OBJECT_IN_AREA_GESTURE = 5
    USER_MOVED = 6
    USER_CANT_MOVE = 7
    REPLAN_TRAJECTORY = 8
    WAIT_FOR_COMMAND = 9
    CAN_GO = 10
    WAIT_TIME = 11


class FusedId(IntEnum):
    """The 15 fused commands (reference/fusion.md §3.1)."""

    EMPTY_COMMAND = 0
    PLACE_OBJECT_GIVEN_AREA = 1
    PLACE_OBJECT_GIVEN_AREA_POINT_AT = 2
    PLACE_OBJECT_POINT_AT = 3
    POINT_AT = 4
    STOP = 5
    PAUSE = 6
    START_EXPERIMENT = 7
    OBJECT_MOVED = 8
    USER_MOVED = 9
    USER_CANT_MOVE = 10
    REPLAN_TRAJECTORY = 11
    WAIT_FOR_COMMAND = 12
    CAN_GO = 13
    WAIT_TIME = 14


@dataclass(frozen=True)
class GestureEvent:
    """A recognised gesture; ``area`` is the point-at target area if any."""

    gesture: GestureId
    confidence: float
    stamp_s: float
    area: str | None = None
    pointing_uncertainty_rad: float | None = None


@dataclass(frozen=True)
class VoiceInput:
    """An utterance or a dialogue answer, already mapped to a voice command."""

    command: VoiceId
    stamp_s: float
    area: str | None = None  # spoken area, or the duration text for WAIT_TIME
    text: str = ""
    source: str = "voice"  # "alexa", "rest", "prompt-answer", ...
    prompt_id: str | None = None


@dataclass(frozen=True)
class FusedCommand:
    """The fusion's output: one command with its target area, inputs and confidence."""

    command: FusedId
    confidence: float
    stamp_s: float
    area: str | None = None
    wait_time_s: float | None = None
    gestures: tuple[GestureEvent, ...] = ()
    voices: tuple[VoiceInput, ...] = ()


@dataclass(frozen=True)
class LoopCommand:
    """A message for the control loop's mailbox.

    ``kind``: "stop" | "pause" | "resume" | "goto" | "path" | "recheck" | "answer".
    Stop and pause make the robot more cautious and take effect at once; resume and
    "recheck" only ask the loop to re-check separation before it speeds up.
    """

    kind: str
    stamp_s: float
    source: str = ""
    pose_name: str | None = None
    waypoints_rad: tuple[tuple[float, ...], ...] = ()
    trajectory_id: int | None = None
    detail: str = ""


@dataclass(frozen=True)
class PredictorWarning:
    """A forecast slowdown, sent once per trajectory (reference/safety.md §7.2)."""

    trajectory_id: int
    t_rem_s: float  # nominal remaining duration
    t_virt_s: float  # predicted remaining duration (at trigger)
    seconds_lost: float
    slowdown_in_s: float  # predicted time from now until α first drops below the display threshold
    s_slowdown: float
    min_alpha: float
    robot_part: str
    human_part: str
    near_area: str | None
    min_separation_m: float
    human_model: str
    suggested_action: str
    text: str
    stamp_s: float = 0.0
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class LoopEvent:
    """Something the control loop reports (state change, rejected command, fault, warning, ...).

    ``kind``: "ready" | "state" | "command" | "rejected" | "fault" | "warning" | "realtime" |
    "exception" | "exit". ``state`` is the loop state after the event; ``data`` is JSON-able.
    """

    kind: str
    stamp_s: float
    state: str
    text: str
    data: dict = field(default_factory=dict)


@dataclass(frozen=True)
class LoopSnapshot:
    """What the predictor needs to roll a virtual robot forward from the real one.

    The path is given by its waypoints (rebuild it with ``JointPath.from_waypoints`` and the
    robot's limits) and ``trajectory_id``; ``s`` is the path parameter now. ``human`` is the
    latest :class:`cellctl.safety.HumanState` (or None). Times on the loop's clock.
    """

    stamp_s: float
    t_robot_s: float
    state: str
    trajectory_id: int | None
    waypoints_rad: tuple[tuple[float, ...], ...]
    s: float
    s_end: float
    q_rad: tuple[float, ...]
    qd_rad_s: tuple[float, ...]
    alpha: float
    human: object = None
