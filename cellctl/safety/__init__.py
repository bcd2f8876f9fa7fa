"""The safety core: ISO/TS 15066 SSM bound, capsule geometry, human validity, velocity scaling.

A performance layer, not safety-rated: it runs inside the UR10e's own certified safety
configuration and never replaces it (reference/safety.md §0). No I/O, no clock.
"""

from cellctl.safety.geometry import PairGeometry, capsule_pairs, closest_points_segments
from cellctl.safety.human import HumanRules, HumanState, check_human
from cellctl.safety.lp import PiqpLp, solve_closed_form, solve_piqp
from cellctl.safety.scaling import LIMITED_BY, PairRows, SafetyScaler, ScalingResult
from cellctl.safety.ssm import INSIDE, SsmParams, protective_distance, speed_bound

__all__ = [
    "INSIDE",
    "LIMITED_BY",
    "HumanRules",
    "HumanState",
    "PairGeometry",
    "PairRows",
    "PiqpLp",
    "SafetyScaler",
    "ScalingResult",
    "SsmParams",
    "capsule_pairs",
    "check_human",
    "closest_points_segments",
    "protective_distance",
    "solve_closed_form",
    "solve_piqp",
    "speed_bound",
]
