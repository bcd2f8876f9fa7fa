"""The safety trace: every tick recorded outside the loop, in the documented arrays."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cellctl.config import CellConfig
from cellctl.kinematics import build_ur10e
from cellctl.loop import model_from_config
from cellctl.telemetry import TelemetryWriter, create_telemetry
from cellctl.testing.scenes import record_intrusion
from cellctl.trace import TraceWriter, build_meta, load_trace, pose_matrix, rotation_vector


@pytest.fixture(scope="module")
def intrusion(tmp_path_factory):
    path = tmp_path_factory.mktemp("trace") / "intrusion.npz"
    summary = record_intrusion(path, backend="double")
    arrays, meta = load_trace(path)
    return path, summary, arrays, meta


def test_every_tick_is_recorded_once(intrusion):
    path, summary, arrays, meta = intrusion
    n = summary.ticks
    assert n > 1500 and summary.lost_ticks == 0 and summary.gaps == 0
    np.testing.assert_array_equal(arrays["tick"], np.arange(n))
    assert meta["ticks"] == n and meta["lost_ticks"] == 0
    assert not path.with_name(path.name + ".tmp").exists()
    assert not path.with_name(path.name + ".rows.tmp").exists()


def test_the_documented_fields_and_shapes(intrusion):
    _, summary, a, _ = intrusion
    n = summary.ticks
    for name in ("t_wall", "t_robot", "alpha", "s", "human_valid", "period_s", "compute_s"):
        assert a[name].shape == (n,), name
    for name in ("q", "qd", "qd_cmd"):
        assert a[name].shape == (n, 6), name
    assert a["tcp_pose_in_base"].shape == (n, 4, 4)
    k = a["human_radii"].shape[0]
    assert k == 2  # torso and forearm
    assert a["human_points"].shape == (n, k, 3) and a["human_points_b"].shape == (n, k, 3)
    assert a["human_valid"].dtype == bool and a["human_valid"].all()
    np.testing.assert_allclose(a["human_radii"], [0.2, 0.06])
    assert (np.diff(a["t_wall"]) > 0).all() and (np.diff(a["t_robot"]) > 0).all()
    assert a["alpha"].min() >= 0.0 and a["alpha"].max() <= 1.0
    names = list(a["limited_by_names"])
    assert "ssm" in names  # the intrusion did slow the arm
    assert (a["human_points"][:, 0, 2] == -0.4).all() and (a["human_points_b"][:, 0, 2] == 0.5).all()  # both ends


def test_the_qd_cmd_column_is_what_was_sent(intrusion):
    _, _, a, _ = intrusion
    ticks_moving = np.abs(a["qd_cmd"]).max(axis=1) > 0
    assert ticks_moving.sum() > 1000
    # The double applies the command with its acceleration limit: measured velocity follows the command.
    np.testing.assert_allclose(a["qd"][1:][ticks_moving[:-1]], a["qd_cmd"][:-1][ticks_moving[:-1]], atol=0.02)


def test_meta_carries_what_an_auditor_needs(intrusion):
    _, _, arrays, meta = intrusion
    config = CellConfig()
    assert meta["format"] == "cellctl-trace" and meta["format_version"] == 1
    assert meta["config_sha256"] == config.digest()
    assert meta["software"]["cellctl"]
    ssm = meta["ssm"]
    assert ssm["v_human_m_s"] == 1.6 and ssm["t_react_s"] == 0.15 and ssm["a_brake_m_s2"] == 2.5
    caps = meta["robot"]["capsules"]
    assert [c["name"] for c in caps] == list(model_from_config(config).capsule_names)
    assert meta["robot"]["tool_offset_xyz_m"] == [0.0, 0.0, 0.0]
    assert len(meta["robot"]["dh"]["a_m"]) == 6
    assert str(arrays["tcp_pose_source"]) == "robot"


def test_tcp_pose_falls_back_to_forward_kinematics(tmp_path):
    handle = create_telemetry(slots=64, kmax=1)
    try:
        writer = TelemetryWriter(handle)
        config = CellConfig()
        model = build_ur10e()
        trace = TraceWriter(handle, tmp_path / "fk.npz", build_meta(config, model), model=model)
        q = np.array([0.3, -1.0, 1.1, -1.5, -1.6, 0.2])
        for k in range(5):
            writer.row[writer.layout.index["tick"]] = k
            writer.row[writer.layout.slices["q"]] = q
            writer.row[writer.layout.slices["tcp_pose"]] = np.nan
            writer.push()
        trace.close()
        arrays, _ = load_trace(tmp_path / "fk.npz")
        np.testing.assert_allclose(arrays["tcp_pose_in_base"][0], model.workspace().tcp_pose(q), atol=1e-12)
        assert str(arrays["tcp_pose_source"]) == "fk"
        assert arrays["human_points"].shape == (5, 0, 3)
    finally:
        handle.block.unlink()


@pytest.mark.parametrize("angle", [0.0, 1e-10, 0.3, 2.0, math.pi - 1e-8, math.pi])
def test_rotation_vector_round_trip(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    pose = pose_matrix(np.concatenate([[0.1, 0.2, 0.3], axis * angle]))
    back = pose_matrix(np.concatenate([[0.1, 0.2, 0.3], rotation_vector(pose[:3, :3])]))
    np.testing.assert_allclose(back, pose, atol=1e-7)


def test_a_broken_trace_file_is_named(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable .npz trace"):
        load_trace(bad)
    np.savez(tmp_path / "nometa.npz", q=np.zeros((1, 6)))
    with pytest.raises(ValueError, match="no 'meta' entry"):
        load_trace(tmp_path / "nometa.npz")
    np.savez(tmp_path / "other.npz", meta=np.array(json.dumps({"format": "x"})))
    with pytest.raises(ValueError, match="expected 'cellctl-trace'"):
        load_trace(tmp_path / "other.npz")
