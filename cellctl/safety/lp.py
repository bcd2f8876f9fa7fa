"""The one-variable scaling LP ``max α s.t. a_k·α ≤ b_k, 0 ≤ α ≤ 1`` (safety.md §5.4).

Closed form: ``U = min(1, min_{a_k>0} b_k/a_k)``, ``L = max(0, max_{a_k<0} b_k/a_k)``; feasible iff
``L ≤ U`` and every row with ``a_k ≈ 0`` has ``b_k ≥ 0``; then ``α* = U``. The PIQP variant solves
the same problem numerically (selectable with ``ssm.solver = "piqp"``) and is cross-checked in
the tests. Both return ``(alpha, binding_row, feasible)``: ``binding_row`` is the index of the row
that sets ``U`` (−1 when it is the cap α ≤ 1); on infeasibility ``alpha = max(0, U)`` clipped to
[0, 1], the largest α the upper-bound rows allow — the caller's fallback policy decides what to do.
"""

from __future__ import annotations

import numpy as np

ZERO_ROW_TOL = 1e-12  # |a_k| below this: the row does not depend on α


def solve_closed_form(a_k: np.ndarray, b_k: np.ndarray) -> tuple[float, int, bool]:
    """Closed-form solution of the one-variable LP. NaN in any row ⇒ ``(0.0, -1, False)``."""
    a = np.asarray(a_k, dtype=float).ravel()
    b = np.asarray(b_k, dtype=float).ravel()
    if np.isnan(a).any() or np.isnan(b).any() or np.isinf(a).any():
        return 0.0, -1, False
    return closed_form_rows(a, b)


def closed_form_rows(a: np.ndarray, b: np.ndarray) -> tuple[float, int, bool]:
    """:func:`solve_closed_form` without the input checks (flat float arrays, no NaN, finite ``a``)."""
    if a.size == 0:
        return 1.0, -1, True
    pos = a > ZERO_ROW_TOL
    neg = a < -ZERO_ROW_TOL
    zero = ~(pos | neg)
    ratio = b / np.where(zero, 1.0, a)
    upper = np.where(pos, ratio, np.inf)
    row = int(upper.argmin())
    u = float(upper[row])
    if not u < 1.0:
        u, row = 1.0, -1
    lower = np.where(neg, ratio, -np.inf)
    zero_b = np.where(zero, b, np.inf)
    feasible = float(lower[lower.argmax()]) <= u and u >= 0.0 and float(zero_b[zero_b.argmin()]) >= 0.0
    return (u if feasible else max(0.0, u)), row, feasible


class PiqpLp:
    """The same LP with PIQP's dense solver; keeps the solver and updates it when the size allows."""

    def __init__(self, eps: float = 1e-10) -> None:
        import piqp  # imported here: only the piqp path pays for it

        self._piqp = piqp
        self._eps = eps
        self._solver = None
        self._m = -1
        self._p = np.zeros((1, 1))
        self._c = np.array([-1.0])
        self._xl = np.array([0.0])
        self._xu = np.array([1.0])

    def _new_solver(self, g: np.ndarray, h: np.ndarray) -> None:
        solver = self._piqp.DenseSolver()
        solver.settings.verbose = False
        solver.settings.eps_abs = self._eps
        solver.settings.eps_rel = self._eps
        solver.setup(self._p, self._c, None, None, g, None, h, self._xl, self._xu)
        self._solver, self._m = solver, g.shape[0]

    def __call__(self, a_k: np.ndarray, b_k: np.ndarray) -> tuple[float, int, bool]:
        a = np.asarray(a_k, dtype=float).ravel()
        b = np.asarray(b_k, dtype=float).ravel()
        if a.size == 0:
            return 1.0, -1, True
        if np.isnan(a).any() or np.isnan(b).any() or np.isinf(a).any():
            return 0.0, -1, False
        if np.isneginf(b).any():  # an "inside" row: no α satisfies it
            return 0.0, _binding_row(a, b, 0.0), False
        h = np.minimum(b, 1e30)
        g = np.asfortranarray(a[:, None])
        if self._solver is None or a.size != self._m:
            self._new_solver(g, h)
        else:
            self._solver.update(G=g, h_u=h)
        status = self._solver.solve()
        if status != self._piqp.PIQP_SOLVED:
            upper = np.where(a > ZERO_ROW_TOL, b / np.where(a > ZERO_ROW_TOL, a, 1.0), np.inf)
            u = min(1.0, float(upper.min()))
            return max(0.0, u), _binding_row(a, b, u), False
        alpha = float(np.clip(self._solver.result.x[0], 0.0, 1.0))
        return alpha, _binding_row(a, b, alpha), True


def _binding_row(a: np.ndarray, b: np.ndarray, alpha: float) -> int:
    """Row of smallest ``b/a`` among ``a > 0`` if it sets α (within 1e-6), else −1 (the cap)."""
    pos = a > ZERO_ROW_TOL
    if not pos.any():
        return -1
    upper = np.where(pos, b / np.where(pos, a, 1.0), np.inf)
    row = int(upper.argmin())
    return row if upper[row] <= alpha + 1e-6 and upper[row] < 1.0 else -1


_DEFAULT_PIQP: PiqpLp | None = None


def solve_piqp(a_k: np.ndarray, b_k: np.ndarray) -> tuple[float, int, bool]:
    """The LP solved by PIQP (module-level solver; use :class:`PiqpLp` per thread)."""
    global _DEFAULT_PIQP
    if _DEFAULT_PIQP is None:
        _DEFAULT_PIQP = PiqpLp()
    return _DEFAULT_PIQP(a_k, b_k)
