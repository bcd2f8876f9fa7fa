"""The straightforward forecast (every ``t_sim`` step evaluated) as one compiled (numba) loop.

Same Algorithm 2 as :class:`cellctl.predictor.forecast._Pass` with ``cutoff = false`` and no coarse
steps, and the same safety function: each step runs the compiled kernels :meth:`SafetyScaler.scale` runs
(:func:`cellctl.safety.kernels.evaluate_fk_into`: :func:`~cellctl.safety.kernels.evaluate`'s checks,
``fk_capsules``, ``pair_rows`` and ``decide``, on work arrays allocated once per pass instead of per
call) with the scaler's own model vector, its latch and fallback policy (a solver error gives α = 0
and leaves the latch). Nothing is approximated:

- the path ``q(s)``, ``q'(s)`` is evaluated exactly at every step's ``s`` from ruckig's own profile
  of each segment (phase durations, jerks and the state at each phase start; the same cubic that
  ``Trajectory.at_time`` integrates), checked against :meth:`JointPath.at` in the tests;
- the predicted person is the :class:`HumanForecast`'s own sequence of states (one per sample period,
  then the held one), each validated with the scaler's :func:`check_human` before the loop runs.

:func:`run_compiled` returns ``None`` where it cannot reproduce the reference (numpy engine, a model
that is not the serial chain, a ruckig profile with a brake phase, human states whose part count
changes or that the scaler would reject), and the caller falls back to the Python loop.
"""

from __future__ import annotations

import math
import time

import numpy as np
from numba import njit

from cellctl.predictor.humans import STAMP_S
from cellctl.safety import HumanState
from cellctl.safety import kernels as K
from cellctl.safety.human import check_human

# Result vector of the loop.
(R_STATUS, R_T, R_S, R_DELAY, R_MIN_ALPHA, R_MIN_SEP, R_FIRED, R_STEPS,
 R_SLOW_T, R_SLOW_S, R_SLOW_ALPHA, R_SLOW_PAIR, R_DIP_T, R_DIP_S, R_DIP_ALPHA, R_DIP_PAIR) = range(16)
N_RESULT = 16
ST_COMPLETED, ST_HORIZON, ST_FIRED = 0, 1, 2
_PHASES = 7


def path_arrays(path) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(starts (n+1,), segs (n, 6 + 6 + 6 + 7 + 7 + 8·3), durations)``: per segment q0, unit, q1, phase end
    times, jerks and the (p, v, a) at each phase start — ruckig's profile, read from its Trajectory."""
    segments = path._segments
    rows = []
    for seg in segments:
        profile = seg.traj.profiles[0][0]
        if getattr(profile.brake, "duration", 0.0) != 0.0 or len(profile.t) != _PHASES:
            return None
        t_sum = np.cumsum(np.asarray(profile.t, dtype=float))
        rows.append(np.concatenate((seg.q0, seg._unit, seg.q1, t_sum, profile.j, profile.p, profile.v, profile.a)))
    starts = np.asarray(path._starts, dtype=float)
    segs = np.asarray(rows, dtype=float).reshape(len(segments), 6 * 3 + _PHASES * 2 + 8 * 3)
    durations = np.array([seg.duration for seg in segments], dtype=float)
    return starts, segs, durations


@njit(cache=True)
def path_at(s, starts, segs, durations, q_out, dq_out):
    """``q(s)`` and ``q'(s)`` (``s`` clamped to the path), as :meth:`JointPath.at`."""
    n = segs.shape[0]
    s_end = starts[n]
    s_c = min(max(s, 0.0), s_end)
    k = n - 1
    for i in range(1, n + 1):  # bisect_right(starts, s) − 1, capped at the last segment
        if starts[i] > s_c:
            k = i - 1
            break
    t = s_c - starts[k]
    row = segs[k]
    if t >= durations[k]:
        for j in range(6):
            q_out[j] = row[12 + j]
            dq_out[j] = 0.0
        return
    t = max(t, 0.0)
    t_sum = row[18:25]
    idx = _PHASES
    for i in range(_PHASES):  # std::upper_bound(t_sum, t)
        if t_sum[i] > t:
            idx = i
            break
    t_diff = t - t_sum[idx - 1] if idx > 0 else t
    jerk = row[25 + idx] if idx < _PHASES else 0.0
    p0, v0, a0 = row[32 + idx], row[40 + idx], row[48 + idx]
    pos = p0 + t_diff * (v0 + t_diff * (a0 / 2.0 + t_diff * jerk / 6.0))
    vel = v0 + t_diff * (a0 + t_diff * jerk / 2.0)
    for j in range(6):
        q_out[j] = row[j] + pos * row[6 + j]
        dq_out[j] = vel * row[6 + j]


