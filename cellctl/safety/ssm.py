"""The ISO/TS 15066 speed-and-separation bound of the paper (eq. 2) and the protective distance.

Names follow ``reference/safety.md`` §1: ``t_react`` is the reaction time of the whole chain
(detection, processing, stop activation, *excluding* the stop itself); ``t_ctrl`` is the control
period over which one command is applied and only enters the LP's acceleration rows. The two are
separate parameters on purpose (the paper writes both as ``T_r``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellctl.config import SsmConfig

INSIDE = -math.inf
"""Sentinel bound: negative radicand (deep inside the margins). Never NaN: ``-inf <= x`` fails safe."""


def speed_bound(
    d_prime_m: np.ndarray | float,
    v_human_m_s: np.ndarray | float,
    a_brake_m_s2: np.ndarray | float,
    t_react_s: np.ndarray | float,
) -> np.ndarray | float:
    """Largest safe robot speed towards the person (paper eq. 2), vectorized.

    ``v_lim = sqrt(v_h² + (a·t_r)² + 2·a·D') − a·t_r − v_h`` with ``D' = d_sep − C − Z_d − Z_r``.
    Evaluated in the rationalized form ``2a(D' − v_h·t_r) / (sqrt(R) + a·t_r + v_h)``, which is the
    same number without the cancellation, so ``D' = v_h·t_r`` gives exactly 0.

    Edges (safety.md §2.4): a negative bound means the separation is below the protective distance
    even at standstill; a negative radicand (or a NaN input) returns :data:`INSIDE` (−∞), never NaN.
    ``a_brake`` must be > 0. Monotone: increasing in ``D'``, decreasing in ``v_h`` and ``t_r``, and
    increasing in ``a_brake`` wherever the bound is ≥ 0 (below the threshold a larger ``a`` makes the
    negative bound more negative).
    """
    d = np.asarray(d_prime_m, dtype=float)
    vh = np.asarray(v_human_m_s, dtype=float)
    a = np.asarray(a_brake_m_s2, dtype=float)
    at = a * np.asarray(t_react_s, dtype=float)
    radicand = vh * vh + at * at + 2.0 * a * d
    ok = radicand >= 0.0  # False for NaN as well
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        denom = np.sqrt(np.where(ok, radicand, 0.0)) + at + vh
        numer = 2.0 * a * (d - vh * t_react_s)
        bound = np.where(denom > 0.0, numer / np.where(denom > 0.0, denom, 1.0), 0.0)
    bound = np.where(ok, np.where(d == np.inf, np.inf, bound), INSIDE)
    return float(bound) if bound.ndim == 0 else bound


def protective_distance(
    v_robot_m_s: np.ndarray | float,
    v_human_m_s: np.ndarray | float,
    a_brake_m_s2: np.ndarray | float,
    t_react_s: np.ndarray | float,
    c_intrusion_m: np.ndarray | float,
    z_human_m: np.ndarray | float,
    z_robot_m: np.ndarray | float,
) -> np.ndarray | float:
    """ISO/TS 15066 Formula 1, constant-speed / constant-deceleration form, vectorized.

    ``S_p = v_h·(t_r + T_s) + v_r·t_r + v_r²/(2a) + C + Z_d + Z_r`` with ``T_s = v_r/a``.
    ``v_robot`` is the directed speed towards the person; a receding robot (``v_r < 0``) counts as
    standing still (``v_r`` clamped at 0), so ``S_p`` is never below the standstill distance.
    It is the inverse of :func:`speed_bound`: ``S_p(speed_bound(D')) = D' + C + Z_d + Z_r``.
    """
    v = np.maximum(np.asarray(v_robot_m_s, dtype=float), 0.0)
    a = np.asarray(a_brake_m_s2, dtype=float)
    t_stop = v / a
    s_p = (
        np.asarray(v_human_m_s, dtype=float) * (t_react_s + t_stop)
        + v * t_react_s
        + v * v / (2.0 * a)
        + c_intrusion_m
        + z_human_m
        + z_robot_m
    )
    return float(s_p) if np.ndim(s_p) == 0 else s_p


@dataclass(frozen=True)
class SsmParams:
    """Parameters of the SSM bound and the scaling LP, in SI units (safety.md §4)."""

    v_human_m_s: float = 1.6
    t_react_s: float = 0.15
    t_ctrl_s: float = 0.002
    a_brake_m_s2: float = 2.5
    c_intrusion_m: float = 0.10
    z_human_m: float = 0.05
    z_robot_m: float = 0.01
    resume_margin_m_s: float = 0.05

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"SsmParams.{name} must be finite and >= 0, got {value!r}")
        if self.a_brake_m_s2 <= 0.0 or self.t_ctrl_s <= 0.0:
            raise ValueError("SsmParams.a_brake_m_s2 and t_ctrl_s must be > 0")

    @property
    def margin_m(self) -> float:
        """``C + Z_d + Z_r``: subtracted from the separation to give ``D'``."""
        return self.c_intrusion_m + self.z_human_m + self.z_robot_m

    @property
    def min_protective_distance_m(self) -> float:
        """Separation below which the bound is negative even at standstill: ``C+Z_d+Z_r+v_h·t_r``."""
        return self.margin_m + self.v_human_m_s * self.t_react_s

    def bound(self, separation_m: np.ndarray | float, v_human_m_s: np.ndarray | float | None = None):
        """``v_lim`` for separations (and optionally per-pair human speeds)."""
        vh = self.v_human_m_s if v_human_m_s is None else v_human_m_s
        d_prime = np.asarray(separation_m, dtype=float) - self.margin_m
        return speed_bound(d_prime, vh, self.a_brake_m_s2, self.t_react_s)

    @classmethod
    def from_config(cls, ssm: SsmConfig) -> SsmParams:
        return cls(
            v_human_m_s=ssm.v_human_m_s,
            t_react_s=ssm.t_react_s,
            t_ctrl_s=ssm.t_ctrl_s,
            a_brake_m_s2=ssm.a_brake_m_s2,
            c_intrusion_m=ssm.c_intrusion_m,
            z_human_m=ssm.z_human_m,
            z_robot_m=ssm.z_robot_m,
            resume_margin_m_s=ssm.resume_margin_m_s,
        )
