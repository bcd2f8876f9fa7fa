"""Joint poses for the bins and hand-over areas: a small inverse kinematics by damped least squares.

Each bin and area gets two poses: ``above`` (tool tip ``approach_height_m`` over the point) and
``at`` (tool tip ``place_height_m`` over it), with the tool pointing straight down (when
``task.tool_down``). The solver starts from the home pose turned about the base axis towards the
point — so every pose is on the home pose's arm branch (elbow up, wrist the same way) and
motions between them are short and regular — and iterates

    Δq = Jᵀ (J Jᵀ + λ² I)⁻¹ e,   e = [p* − p ; z × z*]

with the TCP Jacobian of the one kinematic model (``kin.frame_jacobian(q, "tcp")``), a bounded
step, until the position error is below 0.1 mm and the tool axis within 1 mrad. Rotation about
the tool axis is left free (minimum-norm steps keep the wrist near its seed). Poses given in
``task.poses_rad`` (keys ``<name>.above`` / ``<name>.at``) are used as they are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellctl.config import ConfigError
from cellctl.kinematics import RobotModel

DOWN = np.array([0.0, 0.0, -1.0])


class IkError(ValueError):
    """No joint configuration reaches the point (out of reach, or outside the joint limits)."""


@dataclass(frozen=True)
class IkResult:
    q_rad: np.ndarray
    position_error_m: float
    axis_error_rad: float
    iterations: int


def solve_ik(model: RobotModel, p_target_m, q_seed_rad, z_axis=DOWN, *, damping: float = 0.05,
             max_iterations: int = 300, tol_m: float = 1e-4, tol_rad: float = 1e-3, kin=None) -> IkResult:  # fmt: skip
    """TCP at ``p_target_m`` (base frame) with its z axis along ``z_axis`` (None: position only)."""
    kin = kin or model.workspace()
    target = np.asarray(p_target_m, dtype=float)
    axis = None if z_axis is None else np.asarray(z_axis, dtype=float) / np.linalg.norm(z_axis)
    q = np.asarray(q_seed_rad, dtype=float).copy()
    lam2 = damping * damping
    err_p = err_a = math.inf
    for it in range(1, max_iterations + 1):
        pose = kin.tcp_pose(q)
        e_p = target - pose[:3, 3]
        e_w = np.zeros(3) if axis is None else _axis_error(pose[:3, 2], axis)
        err_p, err_a = float(np.linalg.norm(e_p)), float(np.linalg.norm(e_w))
        if err_p < tol_m and err_a < tol_rad:
            return IkResult(q, err_p, err_a, it)
        jac = kin.frame_jacobian(q, "tcp")
        rows = slice(0, 6) if axis is not None else slice(0, 3)
        j, e = jac[rows], np.concatenate((e_p, e_w))[rows]
        dq = j.T @ np.linalg.solve(j @ j.T + lam2 * np.eye(j.shape[0]), e)
        peak = float(np.abs(dq).max())
        if peak > 0.3:
            dq *= 0.3 / peak
        q = q + dq
    raise IkError(f"no IK solution for TCP at {np.round(target, 3).tolist()}: {err_p * 1e3:.1f} mm and "
                  f"{err_a * 1e3:.1f} mrad left after {max_iterations} iterations (out of reach?)")


def _axis_error(z: np.ndarray, z_target: np.ndarray) -> np.ndarray:
    """Rotation vector turning ``z`` onto ``z_target`` (angle-axis, exact for large angles)."""
    cross = np.cross(z, z_target)
    s, c = float(np.linalg.norm(cross)), float(np.dot(z, z_target))
    if s < 1e-12:
        return np.zeros(3) if c > 0 else np.array([1.0, 0.0, 0.0]) * math.pi
    return cross * (math.atan2(s, c) / s)


@dataclass(frozen=True)
class TaskPoses:
    """``above`` and ``at`` joint poses per bin and area name, and the home pose."""

    home_rad: np.ndarray
    above_rad: dict[str, np.ndarray]
    at_rad: dict[str, np.ndarray]

    def above(self, name: str) -> np.ndarray:
        return self.above_rad[name]

    def at(self, name: str) -> np.ndarray:
        return self.at_rad[name]


def compute_poses(model: RobotModel, config) -> TaskPoses:
    """Poses for every bin and area of ``config.task`` (ConfigError naming the key if one is unreachable)."""
    task = config.task
    home_name = task.home_pose
    if home_name not in config.loop.poses_rad:
        raise ConfigError("task.home_pose", f"{home_name!r} is not in loop.poses_rad "
                          f"(known: {', '.join(sorted(config.loop.poses_rad))})")  # fmt: skip
    home = np.asarray(config.loop.poses_rad[home_name], dtype=float)
    kin = model.workspace()
    tool_length = _tool_length_m(model)
    points = {**{k: v for k, v in task.areas.items()}, **{k: v for k, v in task.bins.items()}}
    centre = np.mean([np.asarray(v, dtype=float) for v in task.areas.values()] or [[1.0, 0.0, 0.0]], axis=0)
    reference_rad = math.atan2(centre[1], centre[0])  # azimuths are unwrapped around the table's middle
    above, at = {}, {}
    for name, xyz in points.items():
        for kind, height, store in (("above", task.approach_height_m, above), ("at", task.place_height_m, at)):
            key = f"{name}.{kind}"
            given = task.poses_rad.get(key)
            if given is not None:
                q = np.asarray(given, dtype=float)
                if q.shape != (6,) or not np.isfinite(q).all():
                    raise ConfigError(f"task.poses_rad.{key}", f"expected 6 finite joint angles, got {given!r}")
                store[name] = q
                continue
            tcp = np.asarray(xyz, dtype=float) + np.array([0.0, 0.0, height + tool_length])
            try:
                store[name] = _solve_in_limits(model, kin, tcp, home, DOWN if task.tool_down else None,
                                               reference_rad)
            except IkError as exc:
                raise ConfigError(f"task.poses_rad.{key}", f"{exc}; give the pose in task.poses_rad") from None
    unknown = sorted(k for k in task.poses_rad if k.rpartition(".")[0] not in points
                     or k.rpartition(".")[2] not in ("above", "at"))  # fmt: skip
    if unknown:
        raise ConfigError(f"task.poses_rad.{unknown[0]}", "expected '<bin or area>.above' or '<bin or area>.at'")
    return TaskPoses(home, above, at)


def _tool_length_m(model: RobotModel) -> float:
    """Distance from the TCP to the tip of the tool capsule (0 without a tool capsule)."""
    tool = [c for c in model.capsules if c.name == "tool"]
    if not tool:
        return 0.0
    offset = model.tool_offset.translation
    return max(0.0, float(np.linalg.norm(tool[0].b_local_m - tool[0].a_local_m)) - float(np.linalg.norm(offset)))


def _solve_in_limits(model: RobotModel, kin, tcp: np.ndarray, home: np.ndarray, axis,
                     reference_rad: float) -> np.ndarray:  # fmt: skip
    """IK from the home pose turned towards ``tcp``; the result within the joint limits, near the seed.

    The point's azimuth is taken within ±π of ``reference_rad`` (the middle of the table), so
    neighbouring points of the work area get neighbouring base angles (no turn the long way round).
    """
    home_tcp = kin.tcp_pose(home)[:3, 3]
    azimuth = reference_rad + _wrap(math.atan2(tcp[1], tcp[0]) - reference_rad)
    seed = home.copy()
    seed[0] = home[0] + azimuth - math.atan2(home_tcp[1], home_tcp[0])
    result = solve_ik(model, tcp, seed, axis, kin=kin)
    q = result.q_rad.copy()
    lim = model.limits
    for j in range(6):  # the 2π-equivalent angle nearest the seed, inside the limits
        options = [q[j] + k * 2.0 * math.pi for k in (-2, -1, 0, 1, 2)]
        options = [x for x in options if lim.q_min_rad[j] <= x <= lim.q_max_rad[j]]
        if not options:
            raise IkError(f"joint {j + 1} of the IK solution for {np.round(tcp, 3).tolist()} is outside its limits")
        q[j] = min(options, key=lambda x: abs(x - seed[j]))
    return q


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi
