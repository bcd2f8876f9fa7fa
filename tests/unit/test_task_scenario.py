"""The scenario from [task]: validation, the IK poses of bins and areas, the bin inventory."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.config import CellConfig, ConfigError, parse_config
from cellctl.loop import model_from_config
from cellctl.task.poses import IkError, compute_poses, solve_ik
from cellctl.task.scenario import BinInventory, Scenario

CONFIG = CellConfig()
MODEL = model_from_config(CONFIG)


def test_every_pose_puts_the_tool_tip_over_its_point_pointing_down():
    poses = compute_poses(MODEL, CONFIG)
    kin = MODEL.workspace()
    tool = CONFIG.capsules.tool_length_m
    for name, xyz in {**CONFIG.task.areas, **CONFIG.task.bins}.items():
        task = CONFIG.task
        for q, height in ((poses.above(name), task.approach_height_m), (poses.at(name), task.place_height_m)):
            pose = kin.tcp_pose(q)
            np.testing.assert_allclose(pose[:3, 3], np.array(xyz) + [0, 0, height + tool], atol=1e-3)
            np.testing.assert_allclose(pose[:3, 2], [0, 0, -1], atol=2e-3)
            assert (q >= MODEL.limits.q_min_rad).all() and (q <= MODEL.limits.q_max_rad).all()
    # neighbouring points of the work area get neighbouring base angles (no turn the long way round)
    bases = [poses.above(n)[0] for n in ("bin_b", "right", "center", "left", "bin_a")]
    assert all(np.diff(bases) > 0) and bases[-1] - bases[0] < np.pi + 0.2


def test_an_unreachable_area_names_its_key():
    cfg = parse_config({"task": {"areas": {"left": [0.6, 0.45, 0.0], "moon": [3.0, 0.0, 0.0]}}})
    with pytest.raises(ConfigError) as err:
        compute_poses(MODEL, cfg)
    assert err.value.key.startswith("task.poses_rad.moon")


def test_given_poses_replace_the_computed_ones_and_bad_ones_are_refused():
    q = [2.9, -1.4, 1.9, -2.1, -1.57, 0.0]
    poses = compute_poses(MODEL, parse_config({"task": {"poses_rad": {"left.above": q}}}))
    np.testing.assert_allclose(poses.above("left"), q)
    with pytest.raises(ConfigError, match="6 finite"):
        compute_poses(MODEL, parse_config({"task": {"poses_rad": {"left.above": [1.0, 2.0]}}}))
    with pytest.raises(ConfigError, match="expected '<bin or area>.above'"):
        compute_poses(MODEL, parse_config({"task": {"poses_rad": {"nowhere.above": q}}}))


def test_ik_out_of_reach_raises():
    with pytest.raises(IkError, match="out of reach"):
        solve_ik(MODEL, [2.5, 0.0, 0.2], np.asarray(CONFIG.loop.poses_rad["home"]), max_iterations=50)


@pytest.mark.parametrize("task, key", [
    ({"sequence": ["gizmo"]}, "task.sequence[0]"),
    ({"parts": {"base_plate": "bin_z"}, "sequence": ["base_plate"]}, "task.parts.base_plate"),
    ({"sequence": []}, "task.sequence"),
    ({"areas": {}}, "task.areas"),
    ({"bins": {"left": [0.0, 0.8, 0.0]}, "parts": {"p": "left"}, "sequence": ["p"]}, "task.bins.left"),
])  # fmt: skip
def test_scenario_errors_name_the_key(task, key):
    with pytest.raises(ConfigError) as err:
        Scenario.from_config(parse_config({"task": task}))
    assert err.value.key == key


def test_inventory_takes_refills_and_tracks_the_table():
    scenario = Scenario.from_config(CONFIG)
    inv = BinInventory.full(scenario)
    step = scenario.steps[0]
    assert inv.take(step.bin, step.part)
    assert not inv.take(step.bin, step.part)  # one of each in the default sequence
    inv.refill(step.bin, step.part)
    assert inv.count(step.bin, step.part) == 1
    inv.placed(step.part, "left", 3.0)
    assert inv.pick_up("left") == step.part and inv.pick_up("left") is None
