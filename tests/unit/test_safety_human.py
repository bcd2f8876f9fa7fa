"""The human-data validity rule: missing, stale, non-finite, out of workspace, malformed ⇒ invalid."""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.config import HumanConfig
from cellctl.safety.human import HumanRules, HumanState, check_human

RULES = HumanRules(max_age_s=0.1, workspace_min_m=(-3.0, -3.0, -0.5), workspace_max_m=(3.0, 3.0, 2.5))


def person(stamp_s=10.0, **overrides) -> HumanState:
    parts = {
        "torso": ((1.0, 0.0, 0.9), (1.0, 0.0, 1.4), 0.2),
        "head": ((1.0, 0.0, 1.6), (1.0, 0.0, 1.6), 0.12),
    }
    state = HumanState.capsules(parts, stamp_s)
    if overrides:
        fields = {"a_m": state.a_m, "b_m": state.b_m, "radius_m": state.radius_m, "stamp_s": stamp_s,
                  "velocity_m_s": None, "names": state.names}
        fields.update(overrides)
        state = HumanState(**fields)
    return state


def test_valid_fresh_state():
    assert check_human(person(), 10.05, RULES) is None
    assert check_human(person(), 10.1, RULES) is None  # exactly max_age old is still valid


@pytest.mark.parametrize(
    ("state", "now", "words"),
    [
        (None, 10.0, "missing"),
        (person(), 10.1001, "stale"),
        (person(), 20.0, "stale"),
        (person(), 9.8, "future"),
        (person(stamp_s=float("nan")), 10.0, "non-finite timestamp"),
        (person(), float("nan"), "non-finite"),
        (person(a_m=[[1.0, np.nan, 0.9], [1.0, 0.0, 1.6]]), 10.0, "non-finite"),
        (person(radius_m=[0.2, np.inf]), 10.0, "non-finite"),
        (person(velocity_m_s=[[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]), 10.0, "non-finite"),
        (person(a_m=[[1.0, 0.0, 0.9], [1.0, 0.0, 3.0]], b_m=[[1.0, 0.0, 1.4], [1.0, 0.0, 1.6]]), 10.0, "workspace"),
        (person(b_m=[[4.0, 0.0, 1.4], [1.0, 0.0, 1.6]]), 10.0, "workspace"),
        (person(a_m=[[1.0, 0.0], [1.0, 0.0]], b_m=[[1.0, 0.0], [1.0, 0.0]]), 10.0, "bad shapes"),
        (person(b_m=[[1.0, 0.0, 1.4]]), 10.0, "bad shapes"),
        (person(radius_m=[0.2]), 10.0, "bad shapes"),
        (person(velocity_m_s=[[0.0, 0.0, 0.0]]), 10.0, "bad shapes"),
        (person(names=("torso",)), 10.0, "bad shapes"),
        (person(radius_m=[0.2, -0.1]), 10.0, "negative"),
    ],
)
def test_invalid_states_name_the_reason(state, now, words):
    reason = check_human(state, now, RULES)
    assert reason is not None and words in reason


def test_nobody_tracked_is_valid_but_still_ages():
    empty = HumanState(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), 5.0)
    assert empty.n_parts == 0
    assert check_human(empty, 5.05, RULES) is None
    assert "stale" in check_human(empty, 5.5, RULES)


def test_keypoints_and_read_only_arrays():
    pts = [[1.0, 0.0, 1.0], [1.2, 0.1, 1.1]]
    state = HumanState.from_keypoints(pts, 0.05, 1.0, names=("l_wrist", "r_wrist"))
    np.testing.assert_array_equal(state.a_m, state.b_m)
    np.testing.assert_array_equal(state.radius_m, [0.05, 0.05])
    assert state.part_name(1) == "r_wrist" and state.part_name(5) == "part5"
    with pytest.raises(ValueError):
        state.a_m[0, 0] = 3.0
    src = np.array(pts)
    state2 = HumanState.from_keypoints(src, [0.05, 0.06], 1.0)
    src[0, 0] = 99.0  # the state holds a copy
    assert state2.a_m[0, 0] == 1.0


def test_rules_from_config_and_cached_checks():
    rules = HumanRules.from_config(HumanConfig(max_age_s=0.2))
    assert rules.max_age_s == 0.2 and rules.workspace_max_m == (3.0, 3.0, 2.5)
    state = person(b_m=[[4.0, 0.0, 1.4], [1.0, 0.0, 1.6]])
    assert "workspace" in check_human(state, 10.0, RULES)
    wide = HumanRules(max_age_s=0.1, workspace_min_m=(-5, -5, -5), workspace_max_m=(5, 5, 5))
    assert check_human(state, 10.0, wide) is None  # the cached verdict is per rule set
    assert "workspace" in check_human(state, 10.0, RULES)
