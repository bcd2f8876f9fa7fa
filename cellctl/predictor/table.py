"""What depends only on s, tabulated once per trajectory, and the exact cutoff built on it.

The virtual robot never leaves the path, so configurations, capsule end points and their
velocities per unit ṡ are functions of s alone. :class:`PathTable` evaluates them *exactly*
(``JointPath.at`` and ``Kinematics.capsule_state``) on a grid in s, lazily in chunks, and keeps
for every grid cell ``[s_i, s_i+1]`` and robot capsule r two rigorous bounds:

- ``w[i, r]``: the largest speed (per unit ṡ) of any point of capsule r anywhere in the cell;
- ``rho[i, r] = w·h``: how far any point of capsule r moves within the cell.

Both come from the path's joint speeds and accelerations at the cell ends, the planner's
acceleration and jerk limits, and model constants ``D[r, j]`` bounding the distance of a capsule
point from joint j's axis (the chain of constant joint-origin offsets). With ``Q_j`` bounding |q'_j|
and ``Ā_j`` bounding |q''_j| over the cell (a function with bounded derivative exceeds its end
values by at most ``slope·h/2``), the speed of a point on a rigid chain obeys

    |v| ≤ Σ_j Q_j·D_j                                 (chain bound)
    |v| ≤ max(|v| at the cell ends) + L·h/2,   L = Σ_j Ā_j·D_j + 3·(Σ_j Q_j)·(Σ_j Q_j·D_j)

and a capsule's point velocity is affine along its segment, so its largest speed is at an end.

**The cutoff** (:meth:`PathTable.free_cells`): a robot–human pair *cannot bind* in a cell when its
separation lower bound ``sep_lb = dist(at s_i) − radii − rho`` is positive and the SSM bound at
``sep_lb`` (monotone increasing in the separation; with the largest human speed the scaler could
use, monotone decreasing in it) is at least ``max(w, resume_margin)``: then ``v_lim ≥ J_ri·d``
(its row is slack at α = 1), it is no protective-stop trigger, and it cannot hold the latch. A
cell where no pair can bind gives exactly the α of the joint rows alone. The bound uses
:meth:`cellctl.safety.SsmParams.bound` and :func:`cellctl.safety.closest_points_segments`:
the safety module's own functions.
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
        self.end_speed = np.empty((n, r))  # max(|v_a|, |v_b|) per unit ṡ
        self.w = np.empty((self.n_cells, r))
        self.rho = np.empty((self.n_cells, r))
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
        for i in range(c0, c1 + 1):
            if not self._done_points[i]:
                self._point(i)
        todo = np.flatnonzero(~self._done_cells[c0:c1]) + c0
        self._cells(todo)

    def _point(self, i: int) -> None:
        point = self.path.at(float(self.s_grid[i]))
        q, dq, ddq = point.q_rad, point.dq_ds * point.s_dot_nom, point.d2q_ds2
        caps = self._kin.capsule_state(q)
        v_a = np.einsum("rij,j->ri", caps.jac_a, dq)
        v_b = np.einsum("rij,j->ri", caps.jac_b, dq)
        self.q[i], self.dq[i], self.ddq[i] = q, dq, ddq
        self.a_m[i], self.b_m[i] = caps.a_m, caps.b_m
        self.end_speed[i] = np.sqrt(np.maximum(np.einsum("ri,ri->r", v_a, v_a), np.einsum("ri,ri->r", v_b, v_b)))
        if (np.abs(dq) > self._v_max * (1 + 1e-9) + 1e-12).any() or (np.abs(ddq) > self._a_max * (1 + 1e-6)).any():
            self.bounded = False
        self._done_points[i] = True
        self.points_evaluated += 1

    def _cells(self, idx: np.ndarray) -> None:
        h = self.h
        dq0, dq1 = np.abs(self.dq[idx]), np.abs(self.dq[idx + 1])
        a_bar = np.minimum(self._a_max, np.maximum(np.abs(self.ddq[idx]), np.abs(self.ddq[idx + 1])) + self._j_max * h / 2)
        q_bar = np.maximum(dq0, dq1) + a_bar * h / 2  # (n, 6)
        d = self._d  # (R, 6)
        chain = q_bar @ d.T  # (n, R): Σ_j Q_j D_rj
        s_sum = q_bar @ self._moves.T.astype(float)  # Σ_j Q_j over the joints that move r
        lipschitz = a_bar @ d.T + 3.0 * s_sum * chain
        ends = np.maximum(self.end_speed[idx], self.end_speed[idx + 1]) + lipschitz * h / 2
        w = np.minimum(chain, ends)
        self.w[idx] = w
        self.rho[idx] = w * h
        self._done_cells[idx] = True

    # ------------------------------------------------------------------------------- cutoff
    def free_cells(self, human: HumanState, c0: int, c1: int) -> np.ndarray:
        """Whether each cell in ``[c0, c1)`` is free of pairs that could bind (bool array).

        Cached per human state object (the forecast uses one at a time).
        """
        c0, c1 = max(0, c0), min(self.n_cells, c1)
        if human is not self._free_human:
            self._free_human = human
            self._free[:] = 0
        if not self.bounded:
            return np.zeros(c1 - c0, dtype=bool)
        unknown = np.flatnonzero(self._free[c0:c1] == 0) + c0
        if unknown.size:
            self.ensure(int(unknown[0]), int(unknown[-1]) + 1)
            self._free[unknown] = np.where(self._free_mask(human, unknown), 1, 2)
        return self._free[c0:c1] == 1

    def _free_mask(self, human: HumanState, idx: np.ndarray) -> np.ndarray:
        if human.n_parts == 0:
            return np.ones(idx.size, dtype=bool)
        p = self.params
        dist, *_ = closest_points_segments(self.a_m[idx][:, :, None, :], self.b_m[idx][:, :, None, :],
                                           human.a_m[None, None], human.b_m[None, None])  # (n, R, H)
        sep_lb = dist - self.radius_m[None, :, None] - human.radius_m[None, None, :] - self.rho[idx][:, :, None]
        v_h = np.full(human.n_parts, p.v_human_m_s)  # the scaler uses max(v_human, speed towards the robot)
        if human.velocity_m_s is not None:
            v_h = np.maximum(v_h, np.sqrt(np.einsum("ij,ij->i", human.velocity_m_s, human.velocity_m_s)))
        v_lim = p.bound(np.maximum(sep_lb, 0.0), v_h[None, None, :])
        need = np.maximum(self.w[idx], p.resume_margin_m_s)[:, :, None] * (1.0 + _REL_SLACK) + _ABS_SLACK
        ok = (sep_lb > _ABS_SLACK) & (v_lim > 0.0) & (v_lim >= need)
        return ok.all(axis=(1, 2))

    def is_free(self, human: HumanState, c: int) -> bool:
        """:meth:`free_cells` for one cell, with a fast path for cells already decided."""
        if human is self._free_human:
            state = self._free[c]
            if state:
                return state == 1
        return bool(self.free_cells(human, c, c + 1)[0])

    def free_run_end(self, c: int, human: HumanState, max_cells: int) -> int:
        """The first cell index ≥ c that is not free (at most ``c + max_cells``)."""
        end = min(self.n_cells, c + max(1, max_cells))
        k = c
        while k < end:
            stop = min(end, k + CHUNK_CELLS)
            free = self.free_cells(human, k, stop)
            blocked = np.flatnonzero(~free)
            if blocked.size:
                return k + int(blocked[0])
            k = stop
        return end


__all__ = ["CHUNK_CELLS", "PathTable", "capsule_axis_distances"]
