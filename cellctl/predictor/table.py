"""What depends only on s, tabulated once per trajectory, and the exact cutoff built on it.

The virtual robot never leaves the path, so configurations, capsule end points, their velocities
per unit ṡ and their distances from the joint axes are functions of s alone. :class:`PathTable`
evaluates them *exactly* (``JointPath.at`` and ``Kinematics.capsule_state``; the point Jacobian's
column j has the length of the point's distance from axis j) on a grid in s, lazily in chunks,
and keeps rigorous bounds per grid cell ``[s_i, s_i+1]`` (width h) and robot capsule:

- ``Q_j ≥ |q'_j|`` and ``Ā_j ≥ |q''_j|`` over the cell: a function whose derivative is bounded by
  B exceeds its larger end value by at most ``B·h/2`` inside (the planner's acceleration and jerk
  limits bound the derivatives; every sample is checked against them, else the cutoff is off);
- ``r̄_j ≥`` the distance of the capsule's end points from axis j over the cell (the same rule,
  with a crude rate from ``D[r, j]``, model constants bounding the end's distance from joint j's
  origin through the chain of constant joint offsets);
- the end points' speed ``|v| ≤ Σ_j Q_j·r̄_j``, and its rate of change
  ``L ≤ Σ_j (Ā_j·r̄_j + Q_j·(2·S_<j·D_j + Σ_k≥j Q_k·r̄_k))`` with ``S_<j = Σ_k<j Q_k``;
- ``w``: the largest speed of any point of the capsule (velocity is affine along a rigid segment,
  so the ends bound it): ``min(Σ_j Q_j·r̄_j, max(|v| at the cell ends) + L·h/2)``; ``rho = w·h``.

**The cutoff** (:meth:`PathTable.free_cells`): a robot–human pair *cannot bind* in a cell when

- its separation lower bound ``sep_lb = dist(at s_i) − radii − rho`` is positive, and
- (a person predicted to move within a window: ``sep_lb`` and the human ball also lose the
  distance the prediction can cover in it)
- the SSM bound at ``sep_lb`` (monotone increasing in the separation; evaluated with the largest
  human speed the scaler could use, ``max(v_human, |v_part|)``, against which it is decreasing)
  is at least ``max(a_ub, resume_margin)``, where ``a_ub`` bounds the approach speed
  ``J_ri·d = n·v(p)``: n lies in the cone of directions from the robot capsule's ball (midpoint,
  half-length + rho) to the human capsule's ball, so ``n·v ≤ |v|·cos(max(0, φ − θ))`` (φ the
  angle of v to the cone's axis, θ its half-angle), at the end points and cell ends, + ``L·h/2``.

Then the pair's row is slack at α = 1, it is no protective-stop trigger and cannot hold the
latch: a cell where no pair can bind gives exactly the α of the joint rows alone. The bound uses
:meth:`cellctl.safety.SsmParams.bound` and :func:`cellctl.safety.closest_points_segments`, the
safety module's own functions; the tests check it against the scaler on sampled states.
"""

from __future__ import annotations

import math

import numpy as np

from cellctl.kinematics import Limits, RobotModel
from cellctl.safety import HumanState, SsmParams, closest_points_segments

CHUNK_CELLS = 32
_REL_SLACK = 1e-9  # relative slack of the cutoff's comparisons (rounding)
_ABS_SLACK = 1e-12


def capsule_axis_distances(model: RobotModel) -> np.ndarray:
    """``D[r, j]``: an upper bound on the distance of any point of capsule r from joint j's axis.

    Zero for joints that do not move the capsule's body. Point e on body b, joint j ≤ b:
    ``|e − o_j| ≤ Σ_{k=j}^{b−1} |o_{k+1} − o_k| + |e − o_b|``, each term constant (rigid bodies).
    """
    pm = model.pin_model
    link = [float(np.linalg.norm(pm.jointPlacements[k].translation)) for k in range(pm.njoints)]
    out = np.zeros((len(model.capsules), 6))
    for r, cap in enumerate(model.capsules):
        end = max(float(np.linalg.norm(cap.a_local_m)), float(np.linalg.norm(cap.b_local_m)))
        for j in range(1, cap.body + 1):  # pinocchio joint ids 1..6
            out[r, j - 1] = sum(link[k + 1] for k in range(j, cap.body)) + end
    return out


