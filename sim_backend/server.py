"""The whole simulated controller on the wire: RTDE, Dashboard and script ports on one thread.

>>> with SimServer(rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0)) as sim:   # doctest: +SKIP
...     sim.ports.rtde, sim.ports.dashboard, sim.ports.secondary
...     sim.inject("protective_stop")
...     sim.call(lambda arm: arm.q)

Everything that touches the arm runs on the controller thread (:class:`Reactor`); use
:meth:`SimServer.call` to read or change it from another thread.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import numpy as np

from cellctl.driver.codec import MessageLevel
from cellctl.kinematics import Limits, RobotModel, build_ur10e
from cellctl.kinematics.capsules import ToolCapsule
from sim_backend.arm import ArmOptions, SimArm
from sim_backend.dashboard_server import DashboardService
from sim_backend.faults import ARM_FAULTS, FaultError, inject_arm_fault
from sim_backend.reactor import Reactor
from sim_backend.rtde_server import RtdeOptions, RtdeService
from sim_backend.script_server import ScriptEvent, ScriptService

log = logging.getLogger("sim_backend")
T = TypeVar("T")

DEFAULT_SCRIPT_PORTS = (30001, 30002, 30003)
SCRIPT_ROLES = ("primary", "secondary", "realtime")


@dataclass(frozen=True)
class SimPorts:
    """Where a running simulator listens."""

    host: str
    rtde: int
    dashboard: int
    primary: int
    secondary: int
    realtime: int

    def describe(self) -> str:
        return (
            f"RTDE {self.host}:{self.rtde}, Dashboard {self.host}:{self.dashboard}, "
            f"script primary {self.primary} / secondary {self.secondary} / real-time {self.realtime}"
        )


class SimServer:
    """A simulated UR10e controller serving RTDE, Dashboard and script ports (0 = ephemeral)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        rtde_port: int = 30004,
        dashboard_port: int = 29999,
        script_ports: Sequence[int] = DEFAULT_SCRIPT_PORTS,
        *,
        model: RobotModel | None = None,
        limits: Limits | None = None,
        q0_rad: np.ndarray | None = None,
        arm_options: ArmOptions | None = None,
        rtde_options: RtdeOptions | None = None,
        controller_version: tuple[int, int, int, int] | None = None,
        max_catch_up_cycles: int = 5,
    ) -> None:
        if len(script_ports) != 3:
            raise ValueError(f"script_ports needs (primary, secondary, real-time), got {script_ports!r}")
        self.host = host
        self._requested = (int(rtde_port), int(dashboard_port), *(int(p) for p in script_ports))
        rtde_options = rtde_options or RtdeOptions()
        if controller_version is not None:
            rtde_options = replace(rtde_options, controller_version=tuple(controller_version))
        self.controller_version = rtde_options.controller_version
        self.arm = SimArm(model or build_ur10e(), limits, arm_options, q0_rad=q0_rad)
        self.reactor = Reactor(self.arm, max_catch_up_cycles=max_catch_up_cycles)
        # order matters: RTDE inputs are applied before a newly received program starts
        self.rtde = RtdeService(self.reactor, rtde_options)
        self.dashboard = DashboardService(self.reactor, self.controller_version)
        self.scripts = ScriptService(self.reactor, self.rtde, self.controller_version)
        self._ports: SimPorts | None = None

    @classmethod
    def from_config(cls, config: Any, **kwargs: Any) -> SimServer:
        """A simulator for a ``CellConfig``: its tool offset and payload, its ports unless given."""
        robot = config.robot
        kwargs.setdefault("rtde_port", robot.rtde_port)
        kwargs.setdefault("dashboard_port", robot.dashboard_port)
        kwargs.setdefault(
            "model",
            build_ur10e(
                tool_offset_xyz_m=tuple(robot.tool_offset_xyz_m),
                tool_offset_rpy_rad=tuple(robot.tool_offset_rpy_rad),
                tool_capsule=ToolCapsule(config.capsules.tool_length_m, config.capsules.tool_radius_m),
            ),
        )
        options = kwargs.pop("arm_options", None) or ArmOptions(period_s=config.ssm.t_ctrl_s)
        kwargs["arm_options"] = replace(options, payload_kg=robot.payload_kg)
        return cls(**kwargs)

    # ------------------------------------------------------------------ life cycle
    def start(self) -> SimPorts:
        """Bind every port and start the controller thread; returns where it listens."""
        if self._ports is not None:
            return self._ports
        rtde_port, dash_port, *script_ports = self._requested
        try:
            bound_rtde = self.reactor.listen(self.host, rtde_port, self.rtde.accept)
            bound_dash = self.reactor.listen(self.host, dash_port, self.dashboard.accept)
            bound_scripts = [
                self.reactor.listen(self.host, port, self.scripts.acceptor(role))
                for port, role in zip(script_ports, SCRIPT_ROLES, strict=True)
            ]
        except OSError:
            self.reactor.stop()
            raise
        self._ports = SimPorts(self.host, bound_rtde, bound_dash, *bound_scripts)
        self.reactor.start()
        log.info("simulated UR10e listening: %s", self._ports.describe())
        return self._ports

    def stop(self) -> None:
        """Stop the controller thread and close every socket."""
        self.reactor.stop()

    def __enter__(self) -> SimServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def ports(self) -> SimPorts:
        if self._ports is None:
            raise RuntimeError("the simulator is not started")
        return self._ports

    # ------------------------------------------------------------------ access from other threads
    def call(self, fn: Callable[[SimArm], T], timeout_s: float = 5.0) -> T:
        """Run ``fn(arm)`` on the controller thread between two cycles and return its result."""
        return self.reactor.call(lambda: fn(self.arm)).result(timeout_s)

    def inject(self, fault: str, /, **params: Any) -> None:
        """Inject a fault (:data:`sim_backend.faults.FAULTS`), from any thread.

        Link faults: ``link_drop`` (``refuse_s``: also refuse new RTDE and script connections),
        ``delay_packets`` (``delay_s``; 0 clears), ``stall_stream`` (``duration_s``),
        ``text_message`` (``message``, ``level``), ``claim_inputs`` (``names``), ``release_inputs``.
        """

        def apply(arm: SimArm) -> None:
            now = time.perf_counter()
            if fault in ARM_FAULTS:
                inject_arm_fault(arm, fault, **params)
            elif fault == "link_drop":
                refuse_s = float(params.get("refuse_s", 0.0))
                self.rtde.drop_all(refuse_s)
                self.scripts.refuse_until_s = now + refuse_s
            elif fault == "delay_packets":
                self.rtde.delay_s = max(0.0, float(params.get("delay_s", 0.0)))
            elif fault == "stall_stream":
                self.rtde.stall_until_s = now + float(params.get("duration_s", 1.0))
            elif fault == "text_message":
                level = MessageLevel(int(params.get("level", MessageLevel.WARNING)))
                self.rtde.broadcast_text(str(params.get("message", "injected message")), level)
            elif fault == "claim_inputs":
                self.rtde.fieldbus_inputs.update(params.get("names", ()))
            elif fault == "release_inputs":
                self.rtde.fieldbus_inputs.clear()
            else:
                raise FaultError(f"unknown fault {fault!r}")

        self.call(apply)

    def snapshot(self) -> dict[str, Any]:
        """The controller's state now (for tests and the CLI)."""

        def read(arm: SimArm) -> dict[str, Any]:
            return {
                "t_s": arm.time_s,
                "q_rad": arm.q,
                "qd_rad_s": arm.qd,
                "robot_mode": arm.robot_mode,
                "safety_mode": arm.safety_mode,
                "runtime_state": arm.runtime_state,
                "program": arm.program_name if arm.program is not None else None,
                "out_int": list(arm.out_int),
                "out_double": list(arm.out_double),
                "events": list(arm.events),
            }

        return self.call(read)

    @property
    def script_events(self) -> list[ScriptEvent]:
        return self.call(lambda _arm: list(self.scripts.events))

    def rtde_stats(self) -> list[dict[str, Any]]:
        return self.call(lambda _arm: self.rtde.stats())

    def reactor_stats(self) -> dict[str, Any]:
        r = self.reactor
        return self.call(
            lambda _arm: {
                "cycles": r.cycles,
                "late_cycles": r.late_cycles,
                "dropped_cycles": r.dropped_cycles,
                "max_lateness_s": r.max_lateness_s,
            }
        )
