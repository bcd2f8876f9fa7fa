"""Compiled (numba) kernels of one safety evaluation: the hot path of :class:`SafetyScaler`.

The numpy implementation in :mod:`cellctl.safety.scaling` / :mod:`cellctl.safety.geometry` is the
reference; these kernels compute the same numbers (to rounding) and take the same decisions, and
the tests cross-check the two on random scenes. One call of :func:`evaluate` does everything
``SafetyScaler.scale`` needs after the input checks:

1. forward kinematics of the serial chain of z-rotations that :func:`cellctl.kinematics.build_ur10e`
   builds, from the Pinocchio model's own joint placements (``oMi = oM(i−1) · placement_i · Rz(q_i)``),
   and per capsule body the velocity ``v_o = jv·d`` of the body point at the world origin and the
   angular velocity ``w = jw·d`` (``jv``/``jw``: Pinocchio's WORLD-frame joint Jacobian, column
   ``(p_j × z_j; z_j)`` for joint j at ``p_j`` with axis ``z_j``, masked to the joints that move it);
2. all robot × human segment pairs: clamped closest points (geometry.py's three-step method),
   separation, unit normal;
3. per pair the directional Jacobian row times the path velocity, ``J_ri·d = n·v(p)`` with the
   rigid-link interpolation ``v(p) = v(a) + λ(v(b) − v(a))`` (safety.md §5.3);
4. the SSM bound per pair (paper eq. 2, the rationalized form of :func:`speed_bound`);
5. the protective-stop policy with its latch and the closed-form one-variable LP with the
   infeasibility rule (safety.md §5.4–5.6), returning codes that the caller turns into a
   :class:`ScalingResult`.

:func:`evaluate` does steps 1–5 (or 2–5 for a capsule state computed elsewhere,
``SafetyScaler.scale_capsules``). Flat pair index ``k = r·H + h`` (numpy's row-major order), and
every arg-min / arg-max takes the first extremum, as numpy does, so ties resolve identically.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_TINY = 1e-300
_COINCIDENT_M = 1e-12
_ZERO_ROW_TOL = 1e-12  # = lp.ZERO_ROW_TOL
_TANGENTIAL_TOL_M_S = 1e-9  # = scaling.TANGENTIAL_TOL_M_S
_TINY_DIV = 1e-290

# The SSM constants (see :func:`model_vector`).
P_TWO_A, P_K0, P_K1, P_DEN0, P_MARGIN, P_V_HUMAN, P_A_BRAKE, P_T_REACT, P_MIN_PROTECTIVE, P_RESUME = range(10)
N_PARAMS = 10
# The model vector: joint placements, SSM constants, joint limits, then one row per capsule.
M_JP_ROT, M_JP_POS, M_PRM = 0, 54, 72
M_QD_MAX = M_PRM + N_PARAMS
M_QDD_DT = M_QD_MAX + 6
M_CAPS = M_QDD_DT + 6
MC_BODY, MC_A, MC_B, MC_R, MC_INV = 0, 1, 4, 7, 8  # columns of a capsule row
N_CAP_COLS = 9
# A given capsule state, one row per capsule: a, b, radius, 1/|b − a|² (< 0: compute it), jv, jw (3 × 6 each).
C_A, C_B, C_R, C_INV, C_JV, C_JW = 0, 3, 6, 7, 8, 26
N_CAPS_COLS = 44
# The human table, one row per part: a, b, radius, velocity.
H_A, H_B, H_R, H_V = 0, 3, 6, 7
N_HUMAN_COLS = 10

# The result vector; kind is an index into scaling.LIMITED_BY.
O_ALPHA, O_MIN_SEP, O_V_APPROACH, O_V_LIM, O_KIND, O_REASON, O_FEASIBLE, O_OVERRIDDEN, O_LATCHED, O_PAIR = range(10)
N_OUT = 10
KIND_NONE, KIND_SSM, KIND_VELOCITY, KIND_ACCELERATION, KIND_PROTECTIVE_STOP, KIND_SOLVER_ERROR = 0, 1, 2, 3, 5, 6
REASON_FEASIBLE, REASON_INFEASIBLE, REASON_INFEASIBLE_CONFLICT = 0, 1, 2
REASON_CONTACT, REASON_INSIDE, REASON_NEGATIVE, REASON_LATCHED, REASON_NAN = 3, 4, 5, 6, 7
REASON_BAD_Q, REASON_BAD_QD = 8, 9


def model_vector(jp_rot, jp_pos, params, qd_max, qdd_dt, body, a_local, b_local, radius, inv_len_sq) -> np.ndarray:
    """The constants the kernel reads: joint placements (6, 3, 3) / (6, 3), the SSM constants (``P_*``),
    joint speed limits and ``q̈max·t_ctrl``, and per capsule its body, local end points, radius, ``1/|b − a|²``."""
    rows = np.column_stack((np.asarray(body, dtype=float), a_local, b_local, radius, inv_len_sq))
    return np.concatenate((np.ravel(jp_rot), np.ravel(jp_pos), params, qd_max, qdd_dt, rows.ravel())).astype(float)


def human_table(a_m, b_m, radius_m, velocity_m_s) -> np.ndarray:
    """The (H, 10) human table from end points (H, 3), radii (H,) and velocities (H, 3) or ``None`` (zeros)."""
    n = len(radius_m)
    table = np.empty((n, N_HUMAN_COLS))
    table[:, H_A:H_A + 3] = a_m
    table[:, H_B:H_B + 3] = b_m
    table[:, H_R] = radius_m
    table[:, H_V:H_V + 3] = 0.0 if velocity_m_s is None else velocity_m_s
    return table


def caps_table(a_m, b_m, radius_m, inv_len_sq, jv, jw) -> np.ndarray:
    """The (R, 44) table of a given capsule state (``inv_len_sq`` < 0 where the kernel computes it)."""
    n = np.shape(a_m)[0]
    return np.ascontiguousarray(np.column_stack((a_m, b_m, radius_m, inv_len_sq, np.reshape(jv, (n, 18)),
                                                 np.reshape(jw, (n, 18)))), dtype=float)


# ---------------------------------------------------------------------------------- kinematics
@njit(cache=True)
def fk_capsules(q, d, jp_rot, jp_pos, body, a_local, b_local, a_out, b_out, vo_out, w_out):
    """Capsule end points in the base frame and per-capsule ``v_o = jv·d``, ``w = jw·d``.

    ``jp_rot`` (6, 3, 3) / ``jp_pos`` (6, 3): joint placements relative to the parent joint;
    ``body`` (R,) the carrying joint of each capsule (0 = fixed base); ``a_local``/``b_local`` (R, 3)
    its end points in that joint's frame.
    """
    rot = np.empty((7, 3, 3))
    pos = np.zeros((7, 3))
    vo = np.zeros((7, 3))  # cumulative over joints 1..i: the body of joint i
    w = np.zeros((7, 3))
    for r in range(3):
        for c in range(3):
            rot[0, r, c] = 1.0 if r == c else 0.0
    for i in range(1, 7):
        cq = math.cos(q[i - 1])
        sq = math.sin(q[i - 1])
        for r in range(3):
            # (R_{i-1} · P_i)[r, :], then · Rz(q): columns x' = c·x + s·y, y' = −s·x + c·y, z' = z
            m0 = rot[i - 1, r, 0] * jp_rot[i - 1, 0, 0] + rot[i - 1, r, 1] * jp_rot[i - 1, 1, 0] \
                + rot[i - 1, r, 2] * jp_rot[i - 1, 2, 0]
            m1 = rot[i - 1, r, 0] * jp_rot[i - 1, 0, 1] + rot[i - 1, r, 1] * jp_rot[i - 1, 1, 1] \
                + rot[i - 1, r, 2] * jp_rot[i - 1, 2, 1]
            m2 = rot[i - 1, r, 0] * jp_rot[i - 1, 0, 2] + rot[i - 1, r, 1] * jp_rot[i - 1, 1, 2] \
                + rot[i - 1, r, 2] * jp_rot[i - 1, 2, 2]
            rot[i, r, 0] = cq * m0 + sq * m1
            rot[i, r, 1] = cq * m1 - sq * m0
            rot[i, r, 2] = m2
            pos[i, r] = pos[i - 1, r] + rot[i - 1, r, 0] * jp_pos[i - 1, 0] + rot[i - 1, r, 1] * jp_pos[i - 1, 1] \
                + rot[i - 1, r, 2] * jp_pos[i - 1, 2]
        zx, zy, zz = rot[i, 0, 2], rot[i, 1, 2], rot[i, 2, 2]
        px, py, pz = pos[i, 0], pos[i, 1], pos[i, 2]
        dj = d[i - 1]
        vo[i, 0] = vo[i - 1, 0] + (py * zz - pz * zy) * dj
        vo[i, 1] = vo[i - 1, 1] + (pz * zx - px * zz) * dj
        vo[i, 2] = vo[i - 1, 2] + (px * zy - py * zx) * dj
        w[i, 0] = w[i - 1, 0] + zx * dj
        w[i, 1] = w[i - 1, 1] + zy * dj
        w[i, 2] = w[i - 1, 2] + zz * dj
    for k in range(body.shape[0]):
        b = body[k]
        for r in range(3):
            a_out[k, r] = pos[b, r] + rot[b, r, 0] * a_local[k, 0] + rot[b, r, 1] * a_local[k, 1] \
                + rot[b, r, 2] * a_local[k, 2]
            b_out[k, r] = pos[b, r] + rot[b, r, 0] * b_local[k, 0] + rot[b, r, 1] * b_local[k, 1] \
                + rot[b, r, 2] * b_local[k, 2]
            vo_out[k, r] = vo[b, r]
            w_out[k, r] = w[b, r]


@njit(cache=True)
def body_motion(jv, jw, d, vo_out, w_out):
    """``v_o = jv·d`` and ``w = jw·d`` per capsule from (R, 3, 6) Jacobians."""
    for k in range(jv.shape[0]):
        for r in range(3):
            sv = 0.0
            sw = 0.0
            for j in range(6):
                sv += jv[k, r, j] * d[j]
                sw += jw[k, r, j] * d[j]
            vo_out[k, r] = sv
            w_out[k, r] = sw


# ---------------------------------------------------------------------------------- pairs
@njit(cache=True)
def pair_rows(a, b, r_robot, inv_len_sq, vo, w, human, has_v, prm, sep, gap, lam, approach, v_lim):
    """Closest points, separation, ``J_ri·d`` and the SSM bound for every robot × human pair.

    Outputs (flat, R·H each): ``sep`` (≥ 0), ``gap`` (distance minus radii, signed), ``lam`` on the
    robot segment, ``approach`` = ``J_ri·d``, ``v_lim``. ``inv_len_sq`` (R,): ``1/|b − a|²`` of each
    capsule, or < 0 where ``1/max(|b − a|², tiny)`` is to be computed. ``human`` (H, 10): the human
    table (:data:`H_A`, :data:`H_B`, :data:`H_R`, :data:`H_V`); the velocities are used when ``has_v``.
    Returns ``approach·sep`` (NaN iff the geometry produced a NaN, as in the reference).
    """
    n_r = a.shape[0]
    n_h = human.shape[0]
    two_a = prm[P_TWO_A]
    k0 = prm[P_K0]
    k1 = prm[P_K1]
    den0 = prm[P_DEN0]
    margin = prm[P_MARGIN]
    v_h0 = prm[P_V_HUMAN]
    a_brake = prm[P_A_BRAKE]
    t_react = prm[P_T_REACT]
    at = a_brake * t_react
    # Human half: d2, û2 = d2/|d2|², g0 = û2·q0.
    d2 = np.empty((n_h, 3))
    u2 = np.empty((n_h, 3))
    g0 = np.empty(n_h)
    for h in range(n_h):
        dx = human[h, H_B] - human[h, H_A]
        dy = human[h, H_B + 1] - human[h, H_A + 1]
        dz = human[h, H_B + 2] - human[h, H_A + 2]
        inv = 1.0 / max(dx * dx + dy * dy + dz * dz, _TINY)
        d2[h, 0], d2[h, 1], d2[h, 2] = dx, dy, dz
        u2[h, 0], u2[h, 1], u2[h, 2] = dx * inv, dy * inv, dz * inv
        g0[h] = u2[h, 0] * human[h, H_A] + u2[h, 1] * human[h, H_A + 1] + u2[h, 2] * human[h, H_A + 2]
    dot = 0.0
    for r in range(n_r):
        p0x, p0y, p0z = a[r, 0], a[r, 1], a[r, 2]
        d1x, d1y, d1z = b[r, 0] - p0x, b[r, 1] - p0y, b[r, 2] - p0z
        inv1 = inv_len_sq[r]
        if inv1 < 0.0:
            inv1 = 1.0 / max(d1x * d1x + d1y * d1y + d1z * d1z, _TINY)
        u1x, u1y, u1z = d1x * inv1, d1y * inv1, d1z * inv1
        u1p0 = u1x * p0x + u1y * p0y + u1z * p0z
        # Velocities of the two end points: v = v_o + w × p.
        wx, wy, wz = w[r, 0], w[r, 1], w[r, 2]
        vax = vo[r, 0] + (wy * p0z - wz * p0y)
        vay = vo[r, 1] + (wz * p0x - wx * p0z)
        vaz = vo[r, 2] + (wx * p0y - wy * p0x)
        vbx = vo[r, 0] + (wy * b[r, 2] - wz * b[r, 1])
        vby = vo[r, 1] + (wz * b[r, 0] - wx * b[r, 2])
        vbz = vo[r, 2] + (wx * b[r, 1] - wy * b[r, 0])
        for h in range(n_h):
            k = r * n_h + h
            q0x, q0y, q0z = human[h, H_A], human[h, H_A + 1], human[h, H_A + 2]
            b_chk = u1x * d2[h, 0] + u1y * d2[h, 1] + u1z * d2[h, 2]
            s_q0 = (u1x * q0x + u1y * q0y + u1z * q0z) - u1p0
            b_hat = d1x * u2[h, 0] + d1y * u2[h, 1] + d1z * u2[h, 2]
            f_hat = (p0x * u2[h, 0] + p0y * u2[h, 1] + p0z * u2[h, 2]) - g0[h]
            s0 = min(max((b_chk * f_hat + s_q0) / max(1.0 - b_hat * b_chk, _TINY), 0.0), 1.0)
            mu = min(max(s0 * b_hat + f_hat, 0.0), 1.0)
            lm = min(max(mu * b_chk + s_q0, 0.0), 1.0)
            dfx = (q0x + mu * d2[h, 0]) - (p0x + lm * d1x)
            dfy = (q0y + mu * d2[h, 1]) - (p0y + lm * d1y)
            dfz = (q0z + mu * d2[h, 2]) - (p0z + lm * d1z)
            dist = math.sqrt(dfx * dfx + dfy * dfy + dfz * dfz)
            g = dist - (r_robot[r] + human[h, H_R])
            s = max(g, 0.0)
            inv_dist = 1.0 / max(dist, _COINCIDENT_M)
            nx, ny, nz = dfx * inv_dist, dfy * inv_dist, dfz * inv_dist
            p_a = nx * vax + ny * vay + nz * vaz
            p_b = nx * vbx + ny * vby + nz * vbz
            appr = p_a + lm * (p_b - p_a)
            # The SSM bound (speed_bound, rationalized form).
            if has_v:
                towards = -(nx * human[h, H_V] + ny * human[h, H_V + 1] + nz * human[h, H_V + 2])
                vh = max(v_h0, towards)
                bound = _bound_general(s - margin, vh, a_brake, at, t_react)
            elif den0 <= 0.0:
                bound = _bound_general(s - margin, v_h0, a_brake, at, t_react)
            else:
                two_a_sep = two_a * s
                radicand = k0 + two_a_sep
                if k0 >= 0.0:
                    bound = (two_a_sep - k1) / (math.sqrt(radicand) + den0)
                elif radicand >= 0.0:
                    bound = (two_a_sep - k1) / (math.sqrt(radicand) + den0)
                else:
                    bound = -math.inf
            sep[k] = s
            gap[k] = g
            lam[k] = lm
            approach[k] = appr
            v_lim[k] = bound
            dot += appr * s
    return dot


@njit(cache=True, inline="always")
def _bound_general(d, vh, a, at, t_react):
    """:func:`cellctl.safety.ssm.speed_bound` for one pair."""
    radicand = vh * vh + at * at + 2.0 * a * d
    if not radicand >= 0.0:  # also NaN
        return -math.inf
    if d == math.inf:
        return math.inf
    denom = math.sqrt(radicand) + at + vh
    if denom > 0.0:
        return (2.0 * a * (d - vh * t_react)) / denom
    return 0.0


# ---------------------------------------------------------------------------------- policy + LP
@njit(cache=True)
def decide(n_pairs, sep, gap, approach, v_lim, qd, d, qd_max, qdd_dt, prm, latched, out):
    """The policy of ``SafetyScaler._decide`` and the closed form of ``_solve_closed_form``.

    ``n_pairs`` = 0 means no human parts (joint rows only, the latch is not consulted). Writes
    ``out`` (see ``O_*``); ``out[O_LATCHED]`` is the latch after this evaluation.
    One exit (one call of :func:`_report`) keeps the compiled signatures to one per function.
    """
    latch = latched
    stop_pair = -1
    stop_reason = -1
    v_min = math.inf
    if n_pairs > 0:
        v_min = v_lim[0]
        for k in range(1, n_pairs):
            if v_lim[k] < v_min:
                v_min = v_lim[k]
        if v_min < 0.0 or prm[P_MIN_PROTECTIVE] <= 0.0:
            best = math.inf
            for k in range(n_pairs):
                inside = v_lim[k] == -math.inf
                if gap[k] <= _COINCIDENT_M or inside or (v_lim[k] < 0.0 and approach[k] >= -_TANGENTIAL_TOL_M_S):
                    if stop_pair < 0 or sep[k] < best:
                        stop_pair = k
                        best = sep[k]
            if stop_pair >= 0:
                latch = True
                if gap[stop_pair] <= _COINCIDENT_M:
                    stop_reason = REASON_CONTACT
                elif v_lim[stop_pair] == -math.inf:
                    stop_reason = REASON_INSIDE
                else:
                    stop_reason = REASON_NEGATIVE
        if stop_pair < 0 and latch:
            if v_min >= prm[P_RESUME]:
                latch = False
            else:
                stop_pair = 0
                for k in range(1, n_pairs):
                    if v_lim[k] < v_lim[stop_pair]:
                        stop_pair = k
                stop_reason = REASON_LATCHED
    out[O_LATCHED] = 1.0 if latch else 0.0
    if stop_pair >= 0:  # protective stop: α = 0 asks for q̇ → 0 in one period
        u, kind, row, reason, feasible = 0.0, KIND_PROTECTIVE_STOP, stop_pair, stop_reason, False
        overridden = False
        for j in range(6):
            if abs(qd[j]) > qdd_dt[j]:
                overridden = True
    else:
        u, kind, row, reason, feasible = _closed_form(n_pairs, approach, v_lim, v_min, qd, d, qd_max, qdd_dt)
        overridden = not feasible
    _report(n_pairs, sep, approach, v_lim, u, kind, feasible, overridden, row, reason, out)


@njit(cache=True, inline="always")
def _closed_form(n_pairs, approach, v_lim, v_min, qd, d, qd_max, qdd_dt):
    """``(α, kind, pair, reason, feasible)`` of the LP with the infeasibility rule (``_solve_closed_form``)."""
    # SSM rows (every b ≥ 0 when v_min ≥ 0: rows with a ≤ tol give b/tol).
    u_ssm = math.inf
    pair = -1
    l_ssm = 0.0
    if n_pairs > 0:
        nonneg = v_min >= 0.0
        if not nonneg:
            l_ssm = -math.inf
        for k in range(n_pairs):
            a_k = approach[k]
            if nonneg:
                upper = v_lim[k] / max(a_k, _ZERO_ROW_TOL)
            else:
                upper = v_lim[k] / a_k if a_k > _ZERO_ROW_TOL else math.inf
                if a_k < -_ZERO_ROW_TOL:
                    lower = v_lim[k] / a_k
                    if lower > l_ssm:
                        l_ssm = lower
            if pair < 0 or upper < u_ssm:
                pair = k
                u_ssm = upper
    # Joint rows, scaled by t_ctrl (as in _solve_closed_form).
    u_vel = math.inf
    u_acc = math.inf
    l_acc = -math.inf
    for j in range(6):
        abs_d = max(abs(d[j]), _TINY_DIV)
        d_safe = math.copysign(abs_d, d[j])
        r1 = (qdd_dt[j] + qd[j]) / d_safe
        r2 = (qd[j] - qdd_dt[j]) / d_safe
        uv = qd_max[j] / abs_d
        ua = max(r1, r2)
        lo = min(r1, r2)
        if j == 0 or uv < u_vel:
            u_vel = uv
        if j == 0 or ua < u_acc:
            u_acc = ua
        if j == 0 or lo > l_acc:
            l_acc = lo
    if u_vel <= u_acc:
        u_joint, joint_kind = u_vel, KIND_VELOCITY
    else:
        u_joint, joint_kind = u_acc, KIND_ACCELERATION
    u, kind, row = 1.0, KIND_NONE, -1
    if u_ssm < u:
        u, kind, row = u_ssm, KIND_SSM, pair
    if u_joint < u:
        u, kind, row = u_joint, joint_kind, -1
    feasible = max(l_ssm, l_acc) <= u and u >= 0.0
    reason = REASON_FEASIBLE
    if not feasible:  # the SSM (and velocity) rows win over the acceleration rows
        u, kind, row = 1.0, KIND_NONE, -1
        if u_ssm < u:
            u, kind, row = u_ssm, KIND_SSM, pair
        if u_vel < u:
            u, kind, row = u_vel, KIND_VELOCITY, -1
        reason = REASON_INFEASIBLE if (l_ssm <= u and u >= 0.0) else REASON_INFEASIBLE_CONFLICT
        u = max(0.0, u)
        if kind == KIND_NONE:
            kind = KIND_SSM
        elif kind != KIND_SSM:
            row = -1
    return u, kind, row, reason, feasible


@njit(cache=True, inline="always")
def _report(n_pairs, sep, approach, v_lim, alpha, kind, feasible, overridden, pair, reason, out):
    """``SafetyScaler._make``: clip α, pick the reported pair (least slack unless given), min separation."""
    alpha = min(max(alpha, 0.0), 1.0)
    out[O_KIND] = kind
    out[O_REASON] = reason
    out[O_FEASIBLE] = 1.0 if feasible else 0.0
    out[O_OVERRIDDEN] = 1.0 if overridden else 0.0
    out[O_ALPHA] = alpha
    if n_pairs == 0:
        out[O_PAIR] = -1.0
        out[O_MIN_SEP] = math.inf
        out[O_V_APPROACH] = 0.0
        out[O_V_LIM] = math.inf
        return
    if pair < 0:
        pair = 0
        best = v_lim[0] - alpha * approach[0]
        for k in range(1, n_pairs):
            slack = v_lim[k] - alpha * approach[k]
            if slack < best:
                best = slack
                pair = k
    min_sep = sep[0]
    for k in range(1, n_pairs):
        if sep[k] < min_sep:
            min_sep = sep[k]
    out[O_PAIR] = pair
    out[O_MIN_SEP] = min_sep
    out[O_V_APPROACH] = alpha * approach[pair]
    out[O_V_LIM] = v_lim[pair]


# ---------------------------------------------------------------------------------- entry point
@njit(cache=True)
def _bad_input(x, check_q, out):
    """The reference's input checks, in its order: non-finite q (when ``check_q``) or q̇, d. True ⇒ ``out`` set."""
    if check_q:
        s_q = 0.0
        for j in range(6):
            s_q += x[j]
        if not math.isfinite(s_q):
            out[O_KIND] = KIND_SOLVER_ERROR
            out[O_REASON] = REASON_BAD_Q
            return True
    s_v = 0.0
    for j in range(6, 18):
        s_v += x[j] * x[j]
    if not math.isfinite(s_v):
        out[O_KIND] = KIND_SOLVER_ERROR
        out[O_REASON] = REASON_BAD_QD
        return True
    return False


