"""Point-at geometry against hand-computed cases, including every kind of miss."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.config import CellConfig, ConfigError, parse_config
from cellctl.gestures.frames import LandmarkFrame
from cellctl.gestures.geometry import SensorGeometry
from cellctl.gestures.pointat import (
    PointAtError,
    PointAtFilter,
    PointAtSettings,
    intersect_table,
    nearest_area,
    point_at,
    pointing_ray,
)

IDENTITY = SensorGeometry(np.eye(3), np.zeros(3))  # sensor frame == base frame, for hand computation
AREAS = {"left": np.array([0.6, 0.45, 0.0]), "center": np.array([0.75, 0.0, 0.0]), "right": np.array([0.6, -0.45, 0.0])}


def settings(**kw) -> PointAtSettings:
    base = dict(areas=AREAS, table_z_m=0.0, max_area_distance_m=0.25, max_ray_length_m=3.0,
                min_ray_table_angle_rad=0.1, visibility_threshold=0.5, landmark_noise_m=0.01,
                pointing_bias_rad=0.05, filter_frames=5, area_hysteresis_m=0.05)
    base.update(kw)
    return PointAtSettings(**base)


def arm_frame(elbow, wrist, *, side: int = 1, shoulder=None, hand=None, visible: float = 1.0,
              metric: bool = True, stamp_s: float = 0.0) -> LandmarkFrame:
    """A person whose ``side`` arm (0 left, 1 right) has the given landmarks; the other arm hangs down."""
    pose = np.zeros((33, 3))
    vis = np.full(33, 0.9)
    elbow, wrist = np.asarray(elbow, float), np.asarray(wrist, float)
    shoulder = elbow + (elbow - wrist) if shoulder is None else np.asarray(shoulder, float)
    other = 1 - side
    other_shoulder = shoulder + np.array([0.0, 0.35 if other == 0 else -0.35, 0.0])
    pose[11 + side], pose[13 + side], pose[15 + side] = shoulder, elbow, wrist
    pose[11 + other] = other_shoulder
    pose[13 + other] = other_shoulder - [0, 0, 0.3]
    pose[15 + other] = other_shoulder - [0, 0, 0.56]
    vis[[11 + side, 13 + side, 15 + side]] = visible
    hands = np.zeros((2, 21, 3))
    present = np.zeros(2, bool)
    if hand is not None:
        hands[side] = hand
        present[side] = True
    return LandmarkFrame(stamp_s, pose, vis, hands, present, metric=metric)


def straight_finger_hand(wrist, direction, length_m: float = 0.09) -> np.ndarray:
    """21 hand points with the index finger MCP(5)..tip(8) on a straight line from near the wrist."""
    wrist, direction = np.asarray(wrist, float), np.asarray(direction, float) / np.linalg.norm(direction)
    hand = np.tile(wrist, (21, 1))
    mcp = wrist + 0.08 * direction
    for k, idx in enumerate((5, 6, 7, 8)):
        hand[idx] = mcp + (k / 3.0) * length_m * direction
    hand[9] = wrist + np.array([0.0, 0.0, 0.08])  # middle MCP somewhere near the palm
    return hand


def test_forearm_ray_hits_the_table_where_hand_computed():
    # elbow (1.2, 0, 0.5) → wrist (1.0, 0, 0.3): d = (-1, 0, -1)/√2; from the wrist, z 0.3 → 0 at t = 0.3√2,
    # so the hit is (0.7, 0, 0), 0.05 m from the "center" area.
    res = point_at(arm_frame([1.2, 0, 0.5], [1.0, 0, 0.3]), IDENTITY, settings())
    assert res.reason == "hit"
    assert res.area == "center"
    np.testing.assert_allclose(res.hit_in_base_m, [0.7, 0.0, 0.0], atol=1e-12)
    assert res.distance_to_area_m == pytest.approx(0.05)
    np.testing.assert_allclose(res.ray.direction_in_base, np.array([-1, 0, -1]) / math.sqrt(2), atol=1e-12)
    assert res.ray.side == "right" and not res.ray.used_finger


def test_arm_only_uncertainty_is_bias_and_landmark_noise():
    res = point_at(arm_frame([1.2, 0, 0.5], [1.0, 0, 0.3]), IDENTITY, settings())
    forearm_m = 0.2 * math.sqrt(2)
    expected = math.sqrt(0.05**2 + (math.sqrt(2) * 0.01 / forearm_m) ** 2)
    assert res.uncertainty_rad == pytest.approx(expected)


def test_lateral_hit_maps_to_side_area_and_left_arm_works():
    # Left arm: wrist (1.0, 0.3, 0.3), direction (-0.4, 0.15, -0.3) normalised → t·d_z = -0.3 at t' = 1:
    # hit = (1.0 - 0.4, 0.3 + 0.15, 0) = (0.6, 0.45, 0): exactly the "left" area.
    wrist = np.array([1.0, 0.3, 0.3])
    elbow = wrist - 0.5 * np.array([-0.4, 0.15, -0.3])
    res = point_at(arm_frame(elbow, wrist, side=0), IDENTITY, settings())
    assert res.area == "left" and res.ray.side == "left"
    np.testing.assert_allclose(res.hit_in_base_m, [0.6, 0.45, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    ("elbow", "wrist", "reason"),
    [
        ([1.2, 0, 0.3], [1.0, 0, 0.3], "parallel"),  # horizontal forearm: parallel to the table
        ([1.2, 0, 0.32], [1.0, 0, 0.3], "parallel"),  # 5.7° < min angle 0.1 rad
        ([1.2, 0, 0.1], [1.0, 0, 0.3], "away"),  # pointing up, away from the table below
        ([1.2, 0, -0.1], [1.0, 0, -0.3], "away"),  # below the table, pointing further down: plane behind
        ([1.2, 0, 0.54], [1.0, 0, 0.5], "too-far"),  # shallow (11°): the plane is 2.55 m away, limit 2.0
        ([1.2, 0, 0.5], [1.2, 0.2, 0.3], "no-area"),  # hits (1.2, 0.5, 0), far from every area
    ],
)
def test_misses_give_no_area(elbow, wrist, reason):
    res = point_at(arm_frame(elbow, wrist), IDENTITY, settings(max_ray_length_m=2.0))
    assert res.area is None
    assert res.reason == reason


def test_intersect_table_formula_and_plane_height():
    hit, reason = intersect_table(np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, -1.0]), settings(table_z_m=0.2))
    assert reason == "hit"
    np.testing.assert_allclose(hit, [0.8, 0.0, 0.2], atol=1e-12)
    assert intersect_table(np.array([0, 0, 1.0]), np.array([1.0, 0, 0.0]), settings())[1] == "parallel"


def test_nearest_area_radius():
    assert nearest_area(np.array([0.6, 0.3, 0.0]), settings()) == ("left", pytest.approx(0.15))
    name, dist = nearest_area(np.array([0.2, 0.0, 0.0]), settings())
    assert name is None and dist == pytest.approx(0.55)
    assert nearest_area(np.zeros(3), settings(areas={})) == (None, None)


def test_index_finger_refines_direction_and_origin():
    elbow, wrist = np.array([1.2, 0.0, 0.5]), np.array([1.0, 0.0, 0.3])
    d_finger = np.array([-1.0, 0.15, -1.0])  # 8° off the forearm, towards +y
    hand = straight_finger_hand(wrist, d_finger)
    res = point_at(arm_frame(elbow, wrist, hand=hand), IDENTITY, settings())
    ray = res.ray
    assert ray.used_finger
    np.testing.assert_allclose(ray.origin_in_base_m, hand[8])
    d = np.array(ray.direction_in_base)
    d_arm = (wrist - elbow) / np.linalg.norm(wrist - elbow)
    u_f = d_finger / np.linalg.norm(d_finger)
    # The refined direction lies in the plane of the two, between them.
    assert np.dot(np.cross(d_arm, u_f), d) == pytest.approx(0.0, abs=1e-12)
    angle = lambda a, b: math.acos(np.clip(np.dot(a, b), -1, 1))  # noqa: E731
    assert angle(d, d_arm) + angle(d, u_f) == pytest.approx(angle(d_arm, u_f))
    assert 0.0 < res.hit_in_base_m[1]


def test_bent_finger_is_not_used():
    elbow, wrist = np.array([1.2, 0.0, 0.5]), np.array([1.0, 0.0, 0.3])
    hand = straight_finger_hand(wrist, [-1.0, 0.0, -1.0])
    hand[8] = hand[6] + np.array([0.0, 0.0, -0.05])  # tip curled down
    res = point_at(arm_frame(elbow, wrist, hand=hand), IDENTITY, settings())
    assert not res.ray.used_finger


def test_occluded_or_hanging_arm_does_not_point():
    assert point_at(arm_frame([1.2, 0, 0.5], [1.0, 0, 0.3], visible=0.2), IDENTITY, settings()).reason == "no-arm"
    # straight down from the shoulder: extended, but not raised
    hanging = arm_frame([1.3, 0, 0.45], [1.3, 0, 0.2], shoulder=[1.3, 0, 0.75])
    assert pointing_ray(hanging, IDENTITY, settings()) is None


def test_normalised_image_coordinates_are_refused():
    with pytest.raises(PointAtError, match="metric"):
        point_at(arm_frame([0.5, 0.5, 0], [0.45, 0.55, 0], metric=False), IDENTITY, settings())


def test_camera_transform_gives_the_same_hit():
    geometry = SensorGeometry.look_at(np.array([-0.3, 0.0, 0.9]), np.array([1.35, 0.1, 0.5]))
    elbow, wrist = np.array([1.2, 0, 0.5]), np.array([1.0, 0, 0.3])
    frame_base = arm_frame(elbow, wrist)
    frame_sensor = LandmarkFrame(0.0, geometry.to_sensor(frame_base.pose_xyz), frame_base.pose_visibility,
                                 frame_base.hands_xyz, frame_base.hands_present)
    res = point_at(frame_sensor, geometry, settings())
    assert res.area == "center"
    np.testing.assert_allclose(res.hit_in_base_m, [0.7, 0.0, 0.0], atol=1e-9)


def test_look_at_axes_hand_computed():
    g = SensorGeometry.look_at(np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0]))
    # Looking along +x with image x horizontal: x_cam = -y_base, y_cam (down) = -z_base, z_cam = +x_base.
    np.testing.assert_allclose(g.rotation_base_from_sensor, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(g.up_in_sensor, [0, -1, 0], atol=1e-12)
    p = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(g.to_base(g.to_sensor(p)), p)


def test_camera_looking_straight_down_is_a_config_error():
    cfg = parse_config({"gestures": {"camera_position_in_base_m": [1, 0, 2], "camera_target_in_base_m": [1, 0, 0]}})
    with pytest.raises(ConfigError, match="camera_target_in_base_m"):
        SensorGeometry.from_config(cfg)


def test_filter_rejects_a_spike_and_keeps_area_with_hysteresis():
    st = settings(filter_frames=5, area_hysteresis_m=0.05)
    flt = PointAtFilter(IDENTITY, st)
    for k in range(4):
        flt.update(arm_frame([1.2, 0, 0.5], [1.0, 0, 0.3], stamp_s=k * 0.03))
    # one wild frame pointing far to the right
    res = flt.update(arm_frame([1.2, 0, 0.5], [1.0, -0.3, 0.3], stamp_s=0.12))
    assert res.area == "center"
    # A hit just nearer to "left" than to "center" does not switch (hysteresis), a clearly nearer one does.
    st2 = settings(filter_frames=1, area_hysteresis_m=0.05, max_area_distance_m=0.3)
    flt2 = PointAtFilter(IDENTITY, st2)

    def aim(x: float, y: float) -> object:
        wrist = np.array([1.0, 0.0, 0.3])
        d = np.array([x, y, 0.0]) - wrist
        return flt2.update(arm_frame(wrist - 0.25 * d / np.linalg.norm(d), wrist))

    assert aim(0.75, 0.0).area == "center"
    # (0.66, 0.235): 0.252 m from center, 0.223 from left: left is nearer, but by less than 0.05 → "center"
    assert aim(0.66, 0.235).area == "center"
    # (0.64, 0.30): 0.320 from center, 0.155 from left: nearer by 0.165 → "left"
    assert aim(0.64, 0.30).area == "left"
    # (0.69, 0.21): 0.218 from center, 0.256 from left: center nearer by only 0.038 → stays "left"
    assert aim(0.69, 0.21).area == "left"
    assert aim(0.75, 0.0).area == "center"


def test_filter_keeps_result_through_brief_loss_then_forgets():
    st = settings(filter_frames=3)
    flt = PointAtFilter(IDENTITY, st)
    for _ in range(3):
        flt.update(arm_frame([1.2, 0, 0.5], [1.0, 0, 0.3]))
    lost = arm_frame([1.2, 0, 0.5], [1.0, 0, 0.3], visible=0.0)
    for _ in range(3):
        assert flt.update(lost).area == "center"
    assert flt.update(lost).area is None


def test_settings_from_config_reuse_task_areas():
    cfg = CellConfig()
    st = PointAtSettings.from_config(cfg)
    assert set(st.areas) == set(cfg.task.areas)
    np.testing.assert_allclose(st.areas["left"], cfg.task.areas["left"])
    assert st.max_area_distance_m == cfg.gestures.max_area_distance_m


def test_sweeping_arm_does_not_pick_the_areas_it_passes():
    """An arm rising through "center" on its way to "left" reports only "left", once it holds still."""
    flt = PointAtFilter(IDENTITY, settings(filter_frames=5, max_spread_rad=0.1))
    wrist = np.array([1.0, 0.0, 0.3])
    seen = []
    sweep = [(0.95, -0.05), (0.85, 0.0), (0.77, 0.02), (0.72, 0.1), (0.68, 0.2), (0.64, 0.3), (0.61, 0.4)]
    for x, y in sweep + [(0.6, 0.45)] * 8:
        d = np.array([x, y, 0.0]) - wrist
        res = flt.update(arm_frame(wrist - 0.25 * d / np.linalg.norm(d), wrist))
        seen.append(res.area)
        assert res.steady or res.area is None or res.area == "left"
    assert "center" not in seen
    assert seen[-1] == "left"
