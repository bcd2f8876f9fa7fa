"""The per-trajectory table: exact samples, rigorous per-cell bounds, and a cutoff that never changes α."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.config import parse_config
from cellctl.loop import model_from_config
from cellctl.planning.path import JointPath
from cellctl.predictor.table import PathTable, capsule_axis_distances
from cellctl.safety import HumanState, SafetyScaler, SsmParams

SWEEP_A = (2.5416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
SWEEP_B = (3.7416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
ELSEWHERE = (1.2, -1.6, 1.4, -1.0, -1.2, 0.8)  # moves every joint


@pytest.fixture(scope="module")
def setup():
    config = parse_config({})
    model = model_from_config(config)
    path = JointPath.from_waypoints(np.array([SWEEP_A, ELSEWHERE, SWEEP_B]), model.limits)
    table = PathTable(path, model, model.limits, SsmParams.from_config(config.ssm), 0.02)
    return config, model, path, table


def test_axis_distances_bound_every_capsule_point(setup):
    _config, model, _path, _table = setup
    d = capsule_axis_distances(model)
    kin = model.workspace()
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.uniform(-3.0, 3.0, 6)
        caps = kin.capsule_state(q)
        frames = kin.frames(q)  # DH frame i-1 carries joint i's axis (origin on the axis)
        for r, cap in enumerate(model.capsules):
            for j in range(cap.body):
                origin = frames[j][:3, 3]
                for p in (caps.a_m[r], caps.b_m[r]):
                    assert np.linalg.norm(p - origin) <= d[r, j] + 1e-9
    assert (d[0] == 0).all()  # the base column does not move


def test_samples_are_exact_and_bounds_hold_inside_every_cell(setup):
    _config, model, path, table = setup
    table.ensure(0, table.n_cells)
    assert table.bounded and table.points_evaluated == table.n_cells + 1
    kin = model.workspace()
    i = 7
    caps = kin.capsule_state(path.at(table.s_grid[i]).q_rad)
    assert np.array_equal(table.a_m[i], caps.a_m) and np.array_equal(table.b_m[i], caps.b_m)
    rng = np.random.default_rng(5)
    for c in rng.choice(table.n_cells, 40, replace=False):
        s0 = table.s_grid[c]
        caps0 = kin.capsule_state(path.at(s0).q_rad)
        for s in s0 + rng.uniform(0.0, table.h, 4):
            point = path.at(s)
            caps = kin.capsule_state(point.q_rad)
            for r in range(len(model.capsules)):
                for p, p0 in ((caps.a_m[r], caps0.a_m[r]), (caps.b_m[r], caps0.b_m[r])):
                    v = caps.point_jacobian(np.array([r]), p[None])[0] @ point.dq_ds
                    assert np.linalg.norm(v) <= table.w[c, r] + 1e-9  # speed per unit ṡ
                    assert np.linalg.norm(p - p0) <= table.rho[c, r] + 1e-9  # displacement within the cell


def _person(x, y):
    return HumanState.capsules({"torso": ([x, y, 0.1], [x, y, 0.62], 0.2), "head": ([x, y, 0.73], [x, y, 0.82], 0.12)},
                               0.0, velocity_m_s=np.array([[-0.4, 0.1, 0.0], [-0.4, 0.1, 0.0]]))


@pytest.mark.parametrize(("x", "y"), [(1.4, 0.3), (1.9, 0.3), (2.9, 2.5)])
def test_a_free_cell_gives_the_alpha_of_the_joint_rows(setup, x, y):
    config, model, path, table = setup
    human = _person(x, y)
    nobody = HumanState(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 0.0)
    free = table.free_cells(human, 0, table.n_cells)
    scaler = SafetyScaler.from_config(model, config)
    rng = np.random.default_rng(11)
    checked = 0
    for c in np.flatnonzero(free)[:60]:
        s = table.s_grid[c] + rng.uniform(0.0, table.h)
        point = path.at(s)
        for qd in (point.dq_ds, point.dq_ds * rng.uniform(0.0, 1.0), np.zeros(6)):
            scaler.reset()
            full = scaler.scale(point.q_rad, qd, point.dq_ds, human, 0.0)
            scaler.reset()
            joint_only = scaler.scale(point.q_rad, qd, point.dq_ds, nobody, 0.0)
            assert full.alpha == joint_only.alpha
            assert not full.protective_stop
            checked += 1
    if x > 2.5:
        assert free.all()  # far away: the whole path is free
    if x < 1.5:
        assert not free.all()  # close: some cells could bind
    assert checked or x < 1.5


def test_cutoff_is_off_when_a_sample_breaks_the_limits_it_assumes(setup):
    _config, model, path, _table = setup
    slow = model.limits.__class__(model.limits.q_min_rad, model.limits.q_max_rad, model.limits.qd_max_rad_s * 0.5,
                                  model.limits.qdd_max_rad_s2, model.limits.qddd_max_rad_s3)
    table = PathTable(path, model, slow, SsmParams(), 0.05)
    assert not table.free_cells(_person(2.9, 2.9), 0, table.n_cells).any()
    assert not table.bounded
