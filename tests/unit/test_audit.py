"""``cellctl audit``: its own geometry and bound, a recorded intrusion that passes, doctored ones that fail."""

from __future__ import annotations

import ast
import importlib.util
import json

import numpy as np
import pytest

from cellctl import audit
from cellctl.cli import main as cli_main
from cellctl.kinematics import build_ur10e
from cellctl.testing.scenes import record_intrusion

BACKEND = "sim" if importlib.util.find_spec("sim_backend.inprocess") else "double"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("audit") / "intrusion.npz"
    record_intrusion(path, backend=BACKEND)
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    return path, arrays


def _save(path, arrays) -> str:
    np.savez(path, **arrays)
    return str(path)


# ---------------------------------------------------------------------------- its own maths
def test_own_dh_forward_kinematics_matches_the_model():
    model = build_ur10e()
    kin = model.workspace()
    meta_dh = {"a_m": [0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0], "d_m": [0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655],
               "alpha_rad": [np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]}
    rng = np.random.default_rng(4)
    q = rng.uniform(-3, 3, size=(20, 6))
    frames, bodies = audit.dh_frames(q, meta_dh)
    for i in range(len(q)):
        np.testing.assert_allclose(frames[i], kin.frames(q[i]), atol=1e-12)
        caps = kin.capsule_state(q[i])
        for c, cap in enumerate(model.capsules):
            a = bodies[i, cap.body] @ np.append(cap.a_local_m, 1.0)
            np.testing.assert_allclose(a[:3], caps.a_m[c], atol=1e-12)
    np.testing.assert_allclose(frames[0, 6][:3, 3], kin.tcp_pose(q[0])[:3, 3], atol=1e-12)  # no tool offset
    zero, _ = audit.dh_frames(np.zeros((1, 6)), meta_dh)
    np.testing.assert_allclose(zero[0, 6][:3, 3], [-1.18425, -0.2907, 0.06085], atol=1e-9)  # safety.md §5.3


def _brute_force_distance(p1, q1, p2, q2, n=401):
    s = np.linspace(0, 1, n)
    a = p1 + s[:, None] * (q1 - p1)
    b = p2 + s[:, None] * (q2 - p2)
    return np.linalg.norm(a[:, None] - b[None], axis=-1).min()


def test_own_segment_distance_against_brute_force():
    rng = np.random.default_rng(7)
    cases = [rng.normal(size=(4, 3)) for _ in range(30)]
    cases += [np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)]  # parallel
    cases += [np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]], float)]  # collinear, apart
    cases += [np.array([[0, 0, 0], [0, 0, 0], [1, 1, 1], [2, 2, 2]], float)]  # a point
    cases += [np.array([[0.5, 0.5, 0.5]] * 4, float)]  # two equal points
    for p1, q1, p2, q2 in cases:
        s, t = audit.closest_segment_points(p1, q1, p2, q2)
        d = np.linalg.norm(p1 + s * (q1 - p1) - (p2 + t * (q2 - p2)))
        assert 0 <= s <= 1 and 0 <= t <= 1
        brute = _brute_force_distance(p1, q1, p2, q2)
        assert brute - 5e-3 <= d <= brute + 1e-12


@pytest.mark.parametrize(
    ("a", "t_r", "v_h", "d_prime", "expected"),
    [
        (2.5, 0.10, 0.0, 0.1, 0.5000), (2.5, 0.10, 1.6, 0.5, 0.4133), (2.5, 0.15, 1.6, 1.0, 0.8000),
        (5.0, 0.10, 1.6, 1.5, 2.1202), (5.0, 0.15, 2.0, 0.1, -0.3915), (2.5, 0.10, 1.6, 0.16, 0.0),
        (2.5, 0.10, 1.6, 0.0, -0.2306),
    ],
)  # fmt: skip
def test_own_speed_bound_matches_the_reference_table(a, t_r, v_h, d_prime, expected):
    assert float(audit.iso_speed_bound(np.array(d_prime), np.array(v_h), a, t_r)) == pytest.approx(expected, abs=1e-4)


def test_a_negative_radicand_allows_nothing():
    assert audit.iso_speed_bound(np.array(-0.6), np.array(1.6), 2.5, 0.1) == -np.inf


def test_the_audit_does_not_import_the_safety_layer_or_the_model():
    tree = ast.parse(open(audit.__file__).read())
    imported = {a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names}
    imported |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert not {m for m in imported if m.startswith(("cellctl", "pinocchio"))}, imported


