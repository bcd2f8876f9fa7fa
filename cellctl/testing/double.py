"""The ``double`` backend: a deterministic kinematic arm behind the Backend contract.

It exists for tests and for running the loop without the simulator: no sockets, virtual time
(one robot cycle per ``read()``, returning at once) unless ``paced=True``, and scripted faults
(protective stop, lost link) at given robot times. Its motion model is the speedj rule of
rtde.md §12.2: the joint velocity moves towards the target, the leading joint changing by at
most ``a·dt`` per cycle and the others scaled so that all arrive together; positions integrate
the new velocity (explicit Euler).
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass

import numpy as np

from cellctl.backend import BackendError, RobotState

N_JOINTS = 6


@dataclass(frozen=True)
class SentCommand:
    t_robot_s: float
    qd_rad_s: np.ndarray
    accel_rad_s2: float


def ramp_towards(qd: np.ndarray, target: np.ndarray, max_step: float) -> np.ndarray:
    """Move ``qd`` towards ``target``; the largest joint change is at most ``max_step``."""
    delta = target - qd
    lead = float(np.max(np.abs(delta)))
    if lead <= max_step:
        return target.copy()
    return qd + delta * (max_step / lead)


class DoubleBackend:
    """A test-double robot. Create with :meth:`from_config` (the backend registry's factory)."""

    name = "double"

    def __init__(
        self,
        q0_rad=None,
        period_s: float = 0.002,
        stop_decel_rad_s2: float = 4.0,
        paced: bool = False,
        protective_stop_at_s: float | None = None,
        lose_link_at_s: float | None = None,
        tcp_pose: bool = False,
        history: int = 100_000,
    ) -> None:
        q0 = np.zeros(N_JOINTS) if q0_rad is None else np.array(q0_rad, dtype=float)
        if q0.shape != (N_JOINTS,) or not np.isfinite(q0).all():
            raise ValueError(f"q0_rad must be {N_JOINTS} finite joint positions, got {q0_rad!r}")
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.period_s = float(period_s)
        self.virtual_time = not paced
        self.realtime = paced
        self.q = q0
        self.qd = np.zeros(N_JOINTS)
        self.t_robot_s = 0.0
        self._target = np.zeros(N_JOINTS)
        self._accel = float(stop_decel_rad_s2)
        self._stop_decel = float(stop_decel_rad_s2)
        self._paced = paced
        self._next_wall = None
        self.protective_stop_at_s = protective_stop_at_s
        self.lose_link_at_s = lose_link_at_s
        self.protective_stop = False
        self.closed = False
        self.stop_calls = 0
        self.reads = 0
        self.sent: collections.deque[SentCommand] = collections.deque(maxlen=history)
        self._kin = None
        if tcp_pose:
            from cellctl.kinematics import build_ur10e

            self._kin = build_ur10e().workspace()

    @classmethod
    def from_config(cls, config, **options) -> DoubleBackend:
        """``options``: q0_rad, period_s, paced, protective_stop_at_s, lose_link_at_s, tcp_pose."""
        options.setdefault("period_s", config.ssm.t_ctrl_s)
        options.setdefault("stop_decel_rad_s2", config.robot.stop_decel_rad_s2)
        return cls(**options)

    # -- the Backend contract ----------------------------------------------------------------
    def read(self) -> RobotState:
        if self.closed:
            raise BackendError("double backend is closed")
        if self.lose_link_at_s is not None and self.t_robot_s >= self.lose_link_at_s:
            raise BackendError(f"double backend: link lost at t_robot = {self.t_robot_s:.3f} s (scripted)")
        self._pace()
        self._step()
        self.reads += 1
        return RobotState(
            t_robot_s=self.t_robot_s,
            q_rad=self.q.copy(),
            qd_rad_s=self.qd.copy(),
            tcp_pose=self._tcp_vector(),
            protective_stop=self.protective_stop,
        )

    def send_speedj(self, qd_rad_s, accel_rad_s2: float) -> None:
        if self.closed:
            raise BackendError("double backend is closed")
        qd = np.asarray(qd_rad_s, dtype=float)
        if qd.shape != (N_JOINTS,) or not np.isfinite(qd).all():
            raise ValueError(f"speedj needs {N_JOINTS} finite joint velocities, got {qd_rad_s!r}")
        accel = float(accel_rad_s2)
        if not (np.isfinite(accel) and accel > 0):
            raise ValueError(f"speedj acceleration must be positive and finite, got {accel_rad_s2!r}")
        self.sent.append(SentCommand(self.t_robot_s, qd.copy(), accel))
        if self.protective_stop:
            return  # a stopped robot ignores motion commands
        self._target = qd.copy()
        self._accel = accel

    def stop(self) -> None:
        self.stop_calls += 1
        self._target = np.zeros(N_JOINTS)
        self._accel = self._stop_decel

    def close(self) -> None:
        if not self.closed:
            self.stop()
            self.closed = True

    # -- test controls -----------------------------------------------------------------------
    def inject(self, fault: str, **params) -> None:
        """``protective_stop`` now, or ``link_drop`` (every later read raises BackendError)."""
        if fault == "protective_stop":
            self.protective_stop_at_s = self.t_robot_s
        elif fault == "link_drop":
            self.lose_link_at_s = self.t_robot_s
        else:
            raise ValueError(f"double backend: unknown fault {fault!r} (protective_stop, link_drop)")

    def unlock_protective_stop(self) -> None:
        """What the operator does on the pendant (or the dashboard's unlock)."""
        self.protective_stop = False
        self.protective_stop_at_s = None

    # -- internals ---------------------------------------------------------------------------
    def _step(self) -> None:
        if self.protective_stop_at_s is not None and self.t_robot_s >= self.protective_stop_at_s:
            if not self.protective_stop:
                self.protective_stop = True
                self._target = np.zeros(N_JOINTS)
                self._accel = self._stop_decel
        self.qd = ramp_towards(self.qd, self._target, self._accel * self.period_s)
        self.q = self.q + self.qd * self.period_s
        self.t_robot_s += self.period_s

    def _pace(self) -> None:
        if not self._paced:
            return
        now = time.monotonic()
        if self._next_wall is None:
            self._next_wall = now
        self._next_wall += self.period_s
        delay = self._next_wall - now
        if delay > 0:
            time.sleep(delay)
        elif delay < -self.period_s:
            self._next_wall = now  # fell behind: do not try to catch up with a burst

    def _tcp_vector(self) -> np.ndarray | None:
        if self._kin is None:
            return None
        pose = self._kin.tcp_pose(self.q)
        from cellctl.trace import rotation_vector

        return np.concatenate([pose[:3, 3], rotation_vector(pose[:3, :3])])
