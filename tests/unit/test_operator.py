"""The simulated operator: deterministic scenes, a plausible body, the demo intrusion, its feed."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from cellctl.config import CellConfig
from cellctl.kinematics import build_ur10e
from cellctl.safety.geometry import capsule_pairs
from cellctl.safety.human import HumanRules, check_human
from cellctl.tracking.schema import FeedLimits
from cellctl.tracking.source import create_source
from cellctl.tracking.udp import UdpHumanFeed
from sim_backend.operator import (
    BODY_PARTS,
    Body,
    DemoStage,
    Keyframe,
    LiveOperator,
    OperatorPublisher,
    OperatorSource,
    Pose,
    ScriptedOperator,
    body_capsules,
    demo_scene,
    make_scene,
    random_scene,
    reach,
)

# the path of `cellctl run --cycle` (cellctl.run): the tool sweeps across the front of the table
SWEEP_A = np.array([math.pi - 0.6, -1.2, 1.9, -2.2708, -1.5708, 0.0])
SWEEP_B = np.array([math.pi + 0.6, -1.2, 1.9, -2.2708, -1.5708, 0.0])


def min_separation_to_sweep(a_m: np.ndarray, b_m: np.ndarray, r_m: np.ndarray, kin, steps: int = 9) -> float:
    best = math.inf
    for w in np.linspace(0.0, 1.0, steps):
        caps = kin.capsule_state(SWEEP_A + w * (SWEEP_B - SWEEP_A))
        pairs = capsule_pairs(caps.a_m, caps.b_m, caps.radius_m, a_m, b_m, r_m)
        best = min(best, float(pairs.separation_m.min()))
    return best


def test_scenes_are_deterministic():
    one, two = demo_scene(), demo_scene()
    for t in np.linspace(0.0, 65.0, 40):
        s1, s2 = one.sample(float(t)), two.sample(float(t))
        np.testing.assert_array_equal(s1.a_m, s2.a_m)
        np.testing.assert_array_equal(s1.velocity_m_s, s2.velocity_m_s)
    r1, r2, r3 = random_scene(7, 120.0), random_scene(7, 120.0), random_scene(8, 120.0)
    assert r1.keyframes == r2.keyframes
    assert r1.keyframes != r3.keyframes
    np.testing.assert_array_equal(r1.capsules_at(33.3)[0], r2.capsules_at(33.3)[0])


def min_separation_to_route(a_m: np.ndarray, b_m: np.ndarray, r_m: np.ndarray, kin, waypoints, steps=15) -> float:
    best = math.inf
    for q0, q1 in zip(waypoints, waypoints[1:], strict=False):
        for w in np.linspace(0.0, 1.0, steps):
            caps = kin.capsule_state(q0 + w * (q1 - q0))
            pairs = capsule_pairs(caps.a_m, caps.b_m, caps.radius_m, a_m, b_m, r_m)
            best = min(best, float(pairs.separation_m.min()))
    return best


def test_demo_scene_works_in_the_robot_path_steps_back_and_leaves():
    """The clock-driven demo scene against cellctl demo's fetch route (to the left hand-over area)."""
    from cellctl.demo import demo_route
    from cellctl.loop import model_from_config

    config = CellConfig()
    model = model_from_config(config)
    route = demo_route(config, model)
    waypoints = np.array([route.park_rad, *route.fetch_rad])
    kin = model.workspace()
    op = demo_scene(stage=DemoStage.for_area(config.task.areas[route.area]))

    def separation(t: float) -> float:
        s = op.sample(t)
        return min_separation_to_route(s.a_m, s.b_m, s.radius_m, kin, waypoints)

    assert separation(1.0) > 1.5  # at the shelf: far from the route
    assert separation(5.0) < 0.3  # working at the hand-over area, where the robot puts its parts down
    assert separation(9.0) > 1.2 and separation(12.0) > 1.2  # stepped back: clear of the whole route
    assert separation(20.0) < 0.3  # back at work
    assert separation(29.0) > 1.5  # gone to the shelf
    assert separation(35.0) < 0.3  # periodic: the scene starts over