@njit(cache=True)
def _rows_and_decide(x, model, a, b, radius, inv_len_sq, vo, w, human, has_v, latched,
                     sep, gap, lam, approach, v_lim, out):
    """All pair rows from the capsules' world state, then the policy and the LP into ``out``."""
    qd = x[6:12]
    d = x[12:18]
    prm = model[M_PRM:M_PRM + N_PARAMS]
    qd_max = model[M_QD_MAX:M_QD_MAX + 6]
    qdd_dt = model[M_QDD_DT:M_QDD_DT + 6]
    n_pairs = a.shape[0] * human.shape[0]
    if n_pairs > 0:
        dot = pair_rows(a, b, radius, inv_len_sq, vo, w, human, has_v, prm, sep, gap, lam, approach, v_lim)
        if math.isnan(dot):  # v_lim is never NaN
            out[O_KIND] = KIND_SOLVER_ERROR
            out[O_REASON] = REASON_NAN
            return
    decide(n_pairs, sep, gap, approach, v_lim, qd, d, qd_max, qdd_dt, prm, latched, out)


@njit(cache=True)
def evaluate(use_fk, x, model, caps, human, has_v, latched, out):
    """One full evaluation: capsules, all pairs, the policy and the LP (the only compiled entry point).

    Few arguments on purpose (the call overhead grows with their number): ``x`` (18,) is ``q, q̇, d``;
    ``model`` the constants of :func:`model_vector`; ``human`` (H, 10) the human table; ``out`` (10,)
    receives the result (``O_*``). ``use_fk``: capsules from the kinematic chain at ``q``; else from
    ``caps`` (R, 44), a capsule state (:data:`C_A`, :data:`C_B`, :data:`C_R`, :data:`C_INV`,
    :data:`C_JV`, :data:`C_JW`; Jacobians row-major 3 × 6).
    """
    out[O_LATCHED] = 1.0 if latched else 0.0
    if _bad_input(x, use_fk, out):  # shapes are checked by the caller
        return
    if use_fk:
        n_r = (model.shape[0] - M_CAPS) // N_CAP_COLS
    else:
        n_r = caps.shape[0]
    a = np.empty((n_r, 3))
    b = np.empty((n_r, 3))
    vo = np.empty((n_r, 3))
    w = np.empty((n_r, 3))
    radius = np.empty(n_r)
    inv_len_sq = np.empty(n_r)
    if use_fk:
        body = np.empty(n_r, dtype=np.int64)
        a_local = np.empty((n_r, 3))
        b_local = np.empty((n_r, 3))
        unpack_model(model, body, a_local, b_local, radius, inv_len_sq)
        jp_rot = model[M_JP_ROT:M_JP_ROT + 54].reshape((6, 3, 3))
        jp_pos = model[M_JP_POS:M_JP_POS + 18].reshape((6, 3))
        fk_capsules(x[0:6], x[12:18], jp_rot, jp_pos, body, a_local, b_local, a, b, vo, w)
    else:
        jv = np.empty((n_r, 3, 6))
        jw = np.empty((n_r, 3, 6))
        for r in range(n_r):
            for c in range(3):
                a[r, c] = caps[r, C_A + c]
                b[r, c] = caps[r, C_B + c]
                for j in range(6):
                    jv[r, c, j] = caps[r, C_JV + 6 * c + j]
                    jw[r, c, j] = caps[r, C_JW + 6 * c + j]
            radius[r] = caps[r, C_R]
            inv_len_sq[r] = caps[r, C_INV]
        body_motion(jv, jw, x[12:18], vo, w)
    n_pairs = n_r * human.shape[0]
    sep = np.empty(n_pairs)
    gap = np.empty(n_pairs)
    lam = np.empty(n_pairs)
    approach = np.empty(n_pairs)
    v_lim = np.empty(n_pairs)
    _rows_and_decide(x, model, a, b, radius, inv_len_sq, vo, w, human, has_v, latched,
                     sep, gap, lam, approach, v_lim, out)


