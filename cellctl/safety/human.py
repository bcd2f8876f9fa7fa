"""The tracked human as capsules (or keypoints) with a timestamp, and its validity rule.

Invalid human data (missing, stale, non-finite, out of the tracked workspace, malformed) counts
as a human at the robot: the scaler then commands α = 0 (DESIGN.md §5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cellctl.config import HumanConfig


def _frozen(x) -> np.ndarray:
    arr = np.array(x, dtype=float)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True)
class HumanState:
    """Human body parts as capsules in the robot base frame.

    ``a_m``, ``b_m`` (K, 3) segment end points (``a == b`` for keypoints), ``radius_m`` (K,),
    ``stamp_s`` the time of the measurement on the monotonic clock the loop uses,
    ``velocity_m_s`` (K, 3) optional measured velocity per part, ``names`` optional part names.
    Arrays are copied and made read-only; shapes are checked by :func:`check_human`, not here,
    so a malformed measurement is representable and rejected with a reason.
    """

    a_m: np.ndarray
    b_m: np.ndarray
    radius_m: np.ndarray
    stamp_s: float
    velocity_m_s: np.ndarray | None = None
    names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        object.__setattr__(self, "a_m", _frozen(self.a_m))
        object.__setattr__(self, "b_m", _frozen(self.b_m))
        object.__setattr__(self, "radius_m", _frozen(self.radius_m))
        object.__setattr__(self, "stamp_s", float(self.stamp_s))
        if self.velocity_m_s is not None:
            object.__setattr__(self, "velocity_m_s", _frozen(self.velocity_m_s))
        object.__setattr__(self, "names", tuple(self.names))

    @property
    def n_parts(self) -> int:
        return int(self.a_m.shape[0]) if self.a_m.ndim >= 1 else 0

    def part_name(self, index: int) -> str:
        return self.names[index] if 0 <= index < len(self.names) else f"part{index}"

    @classmethod
    def from_keypoints(
        cls,
        points_m,
        radius_m,
        stamp_s: float,
        velocity_m_s=None,
        names: tuple[str, ...] = (),
    ) -> HumanState:
        """Keypoints (K, 3) with a radius each (scalar or (K,)) as zero-length capsules."""
        points = np.array(points_m, dtype=float)
        radius = np.asarray(radius_m, dtype=float)
        if radius.ndim == 0 and points.ndim == 2:
            radius = np.full(points.shape[0], float(radius))
        return cls(points, points, radius, stamp_s, velocity_m_s, names)

    @classmethod
    def capsules(cls, parts: dict[str, tuple], stamp_s: float, velocity_m_s=None) -> HumanState:
        """From ``{name: (a_m, b_m, radius_m)}``."""
        names = tuple(parts)
        a = [parts[n][0] for n in names]
        b = [parts[n][1] for n in names]
        r = [parts[n][2] for n in names]
        return cls(np.reshape(a, (-1, 3)), np.reshape(b, (-1, 3)), np.asarray(r, dtype=float), stamp_s,
                   velocity_m_s, names)


@dataclass(frozen=True)
class HumanRules:
    """Validity rule: maximum data age and the tracked-space box (base frame)."""

    max_age_s: float = 0.1
    workspace_min_m: tuple[float, float, float] = (-3.0, -3.0, -0.5)
    workspace_max_m: tuple[float, float, float] = (3.0, 3.0, 2.5)

    @classmethod
    def from_config(cls, human: HumanConfig) -> HumanRules:
        return cls(
            max_age_s=human.max_age_s,
            workspace_min_m=tuple(float(x) for x in human.workspace_min_m),
            workspace_max_m=tuple(float(x) for x in human.workspace_max_m),
        )


def check_human(human: HumanState | None, now_s: float, rules: HumanRules) -> str | None:
    """``None`` when the human data may be used at ``now_s``, else why not.

    Zero parts (K = 0) with a fresh stamp is valid: the tracker reports nobody in the cell.
    A stamp more than ``max_age_s`` in the future is a clock fault and invalid too. The checks of
    the data itself (shapes, finiteness, workspace) are done once per state object and cached on it.
    """
    if human is None:
        return "missing: no human data"
    cached = human.__dict__.get("_static_check")
    if cached is not None and (cached[0] is rules or cached[0] == rules):
        problem = cached[1]
    else:
        problem = _static_problem(human, rules)
        object.__setattr__(human, "_static_check", (rules, problem))
    if problem is not None:
        return problem
    age = now_s - human.stamp_s
    if not age <= rules.max_age_s:  # also catches a NaN clock
        if not math.isfinite(now_s):
            return f"non-finite timestamp (now {now_s})"
        return f"stale: {age * 1e3:.1f} ms old (max {rules.max_age_s * 1e3:.1f} ms)"
    if age < -rules.max_age_s:
        return f"timestamp {-age * 1e3:.1f} ms in the future (clock fault)"
    return None


def _static_problem(human: HumanState, rules: HumanRules) -> str | None:
    """What is wrong with the data itself, independent of the time (or ``None``)."""
    a, b, r = human.a_m, human.b_m, human.radius_m
    if a.ndim != 2 or a.shape[1] != 3 or b.shape != a.shape:
        return f"bad shapes: a_m {a.shape}, b_m {b.shape} (expected (K, 3) each)"
    k = a.shape[0]
    if r.shape != (k,):
        return f"bad shapes: radius_m {r.shape} (expected ({k},))"
    v = human.velocity_m_s
    if v is not None and v.shape != (k, 3):
        return f"bad shapes: velocity_m_s {v.shape} (expected ({k}, 3))"
    if human.names and len(human.names) != k:
        return f"bad shapes: {len(human.names)} names for {k} parts"
    if not math.isfinite(human.stamp_s):
        return f"non-finite timestamp (stamp {human.stamp_s})"
    if k and _plainly_valid(a, b, r, v, rules):
        return None
    finite = np.isfinite(a).all() and np.isfinite(b).all() and np.isfinite(r).all()
    if not finite or (v is not None and not np.isfinite(v).all()):
        return "non-finite: NaN or inf in the human data"
    if (r < 0.0).any():
        return "bad radius: negative capsule radius"
    lo = np.asarray(rules.workspace_min_m, dtype=float)
    hi = np.asarray(rules.workspace_max_m, dtype=float)
    if k and ((a < lo).any() or (a > hi).any() or (b < lo).any() or (b > hi).any()):
        return "out of workspace: a point lies outside the tracked space"
    return None


def _plainly_valid(a: np.ndarray, b: np.ndarray, r: np.ndarray, v: np.ndarray | None, rules: HumanRules) -> bool:
    """A few numpy calls that prove the data valid (shapes already checked, K > 0); False means "look closer".

    NaN fails every comparison and ±inf fails the box and the radius bound, so ``True`` implies all the
    detailed checks below pass; ``False`` sends the state through them for the exact reason.
    """
    points = np.concatenate((a, b))
    lo, hi = points.min(axis=0).tolist(), points.max(axis=0).tolist()  # NaN propagates
    box_lo, box_hi = rules.workspace_min_m, rules.workspace_max_m
    for i in range(3):  # inside the box and finite (an infinite box must not admit an infinite point)
        if not (box_lo[i] <= lo[i] and hi[i] <= box_hi[i] and -math.inf < lo[i] and hi[i] < math.inf):
            return False
    if not (0.0 <= float(r.min()) and float(r.max()) < math.inf):
        return False
    return v is None or math.isfinite(float(np.abs(v).max()))
