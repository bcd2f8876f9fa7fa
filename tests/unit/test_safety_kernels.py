"""The compiled safety kernels against the numpy reference: same α, same verdicts, same separations.

Every scene runs through two scalers that differ only in the engine (``numba`` vs ``numpy``); both
keep their own protective-stop latch, so sequences of scenes check the latch logic too.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import numpy as np
import pytest

from cellctl.kinematics import CapsuleState, build_ur10e
from cellctl.safety import HumanRules, HumanState, SafetyScaler, SsmParams, check_human
from cellctl.safety.geometry import HumanSide, pair_core

kernels = pytest.importorskip("cellctl.safety.kernels")

RULES = HumanRules()
NOW = 5.0
PARAM_SETS = {
    "default": SsmParams(),
    "no_human_speed": SsmParams(v_human_m_s=0.0, t_react_s=0.0),  # a·t_r + v_h = 0: the general bound
    "inside_branch": SsmParams(v_human_m_s=0.1, t_react_s=0.05, c_intrusion_m=0.3),  # k0 < 0: radicand may be < 0
    "no_margins": SsmParams(v_human_m_s=0.0, t_react_s=0.0, c_intrusion_m=0.0, z_human_m=0.0, z_robot_m=0.0),
}


@pytest.fixture(scope="module")
def model():
    return build_ur10e()


def random_human(rng: np.random.Generator, caps: CapsuleState, stamp: float = NOW) -> HumanState:
    """0–10 parts, most of them near a random robot capsule (inside, at and beyond the protective distance)."""
    n = int(rng.choice([0, 1, 2, 3, 5, 10], p=[0.04, 0.2, 0.2, 0.2, 0.16, 0.2]))
    a, b, r = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
    for i in range(n):
        k = int(rng.integers(caps.a_m.shape[0]))
        p = caps.a_m[k] + rng.uniform(0, 1) * (caps.b_m[k] - caps.a_m[k])
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        r[i] = rng.uniform(0.0, 0.2) if rng.uniform() < 0.9 else 0.0
        gap = rng.choice([rng.uniform(-0.05, 0.0), rng.uniform(0.0, 0.6), rng.uniform(0.6, 2.0)], p=[0.1, 0.6, 0.3])
        a[i] = p + u * (caps.radius_m[k] + r[i] + gap)
        b[i] = a[i] if rng.uniform() < 0.4 else a[i] + rng.normal(size=3) * rng.uniform(0.0, 0.3)
    if n >= 2 and rng.uniform() < 0.2:  # a duplicated part (two keypoints at one place): exact ties between rows
        a[-1], b[-1], r[-1] = a[0], b[0], r[0]
    a, b = np.clip(a, -2.9, 2.9), np.clip(b, -2.9, 2.9)
    a[:, 2], b[:, 2] = np.clip(a[:, 2], -0.45, 2.4), np.clip(b[:, 2], -0.45, 2.4)
    velocity = rng.normal(size=(n, 3)) * 1.5 if rng.uniform() < 0.3 else None
    names = tuple(f"p{i}" for i in range(n)) if rng.uniform() < 0.5 else ()
    return HumanState(a, b, r, stamp, velocity, names)


def random_motion(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Path velocity d (sometimes with still joints, sometimes all still) and measured q̇."""
    d = rng.normal(size=6) * rng.choice([0.05, 0.3, 1.0, 3.0])
    d[rng.uniform(size=6) < 0.15] = 0.0
    if rng.uniform() < 0.03:
        d[:] = 0.0
    kind = rng.uniform()
    if kind < 0.4:
        qd = d * rng.uniform(0.0, 1.0)  # on the path
    elif kind < 0.6:
        qd = d * rng.uniform(0.0, 1.0) + rng.normal(size=6) * 0.005  # on the path, within one period's accel
    elif kind < 0.8:
        qd = np.zeros(6)
    else:
        qd = rng.normal(size=6)
    return qd, d


def assert_same(got, ref, context: str) -> None:
    """The compiled result equals the reference: α to 1e-9, the verdicts exactly, the reported pair."""
    assert abs(got.alpha - ref.alpha) <= 1e-9, context
    assert (got.limited_by, got.feasible, got.accel_overridden, got.protective_stop) == \
        (ref.limited_by, ref.feasible, ref.accel_overridden, ref.protective_stop), context
    assert got.reason == ref.reason, context
    if math.isinf(ref.min_separation_m) or math.isnan(ref.min_separation_m):
        assert got.min_separation_m == ref.min_separation_m or (math.isnan(got.min_separation_m)
                                                              and math.isnan(ref.min_separation_m)), context
    else:
        assert abs(got.min_separation_m - ref.min_separation_m) <= 1e-9, context
    assert got.v_lim_m_s == pytest.approx(ref.v_lim_m_s, abs=1e-9), context
    assert got.v_approach_m_s == pytest.approx(ref.v_approach_m_s, abs=1e-9), context
    # The reported pair: the same (exact ties go to the first pair, as numpy's argmin), unless two pairs tie only
    # to rounding: wrist1 and wrist2 share an end point and a radius, so a human point beyond it is equally near.
    if (got.robot_part, got.human_part) != (ref.robot_part, ref.human_part):
        assert got.human_part == ref.human_part and {got.robot_part, ref.robot_part} == {"wrist1", "wrist2"}, context


