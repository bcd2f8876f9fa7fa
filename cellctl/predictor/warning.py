"""The warning a forecast slowdown becomes: what a person needs to hear, what the dialogue asks.

From a fired :class:`~cellctl.predictor.forecast.ForecastResult`:

- **when**: ``slowdown_in_s``, virtual seconds from the snapshot until α first drops below
  ``slowdown_alpha`` (the first dip below 1 if it never does), and ``s_slowdown``, where on the path;
- **where**: the robot part and the person's part of the pair that limited α there (the
  closest pair at that point if the joint limits did), the named area of ``task.areas`` nearest
  (in the table plane) to the middle of that pair's closest points, within ``area_radius_m``,
  and ``min_separation_m``, the smallest separation the forecast saw;
- **how much**: ``seconds_lost``, the loss when the rule fired (a lower bound: the virtual robot
  stops there; the full loss when the pass ran to the end);
- **what to do**: ``step_back`` when the person is in the way where they are now (their part
  moves less than ``wait_motion_m`` before the slowdown), ``wait`` when the predicted motion
  brings them into the path (walking in): then waiting lets the robot pass.

``text`` is the robot-initiated question the voice API turns into a yes/no prompt ("yes" means
the person makes room).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellctl.messages import PredictorWarning
from cellctl.predictor.forecast import ForecastResult
from cellctl.predictor.table import PathTable
from cellctl.safety import HumanState, closest_points_segments

ACTIONS = ("step_back", "wait")


@dataclass(frozen=True)
class WarningParams:
    areas: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    area_radius_m: float = 0.45
    wait_motion_m: float = 0.15
    min_lead_s: float = 1.0

    @classmethod
    def from_config(cls, config) -> WarningParams:
        areas = tuple((str(k), tuple(float(x) for x in v)) for k, v in config.task.areas.items())
        p = config.predictor
        return cls(areas, p.area_radius_m, p.wait_motion_m, p.min_lead_s)


@dataclass(frozen=True)
class Conflict:
    """The limiting pair at the slowdown: names, closest points (base frame), separation."""

    robot_part: str
    human_part: str
    robot_point_m: np.ndarray
    human_point_m: np.ndarray
    separation_m: float
    human_index: int


def conflict_at(table: PathTable, s: float, human: HumanState, robot_part: str, human_part: str) -> Conflict | None:
    """The named pair's closest points at path parameter ``s`` (the closest pair if a name is unknown)."""
    if human is None or human.n_parts == 0:
        return None
    caps = table.capsule_state_at(s)
    names = table.model.capsule_names
    h_names = [human.part_name(i) for i in range(human.n_parts)]
    dist, _lam, _mu, c_r, c_h = closest_points_segments(caps.a_m[:, None], caps.b_m[:, None],
                                                        human.a_m[None], human.b_m[None])
    gap = dist - caps.radius_m[:, None] - human.radius_m[None, :]
    if robot_part in names and human_part in h_names:
        r, h = names.index(robot_part), h_names.index(human_part)
    else:
        r, h = np.unravel_index(int(np.argmin(gap)), gap.shape)
    return Conflict(names[r], h_names[h], c_r[r, h], c_h[r, h], max(float(gap[r, h]), 0.0), int(h))


def nearest_area(point_m: np.ndarray, params: WarningParams) -> str | None:
    """The named area whose centre is nearest to ``point_m`` in the table plane, within the radius."""
    best, best_d = None, math.inf
    for name, centre in params.areas:
        d = math.hypot(point_m[0] - centre[0], point_m[1] - centre[1])
        if d < best_d:
            best, best_d = name, d
    return best if best_d <= params.area_radius_m else None


def compose_warning(result: ForecastResult, table: PathTable, trajectory_id: int, params: WarningParams,
                    now_human: HumanState, stamp_s: float = 0.0, extra: dict | None = None) -> PredictorWarning:
    """The :class:`PredictorWarning` of a fired forecast (``result.status`` "warn" or "deferred")."""
    slow = result.slowdown
    s_slow = slow.s if slow is not None else result.s_final
    t_slow = slow.t_virt_s if slow is not None else (result.fired_at_s or result.t_virt_s)
    human_then = slow.human if slow is not None and slow.human is not None else now_human
    conflict = conflict_at(table, s_slow, human_then, slow.robot_part if slow else "", slow.human_part if slow else "")
    lost = result.t_virt_s - result.t_rem_s if result.completed else result.delay_s
    area = None
    action = "step_back"
    if conflict is not None:
        area = nearest_area(0.5 * (conflict.robot_point_m + conflict.human_point_m), params)
        k = conflict.human_index
        if k < now_human.n_parts and human_then.n_parts == now_human.n_parts:
            moved = max(float(np.linalg.norm(human_then.a_m[k] - now_human.a_m[k])),
                        float(np.linalg.norm(human_then.b_m[k] - now_human.b_m[k])))
            if moved > params.wait_motion_m:
                action = "wait"
    min_sep = result.min_separation_m
    if not math.isfinite(min_sep) and conflict is not None:
        min_sep = conflict.separation_m
    late = t_slow < params.min_lead_s
    info = {
        "late": late,
        "loss_is_lower_bound": not result.completed,
        "threshold_s": result.threshold_s,
        "check_fired_at_s": result.fired_at_s,
        "steps": result.steps,
        "steps_evaluated": result.steps_evaluated,
        "forecast_wall_s": result.wall_s,
        "slowdown_alpha": slow.alpha if slow is not None else None,
    }
    info.update(extra or {})
    return PredictorWarning(
        trajectory_id=int(trajectory_id),
        t_rem_s=result.t_rem_s,
        t_virt_s=result.t_rem_s + lost,
        seconds_lost=lost,
        slowdown_in_s=t_slow,
        s_slowdown=s_slow,
        min_alpha=result.min_alpha,
        robot_part=conflict.robot_part if conflict else (slow.robot_part if slow else ""),
        human_part=conflict.human_part if conflict else (slow.human_part if slow else ""),
        near_area=area,
        min_separation_m=min_sep,
        human_model=result.human_model,
        suggested_action=action,
        text=warning_text(action, area, t_slow, lost, not result.completed),
        stamp_s=stamp_s,
        extra=info,
    )


def warning_text(action: str, area: str | None, slowdown_in_s: float, seconds_lost: float, at_least: bool) -> str:
    """The spoken question, short enough for a voice prompt."""
    where = f"near the {area} area" if area else "where you are"
    secs = max(1, round(slowdown_in_s))
    when = f"in about {secs} second{'s' if secs != 1 else ''}" if slowdown_in_s >= 0.75 else "now"
    lost = max(1, round(seconds_lost))
    cost = f"{'at least ' if at_least else ''}{lost} second{'s' if lost != 1 else ''}"
    if action == "wait":
        return (f"I am about to pass {where} {when}. If you come closer I will have to slow down and lose {cost}. "
                "Can you wait until I have passed?")
    back = f"step back from the {area} area" if area else "step back a little"
    return f"I need to pass {where} {when} and you are in my way: I would lose {cost}. Can you {back}?"


__all__ = ["ACTIONS", "Conflict", "WarningParams", "compose_warning", "conflict_at", "nearest_area", "warning_text"]