class PathTable:
    """Exact samples of one path on a grid in s, with the per-cell bounds of the cutoff."""

    def __init__(self, path, model: RobotModel, limits: Limits, params: SsmParams, grid_step_s: float) -> None:
        if not grid_step_s > 0.0:
            raise ValueError(f"grid_step_s must be > 0, got {grid_step_s}")
        self.path = path
        self.model = model
        self.params = params
        self.s_end = float(path.duration_s)
        self.n_cells = max(1, math.ceil(self.s_end / grid_step_s - 1e-9))
        self.h = self.s_end / self.n_cells if self.s_end > 0 else grid_step_s
        n, r = self.n_cells + 1, len(model.capsules)
        self.s_grid = np.linspace(0.0, self.s_end, n)
        self.q = np.empty((n, 6))
        self.dq = np.empty((n, 6))
        self.ddq = np.empty((n, 6))
        self.a_m = np.empty((n, r, 3))
        self.b_m = np.empty((n, r, 3))
        self.v_end = np.empty((n, r, 2, 3))  # velocity of the ends a, b per unit ṡ
        self.axis_dist = np.empty((n, r, 2, 6))  # distance of the ends a, b from each joint axis
        self.w = np.empty((self.n_cells, r))
        self.rho = np.empty((self.n_cells, r))
        self.lipschitz = np.empty((self.n_cells, r))
        self.radius_m = np.array([c.radius_m for c in model.capsules])
        self._done_points = np.zeros(n, dtype=bool)
        self._done_cells = np.zeros(self.n_cells, dtype=bool)
        self._kin = model.workspace()
        self._d = capsule_axis_distances(model)
        self._moves = self._d > 0.0
        self._v_max = np.asarray(limits.qd_max_rad_s, dtype=float)
        self._a_max = np.asarray(limits.qdd_max_rad_s2, dtype=float)
        self._j_max = np.asarray(limits.qddd_max_rad_s3, dtype=float)
        self.bounded = True  # False once a sample breaks the limits the bounds assume: no cutoff then
        self.points_evaluated = 0
        self._free_human: HumanState | None = None
        self._free_inflate = 0.0
        self._free = np.zeros(self.n_cells, dtype=np.int8)  # 0 unknown, 1 free, 2 not free

    def capsule_state_at(self, s: float):
        """The exact capsule state at ``s`` (not tabulated; for reports)."""
        return self._kin.capsule_state(self.path.at(s).q_rad)

    # ------------------------------------------------------------------------------- cells
    def cell_of(self, s: float) -> int:
        """Index of the cell that contains s (the last cell for s ≥ s_end)."""
        if s <= 0.0:
            return 0
        return min(int(s / self.h), self.n_cells - 1)

    def ensure(self, c0: int, c1: int) -> None:
        """Tabulate cells ``[c0, c1)`` (and their grid points) if not done yet."""
        c0, c1 = max(0, c0), min(self.n_cells, c1)
        if c0 >= c1 or self._done_cells[c0:c1].all():
            return
        points = np.flatnonzero(~self._done_points[c0:c1 + 1]) + c0
        if points.size:
            self._points(points)
        self._cells(np.flatnonzero(~self._done_cells[c0:c1]) + c0)

    def _points(self, idx: np.ndarray) -> None:
        """Exact samples at grid points ``idx``: one path evaluation and one FK each, the rest batched."""
        jv, jw = [], []
        for i in idx:
            point = self.path.at(float(self.s_grid[i]))
            caps = self._kin.capsule_state(point.q_rad)
            self.q[i], self.dq[i], self.ddq[i] = point.q_rad, point.dq_ds * point.s_dot_nom, point.d2q_ds2
            self.a_m[i], self.b_m[i] = caps.a_m, caps.b_m
            jv.append(caps.jv)
            jw.append(caps.jw)
        jv, jw = np.array(jv), np.array(jw)  # (n, R, 3, 6)
        ends = np.stack((self.a_m[idx], self.b_m[idx]), axis=2)  # (n, R, 2, 3)
        jac = jv[:, :, None] - _cross_columns(ends, jw)  # (n, R, 2, 3, 6): point Jacobians of the ends
        self.v_end[idx] = np.einsum("nrekj,nj->nrek", jac, self.dq[idx])
        self.axis_dist[idx] = np.sqrt(np.einsum("nrekj,nrekj->nrej", jac, jac))
        dq, ddq = np.abs(self.dq[idx]), np.abs(self.ddq[idx])
        if (dq > self._v_max * (1 + 1e-9) + 1e-12).any() or (ddq > self._a_max * (1 + 1e-6)).any():
            self.bounded = False
        self._done_points[idx] = True
        self.points_evaluated += int(idx.size)

    def _cells(self, idx: np.ndarray) -> None:
        if not idx.size:
            return
        h = self.h
        ddq_ends = np.maximum(np.abs(self.ddq[idx]), np.abs(self.ddq[idx + 1]))
        a_bar = np.minimum(self._a_max, ddq_ends + self._j_max * h / 2)
        q_bar = np.maximum(np.abs(self.dq[idx]), np.abs(self.dq[idx + 1])) + a_bar * h / 2  # (n, 6)
        d = self._d[None, :, None, :]  # (1, R, 1, 6): chain bounds of the distance from each joint origin
        q_b = q_bar[:, None, None, :]
        s_below = np.cumsum(q_bar, axis=1) - q_bar  # Σ_{k<j} Q_k, (n, 6)
        s_b = s_below[:, None, None, :]
        crude_rate = 2.0 * s_b * d + np.cumsum((q_b * d)[..., ::-1], axis=-1)[..., ::-1]  # rate of change of r_j
        r_bar = np.maximum(self.axis_dist[idx], self.axis_dist[idx + 1]) + crude_rate * h / 2
        r_bar = np.minimum(r_bar, np.broadcast_to(d, r_bar.shape) + 0.0) * self._moves[None, :, None, :]
        chain = (q_b * r_bar).sum(axis=-1)  # (n, R, 2): speed bound of each end
        c_geq = np.cumsum((q_b * r_bar)[..., ::-1], axis=-1)[..., ::-1]  # Σ_{k≥j} Q_k r̄_k
        lip = (a_bar[:, None, None, :] * r_bar + q_b * (2.0 * s_b * d + c_geq)).sum(axis=-1)  # (n, R, 2)
        speed = np.sqrt(np.einsum("nrek,nrek->nre", self.v_end[idx], self.v_end[idx]))
        speed1 = np.sqrt(np.einsum("nrek,nrek->nre", self.v_end[idx + 1], self.v_end[idx + 1]))
        w_end = np.minimum(chain, np.maximum(speed, speed1) + lip * h / 2)
        self.w[idx] = w_end.max(axis=-1)
        self.lipschitz[idx] = lip.max(axis=-1)
        self.rho[idx] = self.w[idx] * h
        self._done_cells[idx] = True

    # ------------------------------------------------------------------------------- cutoff
    def free_cells(self, human: HumanState, c0: int, c1: int, inflate_m: float = 0.0) -> np.ndarray:
        """Whether each cell in ``[c0, c1)`` is free of pairs that could bind (bool array).

        ``inflate_m``: the person's capsules may be anywhere within this distance of ``human``'s (a
        moving prediction over a window), at speeds up to its parts' speeds. Cached per
        (state object, inflation): the forecast uses one at a time.
        """
        c0, c1 = max(0, c0), min(self.n_cells, c1)
        if human is not self._free_human or inflate_m != self._free_inflate:
            self._free_human, self._free_inflate = human, inflate_m
            self._free[:] = 0
        unknown = np.flatnonzero(self._free[c0:c1] == 0) + c0
        if unknown.size and self.bounded:
            self.ensure(int(unknown[0]), int(unknown[-1]) + 1)
            self._free[unknown] = np.where(self._free_mask(human, unknown, inflate_m), 1, 2)
        if not self.bounded:  # a sample broke the limits the bounds rely on: nothing is free
            self._free[:] = 2
            return np.zeros(c1 - c0, dtype=bool)
        return self._free[c0:c1] == 1

    def _free_mask(self, human: HumanState, idx: np.ndarray, inflate_m: float = 0.0) -> np.ndarray:
        if human.n_parts == 0:
            return np.ones(idx.size, dtype=bool)
        p = self.params
        a_r, b_r = self.a_m[idx], self.b_m[idx]  # (n, R, 3)
        rho = self.rho[idx]  # (n, R)
        dist, *_ = closest_points_segments(a_r[:, :, None, :], b_r[:, :, None, :], human.a_m[None, None],
                                           human.b_m[None, None])  # (n, R, H)
        sep_lb = dist - self.radius_m[None, :, None] - human.radius_m[None, None, :] - rho[:, :, None] - inflate_m
        v_h = np.full(human.n_parts, p.v_human_m_s)  # the scaler uses max(v_human, speed towards the robot)
        if human.velocity_m_s is not None:
            v_h = np.maximum(v_h, np.sqrt(np.einsum("ij,ij->i", human.velocity_m_s, human.velocity_m_s)))
        v_lim = p.bound(np.maximum(sep_lb, 0.0), v_h[None, None, :])
        # cone of normals: from the robot capsule's ball to the human capsule's ball
        m_r, half_r = 0.5 * (a_r + b_r), 0.5 * np.linalg.norm(b_r - a_r, axis=-1) + rho  # (n, R, 3), (n, R)
        m_h = 0.5 * (human.a_m + human.b_m)
        half_h = 0.5 * np.linalg.norm(human.b_m - human.a_m, axis=-1) + inflate_m
        axis = m_h[None, None] - m_r[:, :, None]  # (n, R, H, 3)
        centre_d = np.sqrt(np.einsum("nrhk,nrhk->nrh", axis, axis))
        ratio = (half_r[:, :, None] + half_h[None, None]) / np.maximum(centre_d, 1e-300)
        theta = np.where(ratio < 1.0, np.arcsin(np.minimum(ratio, 1.0)), np.pi)
        n0 = axis / np.maximum(centre_d, 1e-300)[..., None]
        v4 = np.concatenate((self.v_end[idx], self.v_end[idx + 1]), axis=2)  # (n, R, 4, 3): ends × cell ends
        speed = np.sqrt(np.einsum("nrek,nrek->nre", v4, v4))  # (n, R, 4)
        along = np.einsum("nrhk,nrek->nrhe", n0, v4)  # (n, R, H, 4)
        phi = np.arccos(np.clip(along / np.maximum(speed[:, :, None, :], 1e-300), -1.0, 1.0))
        cone_max = speed[:, :, None, :] * np.cos(np.minimum(np.maximum(phi - theta[..., None], 0.0), np.pi))
        a_ub = cone_max.max(axis=-1) + (self.lipschitz[idx] * self.h / 2)[:, :, None]
        need = np.maximum(a_ub, p.resume_margin_m_s) * (1.0 + _REL_SLACK) + _ABS_SLACK
        ok = (sep_lb > _ABS_SLACK) & (v_lim > 0.0) & (v_lim >= need)
        return ok.all(axis=(1, 2))

    def is_free(self, human: HumanState, c: int, inflate_m: float = 0.0) -> bool:
        """:meth:`free_cells` for one cell, with a fast path for cells already decided."""
        if human is self._free_human and inflate_m == self._free_inflate:
            state = self._free[c]
            if state:
                return state == 1
        return bool(self.free_cells(human, c, c + 1, inflate_m)[0])

    def free_run_end(self, c: int, human: HumanState, max_cells: int, inflate_m: float = 0.0) -> int:
        """The first cell index ≥ c that is not free (at most ``c + max_cells``)."""
        end = min(self.n_cells, c + max(1, max_cells))
        k = c
        while k < end:
            stop = min(end, k + CHUNK_CELLS)
            free = self.free_cells(human, k, stop, inflate_m)
            blocked = np.flatnonzero(~free)
            if blocked.size:
                return k + int(blocked[0])
            k = stop
        return end


def _cross_columns(p: np.ndarray, jw: np.ndarray) -> np.ndarray:
    """``p × jw[..., :, j]`` for every column j: p (n, R, 2, 3), jw (n, R, 3, 6) → (n, R, 2, 3, 6)."""
    px, py, pz = (p[..., i, None] for i in range(3))
    wx, wy, wz = (jw[:, :, None, i, :] for i in range(3))
    return np.stack((py * wz - pz * wy, pz * wx - px * wz, px * wy - py * wx), axis=-2)


__all__ = ["CHUNK_CELLS", "PathTable", "capsule_axis_distances"]
