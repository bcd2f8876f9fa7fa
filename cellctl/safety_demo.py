"""``cellctl safety-demo``: a scripted SSM scene in virtual time, printed as a table.

The UR10e follows a pick-and-place path (ruckig, straight joint-space segments) while a simulated
person (torso, head, upper arms, forearms as capsules, tracked at 30 Hz with measured velocities)
walks up to the robot, reaches into the shared space, and walks away again. Every 2 ms control
period the safety layer computes α; the virtual robot advances its path parameter by ``α·dt`` and
moves at ``q'(s)·α``. No clock, no I/O but the table: the same run prints the same numbers.

This is the performance layer of ISO/TS 15066 SSM, not a safety-rated function.
"""

from __future__ import annotations

import argparse
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from cellctl.config import CellConfig, load_config
from cellctl.kinematics import build_ur10e
from cellctl.kinematics.capsules import ToolCapsule
from cellctl.planning import JointPath
from cellctl.safety import HumanState, SafetyScaler, ScalingResult

HOME = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]
PICK_LEFT = [0.6, -1.2, 1.3, -1.7, -1.57, 0.0]
PICK_RIGHT = [-0.6, -1.2, 1.3, -1.7, -1.57, 0.0]
REACH_OUT = [0.0, -1.0, 0.9, -1.5, -1.57, 0.0]
CYCLE = [HOME, PICK_LEFT, REACH_OUT, PICK_RIGHT]
TRACKER_PERIOD_S = 1.0 / 30.0

# The person walks along the x axis towards the robot's work area (it reaches towards −x).
FAR_X_M, NEAR_X_M, WALK_SPEED_M_S = -3.0, -1.6, 0.5
T_WALK_IN_S, T_REACH_S, T_WALK_OUT_S = 2.0, 8.0, 11.0


@dataclass(frozen=True)
class Scene:
    """Where the person is at time t (torso x position and how far the right hand reaches)."""

    def torso_x(self, t: float) -> float:
        t_arrive = T_WALK_IN_S + (NEAR_X_M - FAR_X_M) / WALK_SPEED_M_S
        if t < T_WALK_IN_S:
            return FAR_X_M
        if t < t_arrive:
            return FAR_X_M + WALK_SPEED_M_S * (t - T_WALK_IN_S)
        if t < T_WALK_OUT_S:
            return NEAR_X_M
        return max(FAR_X_M, NEAR_X_M - WALK_SPEED_M_S * (t - T_WALK_OUT_S))

    def reach(self, t: float) -> float:
        """0 (arm down) .. 1 (right hand stretched towards the robot), while standing near."""
        if T_REACH_S <= t < T_WALK_OUT_S:
            return min(1.0, (t - T_REACH_S) / 1.0) if t < T_WALK_OUT_S - 1.0 else (T_WALK_OUT_S - t) / 1.0
        return 0.0

    def parts(self, t: float) -> dict[str, tuple]:
        x, reach = self.torso_x(t), self.reach(t)
        y = -0.2
        shoulder_r = np.array([x + 0.05, y - 0.2, 0.55])
        shoulder_l = np.array([x + 0.05, y + 0.2, 0.55])
        elbow_r = shoulder_r + np.array([0.3 * reach, 0.0, -0.3 * (1.0 - reach)])
        hand_r = elbow_r + np.array([0.32 * reach + 0.02, 0.0, -0.28 * (1.0 - reach)])
        elbow_l = shoulder_l + np.array([0.0, 0.0, -0.3])
        return {
            "torso": ((x, y, 0.0), (x, y, 0.5), 0.17),
            "head": ((x, y, 0.75), (x, y, 0.75), 0.12),
            "r_upper_arm": (shoulder_r, elbow_r, 0.06),
            "r_forearm": (elbow_r, hand_r, 0.05),
            "l_upper_arm": (shoulder_l, elbow_l, 0.06),
            "l_forearm": (elbow_l, elbow_l + np.array([0.0, 0.0, -0.28]), 0.05),
        }

    def measure(self, t: float) -> HumanState:
        """What a 30 Hz tracker reports at t: capsules and their velocities (finite differences)."""
        now, before = self.parts(t), self.parts(t - TRACKER_PERIOD_S)
        velocity = [
            (np.add(now[k][0], now[k][1]) - np.add(before[k][0], before[k][1])) / (2 * TRACKER_PERIOD_S) for k in now
        ]
        return HumanState.capsules(now, t, velocity_m_s=np.array(velocity))