# ---------------------------------------------------------------------------- recorded traces
def test_a_recorded_intrusion_passes(recorded, capsys):
    path, arrays = recorded
    report = audit.audit_trace(path)
    assert report.passed, audit.format_report(report)
    assert report.checked_ticks == len(arrays["t_wall"])
    assert report.min_separation_m < 1.0  # the person did come close
    assert np.nanmin(arrays["alpha"]) < 0.5  # and the arm did slow down for it
    assert report.tcp_check_m < 1e-6
    # the loop's own separation figure agrees with the audit's independent one
    assert report.min_separation_m == pytest.approx(np.nanmin(arrays["min_separation_m"]), abs=1e-9)
    assert report.timing["period_p50_us"] > 0 and "overruns" in report.timing
    assert cli_main(["audit", str(path)]) == 0
    out = capsys.readouterr().out
    assert "verdict: PASS" in out and "worst margin" in out and "period p50" in out


def _near_window(arrays) -> np.ndarray:
    """Ticks where the arm moves towards the person while close (from the loop's own figures)."""
    return (arrays["min_separation_m"] < 0.9) & (arrays["v_approach_m_s"] > 0.02)


def test_a_trace_doctored_to_speed_up_near_the_person_fails(recorded, tmp_path, capsys):
    _, arrays = recorded
    window = _near_window(arrays)
    assert window.sum() > 50
    doctored = dict(arrays)
    q = arrays["q"].copy()
    steps = np.diff(q, axis=0)
    steps[window[:-1]] *= 3.0  # three times faster near the person, same path
    doctored["q"] = np.concatenate([q[:1], q[0] + np.cumsum(steps, axis=0)])
    doctored["qd_cmd"] = np.where(window[:, None], arrays["qd_cmd"] * 3.0, arrays["qd_cmd"])
    path = _save(tmp_path / "doctored.npz", doctored)
    report = audit.audit_trace(path)
    assert not report.passed
    kinds = {f.kind for f in report.violations}
    assert kinds == {"executed", "commanded"}
    first = {kind: min(f.index for f in report.violations if f.kind == kind) for kind in kinds}
    assert all(window[i] for i in first.values())  # it starts where the arm was sped up
    assert report.worst_margin_m_s < -0.05
    assert cli_main(["audit", path]) == 1
    assert "verdict: FAIL" in capsys.readouterr().out
    assert cli_main(["audit", path, "--json"]) == 1
    body = json.loads(capsys.readouterr().out)
    assert body["passed"] is False and len(body["violations"]) == len(report.violations)


def test_only_the_commanded_speed_doctored_fails_too(recorded, tmp_path):
    _, arrays = recorded
    doctored = dict(arrays, qd_cmd=np.where(_near_window(arrays)[:, None], arrays["qd_cmd"] * 3.0, arrays["qd_cmd"]))
    report = audit.audit_trace(_save(tmp_path / "cmd.npz", doctored))
    assert {f.kind for f in report.violations} == {"commanded"}


def test_moving_on_invalid_human_data_fails(recorded, tmp_path):
    _, arrays = recorded
    valid = arrays["human_valid"].copy()
    moving = np.flatnonzero(arrays["alpha"] > 0.5)[:5]
    valid[moving] = False
    report = audit.audit_trace(_save(tmp_path / "invalid.npz", dict(arrays, human_valid=valid)))
    assert [f.index for f in report.violations if f.kind == "invalid_human"] == list(moving)


def test_a_short_overspeed_with_a_compliant_command_is_braking_lag(recorded, tmp_path):
    _, arrays = recorded
    i = int(np.flatnonzero(_near_window(arrays))[10])
    q = arrays["q"].copy()
    q[i + 1 :] += 1.5 * (q[i + 1] - q[i])  # one step 2.5× as long, the command untouched
    report = audit.audit_trace(_save(tmp_path / "lag.npz", dict(arrays, q=q)))
    assert report.passed and any(f.index == i for f in report.lag)


def test_unreadable_input_exits_2(tmp_path, capsys):
    bad = tmp_path / "x.npz"
    bad.write_text("nope")
    assert cli_main(["audit", str(bad)]) == 2
    assert "not a readable .npz" in capsys.readouterr().err
    np.savez(tmp_path / "partial.npz", q=np.zeros((2, 6)))
    assert cli_main(["audit", str(tmp_path / "partial.npz")]) == 2
    assert "missing entries" in capsys.readouterr().err
    assert cli_main(["audit", str(tmp_path / "nothere.npz")]) == 2