@njit(cache=True)
def forecast_loop(s0, qd0, dt, horizon, s_end, t_rem, threshold, projected, run_to_end, slowdown_alpha, dip_tol,
                  end_eps, starts, segs, durations, model, humans, has_v, period, last_moving, latched0, result):
    """One straightforward pass (see the module docstring); fills ``result`` (``R_*``).

    Each step is :func:`kernels.evaluate_fk_into` — :func:`kernels.evaluate` with the built-in FK, step for
    step, on work arrays allocated once per pass. ``latched0`` (False) is an argument, not a constant (a
    literal bool would compile another specialization of the kernels)."""
    x = np.zeros(18)
    out = np.zeros(K.N_OUT)
    n_r = (model.shape[0] - K.M_CAPS) // K.N_CAP_COLS
    body = np.empty(n_r, dtype=np.int64)
    a_local, b_local = np.empty((n_r, 3)), np.empty((n_r, 3))
    radius, inv_len_sq = np.empty(n_r), np.empty(n_r)
    K.unpack_model(model, body, a_local, b_local, radius, inv_len_sq)
    a, b, vo, w = np.empty((n_r, 3)), np.empty((n_r, 3)), np.empty((n_r, 3)), np.empty((n_r, 3))
    n_pairs = n_r * humans.shape[1]
    p_sep, p_gap, p_lam = np.empty(n_pairs), np.empty(n_pairs), np.empty(n_pairs)
    p_approach, p_v_lim = np.empty(n_pairs), np.empty(n_pairs)
    q = np.empty(6)
    dq = np.empty(6)
    qd = qd0.copy()
    latched = latched0
    s, t, delay = s0, 0.0, 0.0
    min_alpha, min_sep = 1.0, math.inf
    status, fired = -1, math.nan
    steps = 0
    slow_t = slow_s = slow_alpha = dip_t = dip_s = dip_alpha = math.nan
    slow_pair = dip_pair = -2
    have_slow = have_dip = False
    while True:
        if s >= s_end - end_eps:
            if status < 0:
                status = ST_COMPLETED
            break
        if t >= horizon - 1e-12:
            if status < 0:
                status = ST_HORIZON
            break
        i = 0
        if period > 0.0:
            i = int(t / period) if t > 0.0 else 0
            if i > last_moving:
                i = last_moving + 1
        path_at(s, starts, segs, durations, q, dq)
        for j in range(6):
            x[j] = q[j]
            x[6 + j] = qd[j]
            x[12 + j] = dq[j]  # d = q'(s)·ṡ_nom, ṡ_nom = 1
        K.evaluate_fk_into(x, model, body, a_local, b_local, radius, inv_len_sq, a, b, vo, w, humans[i], has_v[i],
                           latched, p_sep, p_gap, p_lam, p_approach, p_v_lim, out)
        steps += 1
        kind = int(out[K.O_KIND])
        if kind == K.KIND_SOLVER_ERROR:  # SafetyScaler._error: α = 0, latch unchanged, separation NaN
            alpha, sep, pair = 0.0, math.nan, -1
        else:
            latched = out[K.O_LATCHED] == 1.0
            alpha, sep, pair = out[K.O_ALPHA], out[K.O_MIN_SEP], int(out[K.O_PAIR])
        if alpha < min_alpha:
            min_alpha = alpha
        if sep < min_sep:
            min_sep = sep
        if not have_slow and alpha < 1.0 - dip_tol:
            if not have_dip:
                have_dip = True
                dip_t, dip_s, dip_alpha, dip_pair = t, s, alpha, pair
            if alpha < slowdown_alpha and (kind == K.KIND_SSM or kind == K.KIND_PROTECTIVE_STOP):
                have_slow = True
                slow_t, slow_s, slow_alpha, slow_pair = t, s, alpha, pair
        for j in range(6):
            qd[j] = alpha * dq[j]
        s = min(s + alpha * dt, s_end)
        t = t + dt
        delay = t - (s - s0)
        if status < 0:
            fires = delay > threshold if projected else t - t_rem > threshold
            if fires:
                status, fired = ST_FIRED, t
                if not run_to_end:
                    break
    result[R_STATUS], result[R_T], result[R_S], result[R_DELAY] = status, t, s, delay
    result[R_MIN_ALPHA], result[R_MIN_SEP], result[R_FIRED], result[R_STEPS] = min_alpha, min_sep, fired, steps
    result[R_SLOW_T], result[R_SLOW_S], result[R_SLOW_ALPHA] = slow_t, slow_s, slow_alpha
    result[R_SLOW_PAIR] = slow_pair if have_slow else -2
    result[R_DIP_T], result[R_DIP_S], result[R_DIP_ALPHA] = dip_t, dip_s, dip_alpha
    result[R_DIP_PAIR] = dip_pair if have_dip else -2


