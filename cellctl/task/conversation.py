"""The robot's side of the conversation: the task layer's prompts as voice-API robot events.

Each function returns one robot-event dict in the schema of :mod:`cellctl.voice_api.prompts`
(``{"type": "prompt" | "say" | "cancel", ...}``); the task layer hands them to
``CellLink``'s robot-event queue, and the voice API turns them into prompts that reach the operator
through every connected channel. Correlation ids tie a prompt to the situation that raised it,
so a situation asks at most once and the task withdraws the question when it has cleared:

- ``task:missing:<step>``  the part is not in its bin (yes/"you can go" → CAN_GO, no → WAIT_FOR_COMMAND);
- ``task:where:<step>``    holding a part with no target area ("Where shall I put the part?", an area);
- ``task:blocked:<trajectory>``  safety has held the motion for a while ("I'm getting too close to
  you, can you move?": yes → USER_MOVED, no → USER_CANT_MOVE).

Predictor warnings go to the voice API as they are (a :class:`~cellctl.messages.PredictorWarning`
becomes "I need to pass, can you move?", correlation ``trajectory:<id>``).
"""

from __future__ import annotations

from typing import Any


def _spoken(name: str) -> str:
    return name.replace("_", " ")


def missing_part(step: int, part: str, bin_name: str, expires_s: float) -> dict[str, Any]:
    return {
        "type": "prompt",
        "kind": "confirm",
        "text": f"The {_spoken(part)} is not in {_spoken(bin_name)}. Can you put one there, and tell me when I can go?",
        "reprompt": f"Can you put a {_spoken(part)} in {_spoken(bin_name)}?",
        "expected": ["yes", "no"],
        "answers": {"yes": "CAN_GO", "no": "WAIT_FOR_COMMAND"},
        "expires_s": float(expires_s),
        "correlation_id": f"task:missing:{step}",
    }


def where_to_put(step: int, part: str, areas: tuple[str, ...], expires_s: float) -> dict[str, Any]:
    names = ", ".join(areas[:-1]) + f" or {areas[-1]}" if len(areas) > 1 else areas[0]
    return {
        "type": "prompt",
        "kind": "elicit",
        "dialog": "WhereToPut",
        "text": f"I have the {_spoken(part)}. Where shall I put it?",
        "reprompt": f"Say {names}, or point at the place.",
        "expected": list(areas),
        "expires_s": float(expires_s),
        "correlation_id": f"task:where:{step}",
    }


def blocked(trajectory_id: int, expires_s: float) -> dict[str, Any]:
    return {
        "type": "prompt",
        "dialog": "RobotStoppedScaling",
        "expires_s": float(expires_s),
        "correlation_id": f"task:blocked:{trajectory_id}",
        "trajectory_id": int(trajectory_id),
    }


def say(text: str) -> dict[str, Any]:
    return {"type": "say", "text": text[:500]}


def cancel(correlation_id: str) -> dict[str, Any]:
    return {"type": "cancel", "correlation_id": correlation_id}