# ---------------------------------------------------------------------------------- allocation-free entry (predictor)
@njit(cache=True)
def unpack_model(model, body, a_local, b_local, radius, inv_len_sq):
    """The capsule rows of ``model`` (:func:`model_vector`) into per-capsule arrays (R,), (R, 3), as
    :func:`evaluate` unpacks them on every call; for :func:`evaluate_fk_into`, which takes them unpacked."""
    n_r = (model.shape[0] - M_CAPS) // N_CAP_COLS
    table = model[M_CAPS:M_CAPS + n_r * N_CAP_COLS].reshape((n_r, N_CAP_COLS))
    for r in range(n_r):
        body[r] = int(table[r, MC_BODY])
        for c in range(3):
            a_local[r, c] = table[r, MC_A + c]
            b_local[r, c] = table[r, MC_B + c]
        radius[r] = table[r, MC_R]
        inv_len_sq[r] = table[r, MC_INV]


@njit(cache=True)
def evaluate_fk_into(x, model, body, a_local, b_local, radius, inv_len_sq, a, b, vo, w, human, has_v, latched,
                     sep, gap, lam, approach, v_lim, out):
    """:func:`evaluate` with ``use_fk = True`` (the same :func:`_bad_input`, :func:`fk_capsules` and
    :func:`_rows_and_decide`), writing into caller-owned work arrays instead of allocating them: for a
    compiled caller that evaluates many steps (the predictor's forecast loop). ``body``…``inv_len_sq``
    from :func:`unpack_model`; ``a``, ``b``, ``vo``, ``w`` (R, 3) and ``sep``…``v_lim`` (R·H,) are
    scratch. Cross-checked against :func:`evaluate` in the predictor's tests."""
    out[O_LATCHED] = 1.0 if latched else 0.0
    if _bad_input(x, True, out):
        return
    jp_rot = model[M_JP_ROT:M_JP_ROT + 54].reshape((6, 3, 3))
    jp_pos = model[M_JP_POS:M_JP_POS + 18].reshape((6, 3))
    fk_capsules(x[0:6], x[12:18], jp_rot, jp_pos, body, a_local, b_local, a, b, vo, w)
    _rows_and_decide(x, model, a, b, radius, inv_len_sq, vo, w, human, has_v, latched,
                     sep, gap, lam, approach, v_lim, out)