def build_path(config: CellConfig, cycles: int) -> JointPath:
    waypoints = CYCLE * cycles + [HOME]
    lim = config.limits
    model = build_ur10e()
    qd_scale = min(1.0, lim.qd_nominal_rad_s / float(np.min(model.limits.qd_max_rad_s)))
    return JointPath.from_waypoints(np.array(waypoints), model.limits, qd_scale=qd_scale,
                                    qdd_nominal=lim.qdd_nominal_rad_s2)


def run(config: CellConfig, duration_s: float, print_every_s: float, solver: str | None) -> int:
    cap = config.capsules
    model = build_ur10e(
        tool_offset_xyz_m=tuple(config.robot.tool_offset_xyz_m),
        tool_offset_rpy_rad=tuple(config.robot.tool_offset_rpy_rad),
        tool_capsule=ToolCapsule(length_m=cap.tool_length_m, radius_m=cap.tool_radius_m),
    )
    scaler = SafetyScaler.from_config(model, config)
    if solver is not None:
        scaler = SafetyScaler(model, scaler.params, scaler.rules, solver)
    path = build_path(config, cycles=max(1, math.ceil(duration_s / 6.0)))
    dt = scaler.params.t_ctrl_s
    scene = Scene()
    steps = int(round(duration_s / dt))
    every = max(1, int(round(print_every_s / dt)))
    tracker_every = max(1, int(round(TRACKER_PERIOD_S / dt)))

    print("cellctl safety demo: ISO/TS 15066 speed-and-separation *performance* layer (not safety-rated)")
    p = scaler.params
    print(f"v_human {p.v_human_m_s} m/s, t_react {p.t_react_s} s, a_brake {p.a_brake_m_s2} m/s², "
          f"C+Z_d+Z_r {p.margin_m:.3f} m, stop below {p.min_protective_distance_m:.3f} m, "
          f"t_ctrl {dt * 1e3:.0f} ms, solver {scaler.solver}")
    header = (f"{'t [s]':>6} {'s [s]':>6} {'person x':>8} {'sep [m]':>7} {'v_appr':>7} {'v_lim':>7} "
              f"{'alpha':>6}  {'limited by':<15} pair")
    print(header)
    print("-" * len(header))

    s = 0.0
    qd = np.zeros(6)
    human = scene.measure(0.0)
    limited = Counter()
    stopped_s = 0.0
    min_sep = math.inf
    result: ScalingResult | None = None
    for k in range(steps + 1):
        t = k * dt
        if k % tracker_every == 0:
            human = scene.measure(t)
        point = path.at(s)
        result = scaler.scale(point.q_rad, qd, point.dq_ds * point.s_dot_nom, human, t)
        alpha = result.alpha
        qd = point.dq_ds * point.s_dot_nom * alpha
        s = min(path.duration_s, s + point.s_dot_nom * alpha * dt)
        limited[result.limited_by] += 1
        stopped_s += dt if alpha == 0.0 else 0.0
        min_sep = min(min_sep, result.min_separation_m)
        if k % every == 0:
            print(_row(t, s, scene.torso_x(t), result))
    print("-" * len(header))
    total = sum(limited.values())
    shares = ", ".join(f"{name} {100.0 * n / total:.0f} %" for name, n in limited.most_common())
    print(f"path progress {s:.2f} s of nominal time in {duration_s:.2f} s; stopped {stopped_s:.2f} s; "
          f"min separation {min_sep:.3f} m")
    print(f"limited by: {shares}")
    return 0


def _row(t: float, s: float, x: float, r: ScalingResult) -> str:
    pair = f"{r.robot_part}↔{r.human_part}" if r.robot_part else ""
    flag = "  [STOP]" if r.protective_stop else "  [accel overridden]" if r.accel_overridden else ""
    return (f"{t:6.2f} {s:6.2f} {x:8.2f} {r.min_separation_m:7.3f} {r.v_approach_m_s:7.3f} "
            f"{r.v_lim_m_s:7.3f} {r.alpha:6.3f}  {r.limited_by:<15} {pair}{flag}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="cellctl.toml to use (default: built-in defaults)")
    parser.add_argument("--duration", type=float, default=16.0, help="virtual seconds to simulate (default 16)")
    parser.add_argument("--print-every", type=float, default=0.25, help="seconds between table rows (default 0.25)")
    parser.add_argument("--solver", choices=("closed_form", "piqp"), help="override ssm.solver")


def main(args: argparse.Namespace) -> int:
    if not (0.0 < args.duration <= 600.0):
        print("cellctl safety-demo: --duration must be in (0, 600] s")
        return 2
    if args.print_every <= 0.0:
        print("cellctl safety-demo: --print-every must be > 0")
        return 2
    return run(load_config(args.config), args.duration, args.print_every, args.solver)
