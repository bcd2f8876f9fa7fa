"""The Backend contract: the boundary between the control loop and a robot.

Implementations: ``ur`` (RTDE driver: a real UR10e or ``cellctl sim`` over loopback),
``sim`` (the in-process kinematic simulator, virtual time) and ``double`` (a test double).
``read()`` blocks until the robot's next cycle on a real robot; the in-process simulator
advances virtual time by one cycle and returns at once.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np


class BackendError(RuntimeError):
    """The robot link failed; the message says what happened and what to do."""


@dataclass(frozen=True)
class RobotState:
    """One robot cycle's state. Joint order base → wrist 3, SI units."""

    t_robot_s: float  # controller timestamp
    q_rad: np.ndarray  # measured joint positions (6,)
    qd_rad_s: np.ndarray  # measured joint velocities (6,)
    tcp_pose: np.ndarray | None = None  # (x, y, z, rx, ry, rz) in the base frame, if known
    robot_mode: int = 7  # RTDE robot_mode (7 = RUNNING)
    safety_status: int = 1  # RTDE safety_status (1 = NORMAL)
    program_running: bool = True  # the control program answers its heartbeat
    protective_stop: bool = False
    emergency_stop: bool = False
    speed_scaling: float = 1.0
    skipped_packages: int = 0  # state packages drained and dropped since the last read

    @property
    def can_move(self) -> bool:
        """True when the robot will execute speedj commands."""
        return (
            self.program_running
            and not self.protective_stop
            and not self.emergency_stop
            and self.robot_mode == 7
        )


class Backend(Protocol):
    """What the loop needs from a robot."""

    name: str
    period_s: float  # the robot's cycle

    def read(self) -> RobotState:
        """The newest state; blocks on the robot's cycle. Raises BackendError on a lost link."""
        ...

    def send_speedj(self, qd_rad_s: np.ndarray, accel_rad_s2: float) -> None:
        """Command joint velocities for the next cycle. Raises BackendError on a lost link."""
        ...

    def stop(self) -> None:
        """Bring the arm to rest as fast as the limits allow. Never raises."""
        ...

    def close(self) -> None:
        """Stop and release the connection. Never raises."""
        ...


# name -> "module:factory"; a factory takes (config: CellConfig, **options) and returns a Backend.
BACKENDS: dict[str, str] = {
    "ur": "cellctl.driver.backend:URBackend.from_config",
    "sim": "sim_backend.inprocess:InProcessBackend.from_config",
    "double": "cellctl.testing.double:DoubleBackend.from_config",
}


def create_backend(name: str, config, **options) -> Backend:
    """Instantiate a backend by name; an unknown name lists the known ones."""
    if name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; known backends: {', '.join(sorted(BACKENDS))}")
    module_name, _, attr = BACKENDS[name].partition(":")
    target = importlib.import_module(module_name)
    for part in attr.split("."):
        target = getattr(target, part)
    return target(config, **options)
