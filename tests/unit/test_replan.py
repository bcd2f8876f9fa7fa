"""Re-planning around a person: a clear path where one exists, a clear "none" where none does."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.config import CellConfig
from cellctl.loop import model_from_config
from cellctl.planning.replan import Occupancy, Replanner, ReplanSettings, remaining_waypoints
from cellctl.safety import HumanState, capsule_pairs
from cellctl.task.poses import compute_poses

CONFIG = CellConfig()
MODEL = model_from_config(CONFIG)
POSES = compute_poses(MODEL, CONFIG)
KIN = MODEL.workspace()
QA, QB = POSES.above("bin_b"), POSES.above("left")  # a sweep across the front of the table


def column(x: float, y: float, radius: float, top: float = 0.35) -> Occupancy:
    """A standing person as one vertical capsule from the floor to ``top`` (base frame)."""
    return Occupancy(np.array([[x, y, -0.85]]), np.array([[x, y, top]]), np.array([radius]))


def clearance_along(waypoints, occupancy: Occupancy, step_rad: float = 0.004) -> float:
    """Independent check: capsule_pairs at a finer step than the planner's, over the whole path."""
    least = np.inf
    for q0, q1 in zip(waypoints[:-1], waypoints[1:], strict=True):
        n = max(1, int(np.ceil(np.abs(q1 - q0).max() / step_rad)))
        for k in range(n + 1):
            caps = KIN.capsule_state(q0 + (k / n) * (q1 - q0))
            geo = capsule_pairs(caps.a_m, caps.b_m, caps.radius_m, occupancy.a_m, occupancy.b_m, occupancy.radius_m)
            least = min(least, float((geo.distance_m - caps.radius_m[:, None] - occupancy.radius_m[None, :]).min()))
    return least


def test_blocked_straight_path_gets_a_detour_that_keeps_its_clearance():
    mid = KIN.tcp_pose(0.5 * (QA + QB))[:3, 3]
    person = column(mid[0] + 0.3, mid[1], 0.15)
    planner = Replanner(MODEL, ReplanSettings(clearance_m=0.2))
    ok, _ = planner.segment_clear(QA, QB, person)
    assert not ok  # the straight joint path sweeps through the person
    result = planner.plan(QA, [QB], person)
    assert result.found and not result.direct and result.vias >= 1, result.reason
    path = [QA] + [np.array(w) for w in result.waypoints_rad]
    np.testing.assert_allclose(path[-1], QB)
    assert clearance_along(path, person) >= 0.2 - 0.01  # between samples the error is tiny at 0.02 rad
    assert result.min_clearance_m >= 0.2


def test_a_clear_path_is_kept_as_it_is():
    far = column(2.5, 2.5, 0.2)
    result = Replanner(MODEL, ReplanSettings(clearance_m=0.3)).plan(QA, [QB], far)
    assert result.found and result.direct and result.vias == 0
    np.testing.assert_allclose(result.waypoints_rad[-1], QB)


def test_no_path_when_the_person_stands_on_the_goal():
    goal = KIN.tcp_pose(QB)[:3, 3]
    person = column(goal[0], goal[1], 0.2)
    result = Replanner(MODEL, ReplanSettings(clearance_m=0.2)).plan(QA, [QB], person)
    assert not result.found and result.waypoints_rad == ()
    assert "waypoint 1 of 1" in result.reason and "from the person" in result.reason


def test_no_path_when_the_person_fills_the_way():
    # a wide wall of person capsules across the whole front of the robot: no detour clears it
    ys = np.linspace(-0.9, 0.9, 10)
    wall = Occupancy(np.array([[0.55, y, -0.85] for y in ys]), np.array([[0.55, y, 1.6] for y in ys]),
                     np.full(len(ys), 0.12))  # fmt: skip
    planner = Replanner(MODEL, ReplanSettings(clearance_m=0.1, samples=40))
    qa, qb = POSES.above("bin_b"), POSES.above("bin_a")
    qb = qb.copy()
    qb[0] -= 2 * np.pi  # via the front, where the wall is
    assert planner.clearance_m(qa, wall) > 0.1 and planner.clearance_m(qb, wall) > 0.1
    result = planner.plan(qa, [qb], wall)
    if result.found:  # any path it finds must be clear (e.g. round the back of the robot)
        path = [qa] + [np.array(w) for w in result.waypoints_rad]
        assert clearance_along(path, wall) >= 0.1 - 0.01
    else:
        assert "no clear detour" in result.reason


def test_a_robot_already_too_close_may_leave_but_never_get_closer():
    start = KIN.tcp_pose(QA)[:3, 3]
    person = column(start[0] + 0.35, start[1], 0.1)
    planner = Replanner(MODEL, ReplanSettings(clearance_m=0.5))
    c0 = planner.clearance_m(QA, person)
    assert c0 < 0.5
    result = planner.plan(QA, [QB], person)
    if result.found:
        path = [QA] + [np.array(w) for w in result.waypoints_rad]
        assert clearance_along(path, person) >= c0 - 0.01


def test_occupancy_adds_the_predicted_motion_with_bounded_speed():
    human = HumanState.capsules({"torso": ([1.2, 0, -0.5], [1.2, 0, 0.5], 0.2)}, 0.0,
                                velocity_m_s=np.array([[-5.0, 0.0, 0.0]]))  # fmt: skip
    occ = Occupancy.from_human(human, horizon_s=1.0, step_s=0.25, max_speed_m_s=1.6)
    assert occ.a_m.shape == (5, 3)
    np.testing.assert_allclose(occ.a_m[-1], [1.2 - 1.6, 0, -0.5])  # 1 s at the bounded 1.6 m/s
    still = Occupancy.from_human(HumanState.capsules({"t": ([1, 0, 0], [1, 0, 1], 0.2)}, 0.0), 1.0)
    assert still.a_m.shape == (1, 3)


def test_remaining_waypoints_follow_the_robot_along_its_motion():
    start, w1, w2 = np.zeros(6), np.full(6, 1.0), np.full(6, 2.0)
    np.testing.assert_allclose(remaining_waypoints(np.full(6, 0.2), start, [w1, w2])[0], w1)
    rest = remaining_waypoints(np.full(6, 1.5) + 0.01, start, [w1, w2])
    assert len(rest) == 1 and np.allclose(rest[0], w2)


@pytest.mark.parametrize("bad", [[], [np.full(6, 9.0)]])
def test_bad_goals_are_refused_with_a_reason(bad):
    result = Replanner(MODEL).plan(QA, bad, Occupancy.none())
    assert not result.found and result.reason
