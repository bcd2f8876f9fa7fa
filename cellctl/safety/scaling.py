"""Velocity scaling along the path (paper eq. 7): the largest α ∈ [0, 1] that keeps every
robot-capsule/human-capsule pair within its SSM bound and every joint within its velocity and
acceleration limits, with the fallback policy of safety.md §5.6.

Rows of ``a_k·α ≤ b_k`` (``d = q'(s)·ṡ``, the joint velocity at α = 1):

* SSM, one per (robot capsule, human capsule) pair: ``a = J_ri·d``, ``b = v_lim``, with
  ``J_ri = nᵀJ_v(p)`` at the closest robot point p and n the unit normal towards the closest human
  point. The static base column has ``a = 0`` rows: it still counts (contact, negative bound).
* velocity: ``±d_j·α ≤ q̇max_j``; acceleration over one control period ``t_ctrl``:
  ``±(d_j·α − q̇_j)/t_ctrl ≤ q̈max_j`` (q̇ the measured joint velocity).

Policy, in order:

1. NaN or inf in any input ⇒ α = 0, ``solver_error``.
2. Invalid human data (missing, stale, non-finite, out of workspace, malformed) ⇒ α = 0, ``human_invalid``.
3. A pair in contact, a negative radicand (:data:`INSIDE`), or a negative bound on an approaching or
   tangential pair (``J_ri·d ≥ −1e-9``) ⇒ protective stop, α = 0, latched; the latch is released
   only when every pair has ``v_lim ≥ resume_margin`` (hysteresis).
4. Otherwise the LP optimum α* = U (closed form, or PIQP with ``solver="piqp"``).
5. Infeasible LP ⇒ the SSM rows win: the acceleration rows are dropped, ``α = max(0, U_hard)`` over
   the SSM and velocity rows, ``accel_overridden`` and ``feasible = False`` are reported.

α is never above 1 and never a held previous value.

Engines: the numpy code in this module is the reference implementation; with ``engine="numba"`` (the
default where numba is installed) the closed-form path runs as one compiled call of
:mod:`cellctl.safety.kernels` (FK, pairs, rows, bounds, policy, LP) with the same numbers and the same
decisions, cross-checked in the tests. ``solver="piqp"`` always uses the numpy rows.

Human speed: each pair uses ``max(v_human, speed of that human part towards the robot)`` when the
state carries measured velocities: the configured ISO speed is the floor, a faster measured approach
raises it, a receding person never relaxes it (safety.md §2.4).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from cellctl.kinematics import CapsuleState, RobotModel
from cellctl.safety.geometry import HumanSide, capsule_pairs, pair_core
from cellctl.safety.human import HumanRules, HumanState, check_human
from cellctl.safety.lp import ZERO_ROW_TOL, PiqpLp, closed_form_rows
from cellctl.safety.ssm import INSIDE, SsmParams, speed_bound

log = logging.getLogger(__name__)

ENGINES = ("auto", "numba", "numpy")
LIMITED_BY = ("none", "ssm", "velocity", "acceleration", "human_invalid", "protective_stop", "solver_error")
TANGENTIAL_TOL_M_S = 1e-9  # J_ri·d above −this counts as approaching or tangential
_COINCIDENT_M = 1e-12
_TINY_DIV = 1e-290  # stands in for a zero joint velocity in a division; |b| ≤ 1e18 stays finite

# w × p as (w ⊗ p).reshape(9) @ _LEVI_CIVITA: one product instead of np.cross (slow at this size).
_LEVI_CIVITA = np.zeros((9, 3))
for _i, _j, _k, _sign in ((0, 1, 2, 1), (1, 2, 0, 1), (2, 0, 1, 1), (0, 2, 1, -1), (2, 1, 0, -1), (1, 0, 2, -1)):
    _LEVI_CIVITA[3 * _j + _k, _i] = _sign


@dataclass(frozen=True)
class ScalingResult:
    """One evaluation of the safety layer.

    ``alpha``: the path-speed factor to command. ``limited_by``: one of :data:`LIMITED_BY`.
    ``feasible``: α is the optimum of the LP with all its rows. ``accel_overridden``: α asks for a
    joint-velocity change larger than the acceleration limits allow in one period (the SSM rows won,
    or a stop) — the loop must brake at no less than ``a_brake``. ``protective_stop``: the latch is
    set. ``min_separation_m``: smallest pair separation (inf with no human parts, NaN on error).
    ``v_approach_m_s`` / ``v_lim_m_s``: approach speed at α and bound of the reported pair
    ``robot_part`` / ``human_part`` — the binding or stop-triggering pair, else the pair with the
    least slack ``v_lim − α·J_ri·d``. ``reason``: one human-readable line.
    """

    alpha: float
    limited_by: str
    feasible: bool
    accel_overridden: bool
    protective_stop: bool
    min_separation_m: float
    v_approach_m_s: float
    v_lim_m_s: float
    robot_part: str
    human_part: str
    reason: str


_SCALING_FIELDS = (
    "alpha", "limited_by", "feasible", "accel_overridden", "protective_stop", "min_separation_m", "v_approach_m_s",
    "v_lim_m_s", "robot_part", "human_part", "reason",
)


def _scaling_result(*values) -> ScalingResult:
    """A :class:`ScalingResult` without the frozen-dataclass ``__init__`` (8 µs → ~1 µs, once per cycle)."""
    result = object.__new__(ScalingResult)
    result.__dict__.update(zip(_SCALING_FIELDS, values, strict=True))
    return result


@dataclass(frozen=True)
class PairRows:
    """The SSM rows of every robot (R) × human (H) capsule pair, for inspection and auditing.

    ``approach_m_s`` is ``J_ri·d``, the approach speed per unit α; ``v_lim_m_s`` the bound.
    """

    robot_parts: tuple[str, ...]
    human_parts: tuple[str, ...]
    separation_m: np.ndarray
    approach_m_s: np.ndarray
    v_lim_m_s: np.ndarray
    contact: np.ndarray
    lam: np.ndarray
    c_robot_m: np.ndarray
    c_human_m: np.ndarray
    normal: np.ndarray


class _Pairs:
    """Per-evaluation arrays of the R × H pairs (internal)."""

    __slots__ = ("sep", "gap", "lam", "normal", "approach", "v_lim", "human", "v_min")

    def __init__(self, sep, gap, lam, normal, approach, v_lim, human) -> None:
        self.sep, self.gap, self.lam, self.normal = sep, gap, lam, normal
        self.approach, self.v_lim, self.human = approach, v_lim, human
        self.v_min = float(v_lim.flat[v_lim.argmin()])


class SafetyScaler:
    """The safety layer of one control loop (or one predictor): stateful only in the stop latch.

    Not thread-safe (it owns a kinematics work buffer); create one per thread or process.
    """

    def __init__(self, model: RobotModel, params: SsmParams, rules: HumanRules, solver: str = "closed_form",
                 engine: str = "auto") -> None:
        """``engine``: ``"numba"`` (compiled kernels; compiled or loaded from the on-disk cache and run
        once here, so the first tick is not slow), ``"numpy"`` (the reference implementation), or
        ``"auto"`` (numba where it imports, else numpy with a warning). The PIQP solver always runs on
        the numpy rows. :attr:`engine` tells which one is in use."""
        if solver not in ("closed_form", "piqp"):
            raise ValueError(f"ssm.solver: unknown solver {solver!r} (closed_form or piqp)")
        if engine not in ENGINES:
            raise ValueError(f"safety engine: unknown engine {engine!r} (one of {', '.join(ENGINES)})")
        self.model = model
        self.params = params
        self.rules = rules
        self.solver = solver
        self._kin = model.workspace()
        self._piqp = PiqpLp() if solver == "piqp" else None
        self._robot_names = model.capsule_names
        lim = model.limits
        dt = params.t_ctrl_s
        qd_max = np.asarray(lim.qd_max_rad_s, dtype=float)
        if not (qd_max > 0.0).all() or not (np.asarray(lim.qdd_max_rad_s2) > 0.0).all():
            raise ValueError("joint velocity and acceleration limits must be > 0 for the scaling LP")
        qdd_dt = np.asarray(lim.qdd_max_rad_s2, dtype=float) * dt
        self._qdd_dt = qdd_dt
        self._qd_max = qd_max
        self._inv_dt = 1.0 / dt
        # Joint rows as gathers of d and q̇: a = d[idx]·a_scale, b = b_const + q̇[idx]·b_scale.
        self._idx = np.tile(np.arange(6), 4)
        self._a_scale = np.repeat([1.0, -1.0, 1.0 / dt, -1.0 / dt], 6)
        self._b_const = np.concatenate((qd_max, qd_max, qdd_dt / dt, qdd_dt / dt))
        self._b_scale = np.repeat([0.0, 0.0, 1.0 / dt, -1.0 / dt], 6)
        # Bound constants: v_lim = (2a·sep − k1) / (sqrt(k0 + 2a·sep) + a·t + v_h).
        p = params
        at = p.a_brake_m_s2 * p.t_react_s
        self._two_a = 2.0 * p.a_brake_m_s2
        self._k0 = p.v_human_m_s**2 + at * at - self._two_a * p.margin_m
        self._k1 = self._two_a * (p.margin_m + p.v_human_m_s * p.t_react_s)
        self._den0 = at + p.v_human_m_s
        # Capsules are rigid: 1/|b − a|² is a constant of the model.
        lengths_sq = np.array([float(np.dot(c.b_local_m - c.a_local_m, c.b_local_m - c.a_local_m))
                               for c in model.capsules])
        self._inv_len_sq = np.where(lengths_sq > 0.0, 1.0 / np.maximum(lengths_sq, 1e-300), 0.0)
        self._latched = False
        self._human_obj: HumanState | None = None
        self._human_side: tuple | None = None
        self._fresh_caps: CapsuleState | None = None
        self._kernels = None
        self._serial_chain = False  # the compiled engine has its own FK of the model's chain
        self.engine = "numpy"
        if solver == "closed_form" and engine != "numpy":
            self._setup_kernels(engine == "numba")

    @classmethod
    def from_config(cls, model: RobotModel, config) -> SafetyScaler:
        """From a :class:`cellctl.config.CellConfig` (its ``ssm`` and ``human`` sections; ``ssm.engine``)."""
        return cls(model, SsmParams.from_config(config.ssm), HumanRules.from_config(config.human), config.ssm.solver,
                   config.ssm.engine)

    @property
    def latched(self) -> bool:
        """Whether the protective stop is latched."""
        return self._latched

    def reset(self) -> None:
        """Clear the protective-stop latch (the next call re-checks every pair before moving)."""
        self._latched = False

    # ---------------------------------------------------------------------------------- public
    def scale(self, q_rad, qd_rad_s, qd_path_rad_s, human: HumanState | None, now_s: float) -> ScalingResult:
        """α at configuration ``q_rad`` with measured ``qd_rad_s`` and path velocity ``qd_path_rad_s``
        (``q'(s)·ṡ_nom``, the joint velocity at α = 1), for the human state at time ``now_s``."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (6,):
            return self._error(f"non-finite or malformed joint position (shape {q.shape})")
        if self._serial_chain:  # the compiled engine with its own FK (it checks that q is finite)
            return self._scale_compiled(q, qd_rad_s, qd_path_rad_s, human, now_s)
        return self._scale_reference(q, qd_rad_s, qd_path_rad_s, human, now_s)

    def scale_capsules(
        self, caps: CapsuleState, qd_rad_s, qd_path_rad_s, human: HumanState | None, now_s: float
    ) -> ScalingResult:
        """As :meth:`scale`, with the robot capsules already computed (e.g. tabulated along a path)."""
        qd = np.asarray(qd_rad_s, dtype=float)
        d = np.asarray(qd_path_rad_s, dtype=float)
        if qd.shape != (6,) or d.shape != (6,):
            return self._error(f"bad shapes: qd {qd.shape}, qd_path {d.shape} (expected (6,))")
        if not math.isfinite(qd @ qd + d @ d):
            return self._error("non-finite joint velocity")
        if caps is not self._fresh_caps and not _finite_caps(caps):
            return self._error("non-finite capsule state")
        if not math.isfinite(now_s):
            return self._error(f"non-finite time {now_s}")
        invalid = check_human(human, now_s, self.rules)
        if invalid is not None:
            return self._stop_result("human_invalid", qd, d, None, -1, f"human invalid: {invalid}")
        if self._kernels is not None:
            return self._run_kernel(caps, qd, d, human)
        if human.n_parts == 0:
            return self._solve(qd, d, None)
        pairs = self._pairs(caps, d, human)
        if math.isnan(pairs.approach.ravel() @ pairs.sep.ravel()):  # v_lim is never NaN (speed_bound)
            return self._error("NaN in the pair geometry")
        return self._decide(qd, d, pairs)

    def pair_rows(self, q_rad, qd_path_rad_s, human: HumanState) -> PairRows:
        """Every pair's separation, approach speed per unit α and bound at ``q_rad`` (no policy, no latch)."""
        caps = self._kin.capsule_state(np.asarray(q_rad, dtype=float))
        d = np.asarray(qd_path_rad_s, dtype=float)
        geo = capsule_pairs(caps.a_m, caps.b_m, caps.radius_m, human.a_m, human.b_m, human.radius_m)
        approach = self._approach_rows(caps, d, geo.lam, geo.normal)
        v_lim = self._bounds(geo.separation_m, geo.normal, human)
        names = tuple(human.part_name(i) for i in range(human.n_parts))
        return PairRows(self._robot_names, names, geo.separation_m, approach, v_lim, geo.contact, geo.lam,
                        geo.c_robot_m, geo.c_human_m, geo.normal)

    # ---------------------------------------------------------------------------------- compiled engine
    def _setup_kernels(self, required: bool) -> None:
        """Import, compile (or load from numba's on-disk cache) and run the kernel once."""
        try:
            from cellctl.safety import kernels
        except ImportError as exc:  # numba missing or broken on this platform
            if required:
                raise ImportError(f"safety engine 'numba' requested but numba cannot be imported: {exc}") from exc
            log.warning("numba cannot be imported (%s): the safety layer runs its numpy reference (slower)", exc)
            return
        k = kernels
        model, p = self.model, self.params
        caps = model.capsules
        chain = _serial_rz_chain(model)
        jp_rot, jp_pos = chain if chain is not None else (np.zeros((6, 3, 3)), np.zeros((6, 3)))
        prm = np.array([self._two_a, self._k0, self._k1, self._den0, p.margin_m, p.v_human_m_s, p.a_brake_m_s2,
                        p.t_react_s, p.min_protective_distance_m, p.resume_margin_m_s])
        self._k_model = k.model_vector(
            jp_rot, jp_pos, prm, self._qd_max, self._qdd_dt, [c.body for c in caps],
            np.reshape([c.a_local_m for c in caps], (-1, 3)), np.reshape([c.b_local_m for c in caps], (-1, 3)),
            [c.radius_m for c in caps], self._inv_len_sq)
        self._k_x = np.zeros(18)  # q, q̇, d: a writable, contiguous copy (one compiled signature)
        self._k_q, self._k_qd, self._k_d = self._k_x[:6], self._k_x[6:12], self._k_x[12:]
        self._k_out = np.zeros(k.N_OUT)
        self._k_no_caps = np.zeros((0, k.N_CAPS_COLS))
        self._k_human: tuple | None = None
        self._k_latched_reason = f"protective stop latched until v_lim >= {p.resume_margin_m_s:.3f} m/s"
        self._kernels = k
        self.engine = "numba"
        self._warm_up(chain is not None)
        self._serial_chain = chain is not None

    def _warm_up(self, serial: bool) -> None:
        """Run the kernel once per mode with the runtime types (compiles or loads the cache; no state change)."""
        k = self._kernels
        human = k.human_table([[1.0, 0.0, 0.5], [2.0, 0.5, 0.5]], [[1.1, 0.1, 0.6], [2.0, 0.5, 0.5]], [0.1, 0.1], None)
        n_r = len(self.model.capsules)
        caps = k.caps_table(np.zeros((n_r, 3)), np.ones((n_r, 3)), np.full(n_r, 0.1), np.full(n_r, -1.0),
                            np.zeros((n_r, 3, 6)), np.zeros((n_r, 3, 6)))
        out = np.zeros(k.N_OUT)
        for use_fk in (True, False) if serial else (False,):
            k.evaluate(use_fk, np.zeros(18), self._k_model, caps, human, use_fk, False, out)

    def _human_table(self, human: HumanState) -> tuple[HumanState, np.ndarray, bool]:
        """The kernel's human table, cached per (immutable, already validated) human state."""
        cached = self._k_human
        if cached is not None and cached[0] is human:
            return cached
        table = self._kernels.human_table(human.a_m, human.b_m, human.radius_m, human.velocity_m_s)
        cached = (human, table, human.velocity_m_s is not None)
        self._k_human = cached
        return cached

    def _scale_compiled(self, q: np.ndarray, qd_rad_s, qd_path_rad_s, human, now_s: float) -> ScalingResult:
        """:meth:`scale` on the compiled engine. The kernel checks q and q̇/d for finiteness; every rarer
        branch takes the reference's path so that the checks keep their order and messages."""
        qd = np.asarray(qd_rad_s, dtype=float)
        d = np.asarray(qd_path_rad_s, dtype=float)
        if qd.shape != (6,) or d.shape != (6,) or not math.isfinite(now_s):
            return self._scale_reference(q, qd_rad_s, qd_path_rad_s, human, now_s)
        if check_human(human, now_s, self.rules) is not None:
            return self._scale_reference(q, qd_rad_s, qd_path_rad_s, human, now_s)
        self._k_q[:] = q
        return self._run_kernel(None, qd, d, human)

    def _scale_reference(self, q: np.ndarray, qd_rad_s, qd_path_rad_s, human, now_s: float) -> ScalingResult:
        """:meth:`scale` via Pinocchio's capsule state and :meth:`scale_capsules` (the reference order of checks)."""
        if not math.isfinite(q.sum()):
            return self._error(f"non-finite or malformed joint position (shape {q.shape})")
        caps = self._kin.capsule_state(q)
        self._fresh_caps = caps  # computed here from a finite q: no need to re-check it
        try:
            return self.scale_capsules(caps, qd_rad_s, qd_path_rad_s, human, now_s)
        finally:
            self._fresh_caps = None

    def _run_kernel(self, caps: CapsuleState | None, qd: np.ndarray, d: np.ndarray, human: HumanState):
        """One compiled evaluation (at ``self._k_q`` with the built-in FK, or of ``caps``) → the result."""
        k = self._kernels
        _, table, has_v = self._human_table(human)
        self._k_qd[:] = qd
        self._k_d[:] = d
        out = self._k_out
        if caps is None:
            k.evaluate(True, self._k_x, self._k_model, self._k_no_caps, table, has_v, self._latched, out)
        else:
            a, b, radius, jv, jw = (np.asarray(x, dtype=float) for x in (caps.a_m, caps.b_m, caps.radius_m, caps.jv,
                                                                         caps.jw))
            n_r = a.shape[0] if a.ndim == 2 else -1
            if (a.shape != (n_r, 3) or b.shape != a.shape or radius.shape != (n_r,) or jv.shape != (n_r, 3, 6)
                    or jw.shape != jv.shape):  # the kernel does not check bounds: never pass it a bad shape
                return self._error(f"malformed capsule state: a {a.shape}, b {b.shape}, radius {radius.shape}, "
                                   f"jv {jv.shape}, jw {jw.shape}")
            inv = self._inv_len_sq if n_r == self._inv_len_sq.shape[0] else np.full(n_r, -1.0)
            k.evaluate(False, self._k_x, self._k_model, k.caps_table(a, b, radius, inv, jv, jw), table, has_v,
                       self._latched, out)
        alpha, min_sep, v_approach, v_lim, kind, reason_code, feasible, overridden, latched, pair = out.tolist()
        kind, pair, reason_code = int(kind), int(pair), int(reason_code)
        if kind == _KIND_SOLVER_ERROR:
            return self._error(_KERNEL_ERRORS[reason_code])
        self._latched = latched == 1.0
        limited_by = LIMITED_BY[kind]
        if reason_code == 0:
            reason = _REASONS[limited_by]
        elif reason_code == 6:
            reason = self._k_latched_reason
        else:
            reason = _KERNEL_REASONS[reason_code]
        robot_part = human_part = ""
        if pair >= 0:
            r, h = divmod(pair, table.shape[0])
            robot_part, human_part = self._robot_part(r), human.part_name(h)
        return _scaling_result(alpha, limited_by, feasible == 1.0, overridden == 1.0, self._latched, min_sep,
                               v_approach, v_lim, robot_part, human_part, reason)

    # ---------------------------------------------------------------------------------- rows
    def _side(self, human: HumanState, radius_robot: np.ndarray) -> tuple:
        """Human half of the geometry and the radius sums, cached per (immutable) human state."""
        cached = self._human_side
        if human is self._human_obj and cached is not None and cached[1] is radius_robot:
            return cached
        side = HumanSide(human.a_m, human.b_m, human.radius_m)
        cached = (side, radius_robot, radius_robot[:, None] + side.radius_m[None, :])
        self._human_obj, self._human_side = human, cached
        return cached

    def _pairs(self, caps: CapsuleState, d: np.ndarray, human: HumanState) -> _Pairs:
        side, _, radius_sum = self._side(human, caps.radius_m)
        inv_len_sq = self._inv_len_sq if caps.a_m.shape[0] == self._inv_len_sq.shape[0] else None
        lam, _mu, _c_r, _c_h, diff, dist = pair_core(caps.a_m, caps.b_m, side, inv_len_sq)
        gap = dist - radius_sum
        sep = np.maximum(gap, 0.0)
        normal = diff * (1.0 / np.maximum(dist, _COINCIDENT_M))[:, :, None]
        approach = self._approach_rows(caps, d, lam, normal)
        return _Pairs(sep, gap, lam, normal, approach, self._bounds(sep, normal, human), human)

    @staticmethod
    def _approach_rows(caps: CapsuleState, d: np.ndarray, lam: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """``J_ri·d`` per pair: speed of the closest robot point along the normal, per unit α.

        Rigid-link interpolation (safety.md §5.3): the velocity of ``p = a + λ(b − a)`` is exactly
        ``v_a + λ(v_b − v_a)``, with ``v(p) = jv·d + (jw·d) × p`` at the two end points. It equals
        ``CapsuleState.directional_jacobian(i, p, n) @ d`` (checked in the tests).
        """
        v_o = caps.jv @ d  # (R, 3): velocity of the body point at the world origin
        w = caps.jw @ d  # (R, 3): angular velocity
        ends = np.concatenate((caps.a_m, caps.b_m)).reshape(2, -1, 3)
        v_ends = v_o + ((w[:, :, None] * ends[:, :, None, :]).reshape(-1, 9) @ _LEVI_CIVITA).reshape(ends.shape)
        proj = normal @ v_ends.transpose(1, 2, 0)  # (R, H, 2): n·v_a, n·v_b
        p_a = proj[:, :, 0]
        return p_a + lam * (proj[:, :, 1] - p_a)

    def _bounds(self, sep: np.ndarray, normal: np.ndarray, human: HumanState) -> np.ndarray:
        p = self.params
        if human.velocity_m_s is not None:
            towards = -(normal @ human.velocity_m_s.T).diagonal(axis1=1, axis2=2)  # (R, H)
            v_h = np.maximum(p.v_human_m_s, towards)
            return speed_bound(sep - p.margin_m, v_h, p.a_brake_m_s2, p.t_react_s)
        if self._den0 <= 0.0:  # t_react = v_human = 0: the general form handles 0/0
            return speed_bound(sep - p.margin_m, p.v_human_m_s, p.a_brake_m_s2, p.t_react_s)
        two_a_sep = self._two_a * sep
        radicand = self._k0 + two_a_sep
        if self._k0 >= 0.0:  # sep ≥ 0, so the radicand is never negative
            return (two_a_sep - self._k1) / (np.sqrt(radicand) + self._den0)
        bound = (two_a_sep - self._k1) / (np.sqrt(np.maximum(radicand, 0.0)) + self._den0)
        return np.where(radicand >= 0.0, bound, INSIDE)

    # ---------------------------------------------------------------------------------- policy
    def _decide(self, qd: np.ndarray, d: np.ndarray, pairs: _Pairs) -> ScalingResult:
        v_lim = pairs.v_lim
        v_min = pairs.v_min
        if v_min < 0.0 or self.params.min_protective_distance_m <= 0.0:
            inside = v_lim == INSIDE
            trigger = (pairs.gap <= _COINCIDENT_M) | inside | ((v_lim < 0.0) & (pairs.approach >= -TANGENTIAL_TOL_M_S))
            if trigger.any():
                self._latched = True
                idx = int(np.where(trigger, pairs.sep, np.inf).argmin())
                kind = "contact" if pairs.gap.flat[idx] <= _COINCIDENT_M else "inside" if inside.flat[idx] else \
                    "negative bound"
                return self._stop_result("protective_stop", qd, d, pairs, idx, f"protective stop: {kind}")
        if self._latched:
            if v_min >= self.params.resume_margin_m_s:
                self._latched = False
            else:
                idx = int(v_lim.argmin())
                reason = f"protective stop latched until v_lim >= {self.params.resume_margin_m_s:.3f} m/s"
                return self._stop_result("protective_stop", qd, d, pairs, idx, reason)
        return self._solve(qd, d, pairs)

    def _solve(self, qd: np.ndarray, d: np.ndarray, pairs: _Pairs | None) -> ScalingResult:
        if self._piqp is None:
            return self._solve_closed_form(qd, d, pairs)
        a_joint = d[self._idx] * self._a_scale
        b_joint = self._b_const + qd[self._idx] * self._b_scale
        if pairs is None:
            n_ssm, a_k, b_k = 0, a_joint, b_joint
        else:
            n_ssm = pairs.approach.size
            a_k = np.concatenate((pairs.approach.ravel(), a_joint))
            b_k = np.concatenate((pairs.v_lim.ravel(), b_joint))
        alpha, row, feasible = self._piqp(a_k, b_k)
        if feasible:
            kind = _row_kind(row, n_ssm)
            return self._make(alpha, kind, True, False, pairs, row if kind == "ssm" else -1, _REASONS[kind])
        # Infeasible: the SSM (and velocity) rows win over the acceleration rows.
        n_hard = n_ssm + 12
        alpha, row, hard_ok = closed_form_rows(a_k[:n_hard], b_k[:n_hard])
        return self._infeasible(alpha, _row_kind(row, n_ssm), row, hard_ok, pairs)

    def _solve_closed_form(self, qd: np.ndarray, d: np.ndarray, pairs: _Pairs | None) -> ScalingResult:
        """The closed form of :func:`closed_form_rows` on the same rows, grouped for speed.

        SSM rows in one numpy pass, the 24 joint rows in another; SSM wins ties. At this point no SSM
        row has ``a ≈ 0`` with ``b < 0`` (that is a protective stop), and rows with ``v_lim < 0`` are
        receding, so they only give lower bounds.
        """
        u_ssm, pair, l_ssm = math.inf, -1, 0.0
        if pairs is not None:
            a = pairs.approach
            if pairs.v_min >= 0.0:
                # Every b ≥ 0: rows with a ≤ tol give b/tol, huge (or 0 for b = 0, conservatively).
                upper = pairs.v_lim / np.maximum(a, ZERO_ROW_TOL)
            else:
                pos = a > ZERO_ROW_TOL
                upper = np.where(pos, pairs.v_lim / np.where(pos, a, 1.0), np.inf)
                neg = a < -ZERO_ROW_TOL
                lower = np.where(neg, pairs.v_lim / np.where(neg, a, 1.0), -np.inf)
                l_ssm = float(lower.flat[lower.argmax()])
            pair = int(upper.argmin())
            u_ssm = float(upper.flat[pair])
        # Joint rows, scaled by t_ctrl: ±d_j·α ≤ q̇max_j and ±(d_j·α − q̇_j) ≤ q̈max_j·t_ctrl. A joint
        # with d_j ≈ 0 divides by ±1e-290: its bounds go to ±huge with the signs that make the row hold
        # (|q̇_j| ≤ q̈max_j·t_ctrl) or fail, exactly like a zero row of the general form.
        abs_d = np.maximum(np.abs(d), _TINY_DIV)
        d_safe = np.copysign(abs_d, d)
        r1 = (self._qdd_dt + qd) / d_safe
        r2 = (qd - self._qdd_dt) / d_safe
        u_vel_all = self._qd_max / abs_d
        u_acc_all = np.maximum(r1, r2)
        lows = np.minimum(r1, r2)
        l_acc = float(lows[lows.argmax()])
        k_vel = int(u_vel_all.argmin())
        k_acc = int(u_acc_all.argmin())
        u_vel = float(u_vel_all[k_vel])
        u_acc = float(u_acc_all[k_acc])
        u_joint, joint_kind = (u_vel, "velocity") if u_vel <= u_acc else (u_acc, "acceleration")
        # U over all rows, SSM first on ties.
        u, kind, row = 1.0, "none", -1
        if u_ssm < u:
            u, kind, row = u_ssm, "ssm", pair
        if u_joint < u:
            u, kind, row = u_joint, joint_kind, -1
        if max(l_ssm, l_acc) <= u and u >= 0.0:
            return self._make(u, kind, True, False, pairs, row, _REASONS[kind])
        # Infeasible: the SSM (and velocity) rows win over the acceleration rows.
        u_hard, kind, row = 1.0, "none", -1
        if u_ssm < u_hard:
            u_hard, kind, row = u_ssm, "ssm", pair
        if u_vel < u_hard:
            u_hard, kind, row = u_vel, "velocity", -1
        hard_ok = l_ssm <= u_hard and u_hard >= 0.0
        return self._infeasible(max(0.0, u_hard), kind, row, hard_ok, pairs)

    def _infeasible(self, alpha: float, kind: str, row: int, hard_ok: bool, pairs: _Pairs | None) -> ScalingResult:
        reason = "infeasible: acceleration rows dropped, SSM wins" + ("" if hard_ok else " (SSM rows conflict)")
        return self._make(alpha, "ssm" if kind == "none" else kind, False, True, pairs,
                          row if kind == "ssm" else -1, reason)

    # ---------------------------------------------------------------------------------- results
    def _stop_result(self, kind: str, qd, d, pairs: _Pairs | None, pair: int, reason: str) -> ScalingResult:
        overridden = bool((np.abs(qd) > self._qdd_dt).any())  # α = 0 asks for q̇ → 0 in one period
        return self._make(0.0, kind, False, overridden, pairs, pair, reason)

    def _make(self, alpha, kind, feasible, overridden, pairs: _Pairs | None, pair: int, reason: str) -> ScalingResult:
        alpha = min(max(float(alpha), 0.0), 1.0)
        if pairs is None:
            return _scaling_result(alpha, kind, feasible, overridden, self._latched, math.inf, 0.0, math.inf, "", "",
                                   reason)
        v_lim = pairs.v_lim
        if pair < 0:
            pair = int((v_lim - alpha * pairs.approach).argmin())
        r, h = divmod(pair, v_lim.shape[1])
        sep = pairs.sep
        return _scaling_result(alpha, kind, feasible, overridden, self._latched, float(sep.flat[sep.argmin()]),
                               alpha * float(pairs.approach.flat[pair]), float(v_lim.flat[pair]),
                               self._robot_part(r), pairs.human.part_name(h), reason)

    def _robot_part(self, index: int) -> str:
        """Name of robot capsule ``index``; a capsule state that stacks copies of the model's capsules (a
        batch along the path, as the predictor passes to :meth:`scale_capsules`) names the copy's capsule."""
        names = self._robot_names
        if index < len(names):
            return names[index]
        model_names = self.model.capsule_names
        return model_names[index % len(model_names)] if model_names else f"capsule{index}"

    def _error(self, reason: str) -> ScalingResult:
        return ScalingResult(0.0, "solver_error", False, True, self._latched, math.nan, 0.0, INSIDE, "", "",
                             f"solver error: {reason}")


def _c_array(x) -> np.ndarray:
    """``x`` as a writable, C-contiguous float64 array (a copy only where needed: one compiled signature)."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous and x.flags.writeable:
        return x
    return np.array(x, dtype=np.float64, order="C")


def _serial_rz_chain(model: RobotModel) -> tuple[np.ndarray, np.ndarray] | None:
    """The joint placements (rotations (6, 3, 3), translations (6, 3)) if the model is the serial chain of six
    z-rotations that ``build_ur10e`` builds (joint i child of i − 1, q_i its coordinate), else ``None``."""
    pm = model.pin_model
    if pm.njoints != 7 or pm.nq != 6 or pm.nv != 6:
        return None
    for i in range(1, 7):
        if pm.parents[i] != i - 1 or pm.joints[i].shortname() != "JointModelRZ" or pm.joints[i].idx_q != i - 1:
            return None
    rot = np.array([pm.jointPlacements[i].rotation for i in range(1, 7)], dtype=float)
    pos = np.array([pm.jointPlacements[i].translation for i in range(1, 7)], dtype=float)
    return rot, pos


def _finite_caps(caps: CapsuleState) -> bool:
    return bool(np.isfinite(caps.a_m).all() and np.isfinite(caps.b_m).all() and np.isfinite(caps.jv).all()
                and np.isfinite(caps.jw).all() and np.isfinite(caps.radius_m).all())


_REASONS = {
    "none": "full speed",
    "ssm": "limited by the SSM bound",
    "velocity": "limited by a joint velocity limit",
    "acceleration": "limited by a joint acceleration limit",
}


_KIND_SOLVER_ERROR = LIMITED_BY.index("solver_error")
_KERNEL_ERRORS = {  # error codes of cellctl.safety.kernels
    7: "NaN in the pair geometry",
    8: "non-finite or malformed joint position (shape (6,))",
    9: "non-finite joint velocity",
}
_KERNEL_REASONS = {  # reason codes of cellctl.safety.kernels (0: _REASONS[kind], 6: the latch, formatted)
    1: "infeasible: acceleration rows dropped, SSM wins",
    2: "infeasible: acceleration rows dropped, SSM wins (SSM rows conflict)",
    3: "protective stop: contact",
    4: "protective stop: inside",
    5: "protective stop: negative bound",
}


def _row_kind(row: int, n_ssm: int) -> str:
    if row < 0:
        return "none"
    if row < n_ssm:
        return "ssm"
    return "velocity" if row < n_ssm + 12 else "acceleration"


__all__ = ["ENGINES", "LIMITED_BY", "ZERO_ROW_TOL", "PairRows", "SafetyScaler", "ScalingResult"]