@pytest.mark.parametrize("params_name", list(PARAM_SETS))
def test_kernel_matches_the_numpy_reference_on_random_scenes(model, params_name):
    params = PARAM_SETS[params_name]
    fast = SafetyScaler(model, params, RULES, engine="numba")
    ref = SafetyScaler(model, params, RULES, engine="numpy")
    assert (fast.engine, ref.engine) == ("numba", "numpy")
    rng = np.random.default_rng(zlib.crc32(params_name.encode()))
    kin = model.workspace()
    n = 1200 if params_name == "default" else 300
    kinds, reasons = set(), set()
    human = None
    for i in range(n):
        q = rng.uniform(-math.pi, math.pi, 6)
        qd, d = random_motion(rng)
        if human is None or rng.uniform() < 0.7:  # sometimes the same person for several steps (latch, cache)
            human = random_human(rng, kin.capsule_state(q))
        if rng.uniform() < 0.1:
            fast.reset()
            ref.reset()
        got, want = fast.scale(q, qd, d, human, NOW), ref.scale(q, qd, d, human, NOW)
        context = f"{params_name} scene {i}: q={q.tolist()} d={d.tolist()} qd={qd.tolist()}\n{got}\n{want}"
        assert_same(got, want, context)
        assert fast.latched == ref.latched, context
        kinds.add(want.limited_by)
        reasons.add(want.reason.split(":")[0].split(" until")[0])
    if params_name == "default":
        assert {"none", "ssm", "velocity", "acceleration", "protective_stop"} <= kinds
        assert {"protective stop", "protective stop latched", "infeasible", "full speed"} <= reasons


def test_kernel_matches_on_capsule_states_incl_stacked_batches(model):
    """``scale_capsules`` (the predictor's batch certificates): any capsule count, given Jacobians."""
    fast = SafetyScaler(model, SsmParams(), RULES, engine="numba")
    ref = SafetyScaler(model, SsmParams(), RULES, engine="numpy")
    rng = np.random.default_rng(7)
    kin = model.workspace()
    for i in range(300):
        k = int(rng.integers(1, 4))
        states = [kin.capsule_state(rng.uniform(-3, 3, 6)) for _ in range(k)]
        caps = CapsuleState(np.concatenate([c.a_m for c in states]), np.concatenate([c.b_m for c in states]),
                            np.concatenate([c.radius_m for c in states]), np.concatenate([c.jv for c in states]),
                            np.concatenate([c.jw for c in states]))
        qd, d = random_motion(rng)
        human = random_human(rng, states[-1])
        fast.reset()
        ref.reset()
        got, want = fast.scale_capsules(caps, qd, d, human, NOW), ref.scale_capsules(caps, qd, d, human, NOW)
        assert_same(got, want, f"batch {i} of {k}")
        if want.robot_part:
            assert want.robot_part in model.capsule_names  # a stacked copy is named after its capsule


def test_fk_kernel_matches_pinocchio(model):
    """Capsule end points and body motion (jv·d, jw·d) of the kernel's FK against Kinematics, 1000 configurations."""
    from cellctl.safety.scaling import _serial_rz_chain

    jp_rot, jp_pos = _serial_rz_chain(model)
    kin = model.workspace()
    body = np.array([c.body for c in model.capsules], dtype=np.int64)
    a_local = np.array([c.a_local_m for c in model.capsules])
    b_local = np.array([c.b_local_m for c in model.capsules])
    n = len(body)
    a, b, vo, w = (np.zeros((n, 3)) for _ in range(4))
    rng = np.random.default_rng(3)
    for q in rng.uniform(model.limits.q_min_rad, model.limits.q_max_rad, (1000, 6)):
        d = rng.normal(size=6)
        kernels.fk_capsules(q, d, jp_rot, jp_pos, body, a_local, b_local, a, b, vo, w)
        caps = kin.capsule_state(q)
        np.testing.assert_allclose(a, caps.a_m, atol=1e-12)
        np.testing.assert_allclose(b, caps.b_m, atol=1e-12)
        np.testing.assert_allclose(vo, caps.jv @ d, atol=1e-12)
        np.testing.assert_allclose(w, caps.jw @ d, atol=1e-12)