def test_live_operator_is_redirected_from_where_it_is():
    stage = DemoStage()
    op = LiveOperator(stage.at_shelf())
    arrive = op.walk(2.0, stage.working(op.body), stage.walk_speed_m_s)
    assert arrive > 4.0
    np.testing.assert_allclose(op.capsules_at(1.0)[0], op.capsules_at(2.0)[0])  # still at the shelf until 2 s
    mid = op.pose_at(3.0)
    back = op.go(3.0, stage.stepped_back(), stage.step_back_s)  # a new plan from mid-walk
    assert back == pytest.approx(3.0 + stage.step_back_s)
    assert op.pose_at(3.0) == mid and op.goal() == stage.stepped_back()
    np.testing.assert_allclose(op.capsules_at(back + 1.0)[0], body_capsules(stage.stepped_back(), op.body)[0])
    speeds = [np.linalg.norm(op.sample(float(t)).velocity_m_s, axis=1).max() for t in np.arange(0.0, 8.0, 0.05)]
    assert max(speeds) < 2.0  # brisk, no jump where the plan changed


def test_demo_scene_is_periodic_and_continuous():
    op = demo_scene()
    np.testing.assert_allclose(op.capsules_at(0.0)[0], op.capsules_at(30.0)[0], atol=1e-12)
    ts = np.arange(0.0, 30.0, 0.01)
    points = np.array([np.concatenate(op.capsules_at(float(t))) for t in ts])
    step = np.abs(np.diff(points, axis=0)).max()
    assert step < 0.03  # no jumps: < 3 m/s anywhere over 10 ms


def test_velocities_match_the_motion_and_are_plausible():
    op = demo_scene()
    for t in (6.0, 10.3, 17.0, 27.5):
        s = op.sample(t)
        a_next, b_next = op.capsules_at(t + 1e-4)
        va, vb = (a_next - s.a_m) / 1e-4, (b_next - s.b_m) / 1e-4
        faster = np.where((vb**2).sum(1) > (va**2).sum(1), 1, 0)
        expected = np.where(faster[:, None] == 1, vb, va)
        np.testing.assert_allclose(s.velocity_m_s, expected, atol=2e-3)
    speeds = [np.linalg.norm(op.sample(float(t)).velocity_m_s, axis=1).max() for t in np.arange(0, 30, 0.1)]
    assert 0.8 < max(speeds) < 2.5  # walking, a quick reach; never a teleport


@pytest.mark.parametrize("seed", range(6))
def test_random_scenes_stay_in_the_tracked_space_and_reach_into_the_shared_space(seed):
    op = random_scene(seed, 90.0)
    lo, hi = np.array(FeedLimits().workspace_min_m), np.array(FeedLimits().workspace_max_m)
    kin = build_ur10e().workspace()
    closest = math.inf
    for t in np.arange(0.0, 90.0, 0.25):
        a, b = op.capsules_at(float(t))
        assert (a >= lo).all() and (a <= hi).all() and (b >= lo).all() and (b <= hi).all()
        if t % 1.0 == 0.0:
            closest = min(closest, min_separation_to_sweep(a, b, op.body.radii_m(), kin, steps=3))
    assert closest < 0.4  # over 90 s somebody comes close to the robot