def human_tables(forecast, rules, now_s: float) -> tuple[np.ndarray, np.ndarray, float, int] | None:
    """The forecast's states as kernel tables ``(tables (n, H, 10), has_v (n,), period, last_moving)``: sample i
    for τ in [i·period, (i+1)·period), then the held one; ``None`` if the scaler would reject one of them.

    A moving forecast's samples are built at once with :meth:`HumanForecast.at`'s own arithmetic (the same
    elementwise operations, so the same numbers: tested) and validated with one :func:`check_human` of
    all of them stacked (its checks are per element), instead of ~80 state objects per pass."""
    if not forecast.moving:
        state = forecast.at(0.0)[0]
        if check_human(state, now_s, rules) is not None:
            return None
        table = K.human_table(state.a_m, state.b_m, state.radius_m, state.velocity_m_s)
        return table[None], np.array([state.velocity_m_s is not None]), 0.0, 0
    period, last = forecast._period, forecast._last_moving
    base, v, horizon = forecast.base, forecast._velocity, forecast.params.horizon_s
    n_parts = base.n_parts
    tau = np.append(np.minimum(np.arange(last + 1) * period, horizon), horizon)  # the last row: the hold
    shift = v[None, :, :] * tau[:, None, None]
    a = np.clip(base.a_m[None, :, :] + shift, forecast._lo, forecast._hi)
    b = np.clip(base.b_m[None, :, :] + shift, forecast._lo, forecast._hi)
    velocity = np.repeat(v[None, :, :], last + 2, axis=0)
    velocity[-1] = 0.0
    n = last + 2
    stacked = HumanState(a.reshape(-1, 3), b.reshape(-1, 3), np.tile(base.radius_m, n), STAMP_S,
                         velocity.reshape(-1, 3), tuple(base.names) * n if base.names else base.names)
    if check_human(stacked, now_s, rules) is not None:
        return None
    tables = np.empty((n, n_parts, K.N_HUMAN_COLS))
    tables[:, :, K.H_A:K.H_A + 3] = a
    tables[:, :, K.H_B:K.H_B + 3] = b
    tables[:, :, K.H_R] = base.radius_m[None, :]
    tables[:, :, K.H_V:K.H_V + 3] = velocity
    return tables, np.ones(n, dtype=np.bool_), period, last


def warm_up(model_vector: np.ndarray) -> None:
    """Compile the loop or load it from numba's on-disk cache (~0.5 s once per process), so that the first
    forecast of a trajectory is not the slow one: a 5-step pass on a 1 s one-segment path, nobody around."""
    starts, segs, durations = np.array([0.0, 1.0]), np.zeros((1, 56)), np.array([1.0])
    segs[0, 18:25] = np.linspace(1.0 / _PHASES, 1.0, _PHASES)
    forecast_loop(0.0, np.zeros(6), 0.002, 0.01, 1.0, 1.0, 1.0, True, False, 0.9, 1e-6, 1e-9, starts, segs,
                  durations, model_vector, np.zeros((1, 0, K.N_HUMAN_COLS)), np.zeros(1, dtype=np.bool_), 0.0, 0,
                  False, np.zeros(N_RESULT))


class CompiledPass:
    """What one compiled pass needs of a :class:`Forecaster` and a trajectory (built once per table)."""

    def __init__(self, scaler, table) -> None:
        self.scaler = scaler
        self.model_vector = scaler._k_model
        self.path = path_arrays(table.path)

    @staticmethod
    def available(scaler) -> bool:
        """The scaler runs the compiled engine with its own forward kinematics (what the loop reproduces)."""
        return scaler.engine == "numba" and bool(getattr(scaler, "_serial_chain", False))

    def run(self, s0: float, qd0: np.ndarray, forecast, dt: float, horizon_s: float, s_end: float, rule,
            slowdown_alpha: float, dip_tol: float, end_eps: float, now_s: float, run_to_end: bool):
        """``(result vector, wall_s)`` or ``None`` (use the Python loop)."""
        if self.path is None or not self.path[1].shape[0]:
            return None
        humans = human_tables(forecast, self.scaler.rules, now_s)
        if humans is None:
            return None
        tables, has_v, period, last = humans
        t_rem = s_end - s0
        result = np.zeros(N_RESULT)
        starts, segs, durations = self.path
        t0 = time.perf_counter()
        forecast_loop(float(s0), np.ascontiguousarray(qd0, dtype=float), float(dt), float(horizon_s), float(s_end),
                      float(t_rem), float(rule.loss_threshold_s(t_rem)), rule.check == "projected", bool(run_to_end),
                      float(slowdown_alpha), float(dip_tol), float(end_eps), starts, segs, durations,
                      self.model_vector, tables, has_v, float(period), int(last), False, result)
        return result, time.perf_counter() - t0


__all__ = ["CompiledPass", "forecast_loop", "human_tables", "path_arrays", "path_at", "warm_up"]