def test_pair_rows_kernel_matches_the_reference_geometry(model):
    """Closest points, separations and rows of the pair kernel against pair_core and the scaler's numpy rows."""
    ref = SafetyScaler(model, SsmParams(), RULES, engine="numpy")
    fast = SafetyScaler(model, SsmParams(), RULES, engine="numba")
    rng = np.random.default_rng(11)
    kin = model.workspace()
    for _ in range(300):
        q = rng.uniform(-3, 3, 6)
        d = rng.normal(size=6)
        caps = kin.capsule_state(q)
        human = random_human(rng, caps)
        if human.n_parts == 0:
            continue
        rows = ref.pair_rows(q, d, human)
        lam, _, _, _, _, dist = pair_core(caps.a_m, caps.b_m, HumanSide(human.a_m, human.b_m, human.radius_m))
        n = rows.separation_m.size
        sep, gap, lam_k, approach, v_lim = (np.zeros(n) for _ in range(5))
        table = kernels.human_table(human.a_m, human.b_m, human.radius_m, human.velocity_m_s)
        prm = fast._k_model[kernels.M_PRM:kernels.M_PRM + kernels.N_PARAMS].copy()
        kernels.pair_rows(caps.a_m, caps.b_m, np.array(caps.radius_m), np.full(len(caps.radius_m), -1.0),
                          caps.jv @ d, caps.jw @ d, table, human.velocity_m_s is not None, prm, sep, gap, lam_k,
                          approach, v_lim)
        shape = rows.separation_m.shape
        np.testing.assert_allclose(sep.reshape(shape), rows.separation_m, atol=1e-12)
        np.testing.assert_allclose(gap.reshape(shape), dist - caps.radius_m[:, None] - human.radius_m, atol=1e-12)
        np.testing.assert_allclose(approach.reshape(shape), rows.approach_m_s, atol=1e-10)
        np.testing.assert_allclose(v_lim.reshape(shape), rows.v_lim_m_s, atol=1e-10)
        np.testing.assert_allclose(lam_k.reshape(shape)[rows.separation_m > 1e-9], lam[rows.separation_m > 1e-9],
                                   atol=1e-9)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_input_errors_and_their_order_match_the_reference(model):
    fast = SafetyScaler(model, SsmParams(), RULES, engine="numba")
    ref = SafetyScaler(model, SsmParams(), RULES, engine="numpy")
    good = np.array([0.0, -1.5, 1.5, -1.5, -1.5, 0.0])
    person = HumanState.from_keypoints([[1.0, 0.2, 0.5]], 0.1, NOW)
    stale = HumanState.from_keypoints([[1.0, 0.2, 0.5]], 0.1, NOW - 1.0)
    bad = np.array([0.0, np.nan, 0.0, 0.0, 0.0, 0.0])
    cases = [
        (bad, good, good, person, NOW),
        (bad, good[:5], good, person, NOW),  # bad q and bad qd shape: the q error comes first
        (good, bad, good, person, NOW),
        (good, good, np.array([np.inf, 0, 0, 0, 0, 0.0]), person, NOW),
        (good, np.full(6, 1e200), good, person, NOW),  # q̇·q̇ overflows: non-finite, as in the reference
        (good, bad, good, stale, NOW),  # non-finite q̇ wins over the stale human
        (good, good, good, stale, NOW),
        (good, good, good, None, NOW),
        (good, good, good, person, math.nan),
        (good[:5], good, good, person, NOW),
        (list(good), list(good * 0.1), tuple(good * 0.1), person, NOW),  # plain sequences are accepted
        (good[::-1].copy()[::-1], np.asarray(good)[::1], good, person, NOW),
    ]
    for i, (q, qd, d, human, now) in enumerate(cases):
        assert_same(fast.scale(q, qd, d, human, now), ref.scale(q, qd, d, human, now), f"case {i}")


def test_malformed_capsule_state_is_an_error_not_a_crash(model):
    fast = SafetyScaler(model, SsmParams(), RULES, engine="numba")
    caps = model.workspace().capsule_state(np.zeros(6))
    person = HumanState.from_keypoints([[1.0, 0.2, 0.5]], 0.1, NOW)
    bad = dataclasses.replace(caps, jv=caps.jv[:, :, :5])
    res = fast.scale_capsules(bad, np.zeros(6), np.ones(6), person, NOW)
    assert res.alpha == 0.0 and res.limited_by == "solver_error" and "malformed capsule state" in res.reason


