"""Fault injection for tests and demos: the faults that act on the simulated controller itself.

Link-level faults (link drop, delayed packages, stalled stream, text messages, inputs claimed by
a fieldbus) belong to whoever carries the link: :class:`sim_backend.server.SimServer` for the
network simulator, :class:`sim_backend.inprocess.InProcessBackend` for the in-process one. Both
route the controller faults below through :func:`inject_arm_fault`.
"""

from __future__ import annotations

from typing import Any

from sim_backend.arm import SimArm
from sim_backend.program import ForeignProgram

#: controller faults: name -> what it does
ARM_FAULTS: dict[str, str] = {
    "protective_stop": "the safety system stops the arm and pauses the program (reason=...)",
    "emergency_stop": "the emergency stop button is pressed: category 1 stop, program stopped, power off",
    "release_emergency_stop": "the emergency stop button is released (the robot stays powered off)",
    "program_stop": "the running program stops (as from the pendant); the arm decelerates with its stop",
    "foreign_program": "another program (name=...) replaces the running one and plays",
    "local_control": "the pendant switches to Local control (scripts and state-changing commands refused)",
    "remote_control": "the pendant switches back to Remote control",
}
#: link faults: name -> what it does (handled by the link's owner)
LINK_FAULTS: dict[str, str] = {
    "link_drop": "every RTDE connection is closed (in process: reads raise BackendError for duration_s)",
    "delay_packets": "state packages reach the client delay_s late (for duration_s, default until cleared)",
    "stall_stream": "no state packages for duration_s (skipped, never sent later)",
    "text_message": "a TEXT_MESSAGE (message=..., level=...) to every RTDE client, even mid-handshake",
    "claim_inputs": "a fieldbus adapter claims the input fields names=[...] (setup replies IN_USE)",
    "release_inputs": "the fieldbus adapter releases every input it claimed",
}
FAULTS: dict[str, str] = {**ARM_FAULTS, **LINK_FAULTS}


class FaultError(ValueError):
    """An unknown fault name or a bad fault parameter."""


def inject_arm_fault(arm: SimArm, fault: str, /, **params: Any) -> None:
    """Apply one controller fault to ``arm`` (see :data:`ARM_FAULTS`)."""
    name = fault
    if name == "protective_stop":
        arm.protective_stop(str(params.get("reason", "protective stop injected by a test")))
    elif name == "emergency_stop":
        arm.emergency_stop(str(params.get("reason", "emergency stop button pressed")))
    elif name == "release_emergency_stop":
        arm.release_emergency_stop()
    elif name == "program_stop":
        arm.stop_program(str(params.get("reason", "program stopped (fault injection)")))
    elif name == "foreign_program":
        arm.start_program(ForeignProgram(str(params.get("name", "other_program.urp"))))
    elif name == "local_control":
        arm.remote_control = False
        arm.log("mode", "local control")
    elif name == "remote_control":
        arm.remote_control = True
        arm.log("mode", "remote control")
    else:
        known = ", ".join(sorted(FAULTS))
        raise FaultError(f"unknown fault {name!r}; known faults: {known}")
