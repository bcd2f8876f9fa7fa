"""What the web process (voice API, REST) needs from the rest of the cell.

``cellctl run`` gives the web app a link backed by the loop's non-blocking channels; tests and
the experiment use :class:`LocalCellLink`, which keeps everything in memory. Nothing here
blocks: sends drop the oldest message when a channel is full.
"""

from __future__ import annotations

import collections
from typing import Any, Protocol

from cellctl.messages import FusedCommand, GestureEvent, LoopCommand, PredictorWarning, VoiceInput


class CellLink(Protocol):
    def status(self) -> dict[str, Any]:
        """Robot, safety and loop figures as a JSON-able dict (the body of /v1/status)."""
        ...

    def send_loop_command(self, command: LoopCommand) -> None:
        """Into the loop's mailbox (stop and pause act at once)."""
        ...

    def send_voice_input(self, voice: VoiceInput) -> None:
        """Into the fusion's time manager."""
        ...

    def send_gesture_event(self, gesture: GestureEvent) -> None:
        """Into the fusion's time manager."""
        ...

    def poll_robot_events(self) -> list[PredictorWarning | dict[str, Any]]:
        """Warnings and prompt requests from the predictor and the task layer, since last poll."""
        ...

    def latest_fused(self, limit: int = 20) -> list[FusedCommand]:
        """The most recent fused commands, newest last."""
        ...


class LocalCellLink:
    """An in-memory link: everything sent is kept in bounded deques for inspection."""

    def __init__(self, maxlen: int = 1024) -> None:
        self.loop_commands: collections.deque[LoopCommand] = collections.deque(maxlen=maxlen)
        self.voice_inputs: collections.deque[VoiceInput] = collections.deque(maxlen=maxlen)
        self.gesture_events: collections.deque[GestureEvent] = collections.deque(maxlen=maxlen)
        self.robot_events: collections.deque[Any] = collections.deque(maxlen=maxlen)
        self.fused: collections.deque[FusedCommand] = collections.deque(maxlen=maxlen)
        self.status_body: dict[str, Any] = {"robot": {}, "safety": {}, "loop": {}}

    def status(self) -> dict[str, Any]:
        return dict(self.status_body)

    def send_loop_command(self, command: LoopCommand) -> None:
        self.loop_commands.append(command)

    def send_voice_input(self, voice: VoiceInput) -> None:
        self.voice_inputs.append(voice)

    def send_gesture_event(self, gesture: GestureEvent) -> None:
        self.gesture_events.append(gesture)

    def push_robot_event(self, event: Any) -> None:
        self.robot_events.append(event)

    def poll_robot_events(self) -> list[Any]:
        events = list(self.robot_events)
        self.robot_events.clear()
        return events

    def latest_fused(self, limit: int = 20) -> list[FusedCommand]:
        return list(self.fused)[-limit:]