def test_one_compiled_signature_whatever_the_inputs(model):
    """Read-only, non-contiguous or list inputs never make numba compile a new specialization mid-loop."""
    fast = SafetyScaler(model, SsmParams(), RULES, engine="numba")
    n_sig = len(kernels.evaluate.signatures)
    q = np.zeros((2, 6))[:, 0].repeat(3)  # a fresh array
    ro = np.array([0.1, -1.4, 1.4, -1.5, -1.5, 0.2])
    ro.flags.writeable = False
    strided = np.zeros(12)[::2]
    person = HumanState.from_keypoints([[1.0, 0.2, 0.5]], 0.1, NOW, velocity_m_s=[[0.1, 0.0, 0.0]])
    for args in ((q, ro, ro), (ro, strided, strided), (list(ro), ro, strided)):
        fast.scale(*args, person, NOW)
    caps = model.workspace().capsule_state(ro)
    fast.scale_capsules(caps, ro, strided, person, NOW)
    assert len(kernels.evaluate.signatures) == n_sig <= 1


def test_engines_and_fallbacks(model):
    assert SafetyScaler(model, SsmParams(), RULES).engine == "numba"  # the default where numba imports
    assert SafetyScaler(model, SsmParams(), RULES, engine="numpy").engine == "numpy"
    assert SafetyScaler(model, SsmParams(), RULES, solver="piqp").engine == "numpy"  # PIQP runs on the numpy rows
    with pytest.raises(ValueError, match="engine"):
        SafetyScaler(model, SsmParams(), RULES, engine="cuda")
    fresh = SafetyScaler(model, SsmParams(), RULES)
    assert not fresh.latched  # the warm-up leaves no trace
    from cellctl.config import ConfigError, parse_config

    assert SafetyScaler.from_config(model, parse_config({"ssm": {"engine": "numpy"}})).engine == "numpy"
    assert SafetyScaler.from_config(model, parse_config({})).engine == "numba"
    with pytest.raises(ConfigError, match="engine"):
        parse_config({"ssm": {"engine": "fortran"}})


def test_non_serial_model_is_detected():
    import pinocchio as pin

    from cellctl.safety.scaling import _serial_rz_chain

    model = build_ur10e()
    assert _serial_rz_chain(model) is not None
    other = pin.Model()
    other.addJoint(0, pin.JointModelRX(), pin.SE3.Identity(), "j1")
    assert _serial_rz_chain(dataclasses.replace(model, pin_model=other)) is None


def test_fast_human_check_never_accepts_invalid_data():
    """check_human's few-call fast path accepts only finite data with radii ≥ 0 inside the box (own oracle)."""
    from cellctl.safety.human import _plainly_valid

    rng = np.random.default_rng(21)
    wide = HumanRules(workspace_min_m=(-np.inf, -3.0, -0.5), workspace_max_m=(np.inf, 3.0, 2.5))
    accepted = rejected = 0
    for i in range(3000):
        n = int(rng.integers(1, 6))
        a = rng.uniform([-3.1, -3.1, -0.6], [3.1, 3.1, 2.6], (n, 3))
        b = a + rng.normal(size=(n, 3)) * 0.05
        r = rng.uniform(-0.02, 0.3, n)
        v = rng.normal(size=(n, 3)) if rng.uniform() < 0.5 else None
        for arr in (a, b, r) + ((v,) if v is not None else ()):
            if rng.uniform() < 0.05:
                arr.flat[int(rng.integers(arr.size))] = rng.choice([np.nan, np.inf, -np.inf])
        rules = wide if i % 3 == 0 else RULES
        lo, hi = np.asarray(rules.workspace_min_m), np.asarray(rules.workspace_max_m)
        finite = np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(r).all()
        inside = ((a >= lo) & (a <= hi) & (b >= lo) & (b <= hi)).all()
        truly_valid = finite and (r >= 0).all() and (v is None or np.isfinite(v).all()) and inside
        fast = _plainly_valid(a, b, r, v, rules)
        assert not fast or truly_valid, (a, b, r, v, rules)
        assert fast or not truly_valid  # and every valid state takes the fast path
        accepted += fast
        rejected += not truly_valid
        if truly_valid:
            assert check_human(HumanState(a, b, r, NOW, v), NOW, rules) is None
    assert accepted > 300 and rejected > 300


def test_the_compiled_engine_imports_neither_torch_nor_the_web_stack():
    import subprocess
    import sys

    code = (
        "import sys; from cellctl.kinematics import build_ur10e; from cellctl.safety import HumanRules, SafetyScaler,"
        " SsmParams; s = SafetyScaler(build_ur10e(), SsmParams(), HumanRules()); "
        "print(s.engine, [m for m in ('torch', 'fastapi', 'uvicorn', 'starlette') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240, check=True)
    assert out.stdout.strip() == "numba []", out.stdout + out.stderr