def test_arm_keeps_its_link_lengths_and_reaches_its_target():
    body = Body()
    pose = reach(Pose(1.2, 0.0, yaw_rad=math.pi, lean_m=0.1), "right", (0.85, 0.05, 0.1), body)
    op = ScriptedOperator([Keyframe(0.0, pose)], body)
    a, b = op.capsules_at(0.0)
    right_upper, right_fore = BODY_PARTS.index("right_upper_arm"), BODY_PARTS.index("right_forearm")
    assert np.linalg.norm(b[right_upper] - a[right_upper]) == pytest.approx(body.upper_arm_m)
    assert np.linalg.norm(b[right_fore] - a[right_fore]) == pytest.approx(body.forearm_m)
    np.testing.assert_allclose(b[right_fore], [0.85, 0.05, 0.1], atol=1e-9)
    np.testing.assert_allclose(a[right_fore], b[right_upper])  # the elbow joins the two
    far = reach(Pose(2.0, 0.0), "left", (0.0, 0.0, 0.0), body)  # out of reach: arm stretched towards it
    a, b = ScriptedOperator([Keyframe(0.0, far)], body).capsules_at(0.0)
    reach_m = np.linalg.norm(b[3] - a[2])
    assert reach_m == pytest.approx(body.upper_arm_m + body.forearm_m, abs=1e-3)


def test_script_validation_and_extension():
    with pytest.raises(ValueError, match="at least one keyframe"):
        ScriptedOperator([])
    with pytest.raises(ValueError, match="must not decrease"):
        ScriptedOperator([Keyframe(1.0, Pose(1, 1)), Keyframe(0.5, Pose(1, 1))])
    op = ScriptedOperator([Keyframe(0.0, Pose(2.0, 0.0))])
    op.extend([Keyframe(2.0, Pose(1.0, 0.0))])
    assert op.pose_at(1.0).x_m == pytest.approx(1.5)
    assert op.pose_at(5.0).x_m == 1.0  # holds the last pose
    with pytest.raises(ValueError, match="earlier than"):
        op.extend([Keyframe(1.0, Pose(0.0, 0.0))])
    with pytest.raises(ValueError, match="unknown operator scene"):
        make_scene("dance")


def test_heading_turns_the_short_way():
    turn = [Keyframe(0.0, Pose(2, 0, yaw_rad=math.pi - 0.1)), Keyframe(1.0, Pose(2, 0, yaw_rad=-math.pi + 0.1))]
    op = ScriptedOperator(turn)
    assert abs(abs(op.pose_at(0.5).yaw_rad) - math.pi) < 1e-9


def test_source_in_virtual_time_samples_like_a_tracker():
    source = OperatorSource(demo_scene(), rate_hz=50.0)
    rules = HumanRules(max_age_s=0.1)
    t0 = 1000.0
    first = source.poll(t0)
    assert first.names == BODY_PARTS and first.stamp_s == t0
    assert source.poll(t0 + 0.010) is first  # held between samples
    later = source.poll(t0 + 12.0)
    assert later.stamp_s == t0 + 12.0 and check_human(later, t0 + 12.0, rules) is None
    np.testing.assert_allclose(later.a_m, demo_scene().capsules_at(12.0)[0])  # scene time from the first poll


def test_source_from_config_and_registry():
    source = create_source("sim", CellConfig(), scene="random", seed=3)
    assert isinstance(source, OperatorSource) and source.period_s == pytest.approx(1 / 50)
    assert source.poll(0.0).n_parts == 6


def test_publisher_sends_over_the_udp_feed():
    feed = UdpHumanFeed(FeedLimits(), max_age_s=0.5, port=0)
    publisher = OperatorPublisher(demo_scene(), feed.address, rate_hz=100.0)
    try:
        publisher.send(12.0)
        deadline = time.monotonic() + 5.0
        state = None
        while state is None and time.monotonic() < deadline:
            state = feed.poll()
            time.sleep(0.001)
        assert state is not None and state.names == BODY_PARTS
        np.testing.assert_allclose(state.a_m, demo_scene().capsules_at(12.0)[0], atol=1e-4)
        assert state.velocity_m_s is not None
        assert check_human(state, time.monotonic(), HumanRules(max_age_s=0.5)) is None
        sent = publisher.run(duration_s=0.2)
        assert sent > 5
        deadline = time.monotonic() + 5.0
        while feed.stats()["received"] < sent and time.monotonic() < deadline:
            feed.poll()
            time.sleep(0.001)
        assert feed.stats()["rejected"] == 0 and feed.stats()["accepted"] >= 2
    finally:
        publisher.close()
        feed.close()
