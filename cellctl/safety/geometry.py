"""Closest points between segments and between capsules (segment + radius), vectorized.

Method (clamped closest points, cf. Ericson, *Real-Time Collision Detection* §5.1.9), branch-free:

1. ``s₀ = clamp(s_line)``, the closest-point parameter of the two infinite lines on the first
   segment (any value in [0, 1] where the lines are parallel);
2. ``t = clamp(t(s₀))``, the point of the second segment closest to ``p(s₀)``;
3. ``s = clamp(s(t))``, the point of the first segment closest to ``q(t)``.

Step 3 reproduces the optimum in every case because at the box-constrained optimum of this convex
quadratic each parameter is the clamped minimizer given the other. For parallel segments any start
value in step 1 ends on an optimal pair, and zero-length segments (keypoints) give zero directions
whose projections vanish, so parallel and degenerate pairs are exact without special branches.

All dot products come from matrix products of normalized directions (``û = d/|d|²``), so
:func:`capsule_pairs` needs only a few numpy calls for all robot × human pairs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_TINY = 1e-300
_COINCIDENT_M = 1e-12


def _clamp01(x: np.ndarray) -> np.ndarray:
    return x.clip(0.0, 1.0)


def _normalized(d: np.ndarray, length_sq: np.ndarray) -> np.ndarray:
    """``d / |d|²`` (zero for zero-length directions)."""
    return d * (1.0 / np.maximum(length_sq, _TINY))[..., None]


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("...k,...k->...", x, y)


def _params(b_hat, b_chk, s_q0, f_hat):
    """Steps 1–3 from ``b̂ = d1·û2``, ``b̌ = û1·d2``, ``s_q0 = û1·(q0 − p0)``, ``f̂ = û2·(p0 − q0)``."""
    denom = np.maximum(1.0 - b_hat * b_chk, _TINY)  # 1 − cos²; ≤ 0 only for parallel lines
    s0 = _clamp01((b_chk * f_hat + s_q0) / denom)
    t = _clamp01(s0 * b_hat + f_hat)
    s = _clamp01(t * b_chk + s_q0)
    return s, t


def closest_points_segments(p0, p1, q0, q1):
    """Closest points of segments ``p0→p1`` and ``q0→q1`` (arrays ``(..., 3)``, broadcast).

    Returns ``(dist_m, lam, mu, c_p, c_q)``: the distance, the parameters on each segment
    (``c_p = p0 + lam·(p1 − p0)``, ``c_q = q0 + mu·(q1 − q0)``) and the two points.
    Exact for parallel and for zero-length segments.
    """
    p0, p1, q0, q1 = (np.asarray(x, dtype=float) for x in (p0, p1, q0, q1))
    d1, d2, r = p1 - p0, q1 - q0, q0 - p0
    u1 = _normalized(d1, _dot(d1, d1))
    u2 = _normalized(d2, _dot(d2, d2))
    lam, mu = _params(_dot(d1, u2), _dot(u1, d2), _dot(u1, r), -_dot(u2, r))
    c_p = p0 + lam[..., None] * d1
    c_q = q0 + mu[..., None] * d2
    return np.sqrt(_dot(c_q - c_p, c_q - c_p)), lam, mu, c_p, c_q


@dataclass(frozen=True)
class PairGeometry:
    """All robot (R) × human (H) capsule pairs, arrays of shape (R, H[, 3]).

    ``distance_m`` is the segment–segment distance, ``separation_m`` that minus both radii clamped
    at 0; ``lam`` / ``mu`` the closest-point parameters on the robot / human segment; ``normal`` the
    unit vector from the robot point towards the human point (zero where the points coincide);
    ``contact`` where the capsules touch or overlap (the normal is then not meaningful).
    """

    distance_m: np.ndarray
    separation_m: np.ndarray
    lam: np.ndarray
    mu: np.ndarray
    c_robot_m: np.ndarray
    c_human_m: np.ndarray
    normal: np.ndarray
    contact: np.ndarray


class HumanSide:
    """The human half of :func:`capsule_pairs`, computed once per human state and reused."""

    __slots__ = ("q0", "d2", "u2", "y_t", "g0", "radius_m", "n")

    def __init__(self, ha_m, hb_m, r_human) -> None:
        self.q0 = np.ascontiguousarray(ha_m, dtype=float)
        self.d2 = np.asarray(hb_m, dtype=float) - self.q0
        self.u2 = _normalized(self.d2, np.einsum("ik,ik->i", self.d2, self.d2))
        self.y_t = np.ascontiguousarray(np.concatenate((self.d2, self.q0, self.u2)).T)  # (3, 3H)
        self.g0 = np.einsum("ik,ik->i", self.u2, self.q0)[None, :]  # û2·q0
        self.radius_m = np.asarray(r_human, dtype=float)
        self.n = self.q0.shape[0]


def pair_core(p0: np.ndarray, p1: np.ndarray, side: HumanSide, inv_len_sq: np.ndarray | None = None):
    """Closest points of every robot segment ``p0→p1`` (R, 3) and human segment of ``side``.

    ``inv_len_sq`` (R,) may pass the known ``1/|p1 − p0|²`` of rigid capsules (0 for zero length).
    Returns ``(lam, mu, c_robot, c_human, diff, dist)`` with ``diff = c_human − c_robot``.
    """
    d1 = p1 - p0
    if inv_len_sq is None:
        inv_len_sq = 1.0 / np.maximum(np.einsum("ik,ik->i", d1, d1), _TINY)
    u1 = d1 * inv_len_sq[:, None]
    n_h = side.n
    n_r = p0.shape[0]
    # One product for all dot products: rows û1, d1, p0 against columns d2, q0, û2.
    m = np.concatenate((u1, d1, p0)) @ side.y_t
    b_chk = m[:n_r, :n_h]  # û1·d2
    s_q0 = m[:n_r, n_h : 2 * n_h] - (u1[:, None, :] @ p0[:, :, None])[:, 0]  # û1·(q0 − p0)
    b_hat = m[n_r : 2 * n_r, 2 * n_h :]  # d1·û2
    f_hat = m[2 * n_r :, 2 * n_h :] - side.g0  # û2·(p0 − q0)
    # np.minimum(np.maximum(...)) is cheaper than .clip at this size.
    s0 = np.minimum(np.maximum((b_chk * f_hat + s_q0) / np.maximum(1.0 - b_hat * b_chk, _TINY), 0.0), 1.0)
    mu = np.minimum(np.maximum(s0 * b_hat + f_hat, 0.0), 1.0)
    lam = np.minimum(np.maximum(mu * b_chk + s_q0, 0.0), 1.0)
    c_robot = p0[:, None, :] + lam[:, :, None] * d1[:, None, :]
    c_human = side.q0 + mu[:, :, None] * side.d2
    diff = c_human - c_robot
    return lam, mu, c_robot, c_human, diff, np.sqrt((diff * diff).sum(axis=2))


def capsule_pairs(a_m, b_m, r_robot, ha_m, hb_m, r_human) -> PairGeometry:
    """Closest points, separations and normals for every robot × human capsule pair.

    ``a_m``, ``b_m`` (R, 3) and ``r_robot`` (R,) are the robot capsules; ``ha_m``, ``hb_m`` (H, 3)
    and ``r_human`` (H,) the human ones (``ha == hb`` for keypoints).
    """
    side = HumanSide(ha_m, hb_m, r_human)
    lam, mu, c_robot, c_human, diff, dist = pair_core(np.asarray(a_m, dtype=float), np.asarray(b_m, dtype=float),
                                                      side)
    gap = dist - (np.asarray(r_robot, dtype=float)[:, None] + side.radius_m[None, :])
    coincident = dist <= _COINCIDENT_M
    normal = diff * (1.0 / np.where(coincident, np.inf, dist))[:, :, None]
    return PairGeometry(
        distance_m=dist,
        separation_m=np.maximum(gap, 0.0),
        lam=lam,
        mu=mu,
        c_robot_m=c_robot,
        c_human_m=c_human,
        normal=normal,
        contact=(gap <= 0.0) | coincident,
    )
