"""How the predicted person moves during a forecast (safety.md §7.5, "human motion model").

A model turns the latest measured :class:`~cellctl.safety.HumanState` into a *forecast*: the
person's capsules at virtual time τ after the forecast's start. Predicted states are piecewise
constant, re-sampled at ``human_rate_hz`` like a tracker (the loop, too, holds each sample
until the next), so consecutive virtual steps share one state object and the scaler's per-state
caches work. Each predicted state is stamped 0.0 and the forecaster evaluates it at ``now = 0.0``:
a prediction is by definition fresh (the staleness rule is the loop's business).

- ``stationary`` (zero-order hold): the last measured capsules at every τ, velocity zero.
  "If you stay there, I will have to slow down." The worst-case approach speed is already in
  the SSM bound's ``v_human``.
- ``constant_velocity`` (default): each body part translates with its measured velocity (or, when the
  tracker sends none, a Kalman-filtered estimate: :class:`VelocityEstimator`), clamped to
  ``cv_max_speed_m_s``, for ``cv_horizon_s``; then it holds. The predicted state carries that
  velocity (zero in the hold), as a tracker's state would. Parts slower than 5 cm/s stand.
  Measured (``benchmarks/predictor.py --models``): 0.5 s ahead on the simulated operator it errs
  by 0.09–0.15 m rms against 0.25–0.26 m for the stationary model.

Positions are clipped into the tracked-space box (``human.workspace_*``): a prediction that
leaves it would be "out of workspace" data, which the scaler treats as a person at the robot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cellctl.safety import HumanState

HUMAN_MODELS = ("stationary", "constant_velocity")
STAMP_S = 0.0  # every predicted state is stamped here and evaluated at this "now"
MIN_SPEED_M_S = 0.05  # slower parts count as standing (tracker noise, a swaying person)


@dataclass(frozen=True)
class HumanModelParams:
    """The motion model and its parameters (from ``[predictor]``)."""

    name: str = "stationary"
    horizon_s: float = 1.0
    max_speed_m_s: float = 1.6
    rate_hz: float = 50.0
    workspace_min_m: tuple[float, float, float] = (-3.0, -3.0, -0.5)
    workspace_max_m: tuple[float, float, float] = (3.0, 3.0, 2.5)

    def __post_init__(self) -> None:
        if self.name not in HUMAN_MODELS:
            raise ValueError(f"predictor.human_model: unknown model {self.name!r} (known: {', '.join(HUMAN_MODELS)})")
        if not (self.rate_hz > 0.0 and self.horizon_s >= 0.0 and self.max_speed_m_s >= 0.0):
            raise ValueError("human model: rate_hz must be > 0, horizon_s and max_speed_m_s >= 0")

    @classmethod
    def from_config(cls, config) -> HumanModelParams:
        p, h = config.predictor, config.human
        return cls(p.human_model, p.cv_horizon_s, p.cv_max_speed_m_s, p.human_rate_hz,
                   tuple(h.workspace_min_m), tuple(h.workspace_max_m))


class HumanForecast:
    """The predicted person over virtual time τ ≥ 0: ``at(τ) -> (state, valid_until_τ)``.

    ``valid_until`` is the first τ at which the prediction changes (``inf`` once it holds).
    Built with :func:`forecast_human`.
    """

    def __init__(self, name: str, base: HumanState, velocity_m_s: np.ndarray | None, params: HumanModelParams):
        self.name = name
        self.base = base
        self.params = params
        self._lo = np.asarray(params.workspace_min_m, dtype=float)
        self._hi = np.asarray(params.workspace_max_m, dtype=float)
        self._period = 1.0 / params.rate_hz
        k = base.n_parts
        v = None
        if velocity_m_s is not None and k > 0 and params.horizon_s > 0.0:
            v = _clamp_speed(velocity_m_s, params.max_speed_m_s)
            v[np.sqrt(np.einsum("ij,ij->i", v, v)) < MIN_SPEED_M_S] = 0.0
        moving = v is not None and bool(np.any(v != 0.0))
        self._velocity = v if moving else None
        # the last sample index before the hold: samples at τ_i = i·period for τ_i < horizon
        self._last_moving = max(0, math.ceil(params.horizon_s / self._period) - 1) if moving else 0
        self._cache: dict[int, HumanState] = {}
        zeros = np.zeros((k, 3)) if base.velocity_m_s is not None or moving else None
        self._hold = self._make(base.a_m, base.b_m, zeros)
        if not moving:
            self._cache[0] = self._hold

    @property
    def moving(self) -> bool:
        return self._velocity is not None

    @property
    def hold_from_s(self) -> float:
        """τ from which the prediction no longer changes."""
        return (self._last_moving + 1) * self._period if self.moving else 0.0

    def at(self, tau_s: float) -> tuple[HumanState, float]:
        if self._velocity is None:
            return self._hold, math.inf
        i = int(tau_s / self._period) if tau_s > 0.0 else 0
        if i > self._last_moving:
            return self._held(), math.inf
        state = self._cache.get(i)
        if state is None:
            tau_i = i * self._period
            shift = self._velocity * min(tau_i, self.params.horizon_s)
            state = self._make(self.base.a_m + shift, self.base.b_m + shift, self._velocity)
            self._cache = {i: state}  # sequential use: keep one
        return state, (i + 1) * self._period

    def envelope(self, tau_s: float, span_s: float) -> tuple[HumanState, float, float]:
        """``(state, until, inflate_m)``: over ``[tau_s, until)`` every predicted capsule lies within
        ``inflate_m`` of ``state``'s (a translation at most the parts' speed × the time), with a speed
        no higher than ``state``'s. For the cutoff, which then holds for a window of samples at once."""
        state, until = self.at(tau_s)
        if self._velocity is None or until == math.inf:
            return state, until, 0.0
        i = int(tau_s / self._period) if tau_s > 0.0 else 0
        start = i * self._period
        end = max(until, tau_s + span_s)
        moving_until = min(end, self.hold_from_s)
        speed = float(np.sqrt(np.einsum("ij,ij->i", self._velocity, self._velocity)).max())
        return state, end, speed * (min(moving_until, self.params.horizon_s) - start) + 1e-12

    def _held(self) -> HumanState:
        cached = self.__dict__.get("_held_state")
        if cached is None:
            shift = self._velocity * self.params.horizon_s
            cached = self._make(self.base.a_m + shift, self.base.b_m + shift, np.zeros_like(self._velocity))
            self.__dict__["_held_state"] = cached
        return cached

    def _make(self, a_m: np.ndarray, b_m: np.ndarray, velocity: np.ndarray | None) -> HumanState:
        if a_m.shape[0]:
            a_m, b_m = np.clip(a_m, self._lo, self._hi), np.clip(b_m, self._lo, self._hi)
        return HumanState(a_m, b_m, self.base.radius_m, STAMP_S, velocity, self.base.names)


def _clamp_speed(velocity_m_s: np.ndarray, max_speed_m_s: float) -> np.ndarray:
    v = np.asarray(velocity_m_s, dtype=float)
    speed = np.sqrt(np.einsum("ij,ij->i", v, v))
    scale = np.where(speed > max_speed_m_s, max_speed_m_s / np.maximum(speed, 1e-300), 1.0)
    return v * scale[:, None]


def forecast_human(human: HumanState, params: HumanModelParams, velocity_m_s: np.ndarray | None = None
                   ) -> HumanForecast:
    """The forecast of ``human`` under ``params.name``.

    ``velocity_m_s`` (K, 3) overrides the state's own velocity (e.g. an estimate from two
    snapshots when the tracker sends none); the stationary model ignores velocities.
    """
    if params.name == "stationary":
        return HumanForecast("stationary", human, None, params)
    v = velocity_m_s if velocity_m_s is not None else human.velocity_m_s
    if v is not None and np.shape(v) != (human.n_parts, 3):
        raise ValueError(f"velocity_m_s has shape {np.shape(v)}, expected ({human.n_parts}, 3)")
    return HumanForecast("constant_velocity", human, None if v is None else np.asarray(v, dtype=float), params)


class VelocityEstimator:
    """Per-part velocity for a tracker that sends none: a constant-velocity Kalman filter per
    capsule end-point coordinate over successive human states (the snapshots, ~20 Hz).

    Measured (``benchmarks/predictor.py --models``): on the simulated operator at 20 Hz with 2 cm
    noise, extrapolating 0.5 s with a two-sample difference errs by 0.50 m rms (worse than not
    extrapolating, 0.26 m); with this filter's velocity by 0.16 m (the tracker's own velocity:
    0.09 m). It earns its place only there: a state that carries velocities is used as it is.
    The filter restarts when the parts change or after a gap of more than ``max_gap_s``.
    """

    def __init__(self, noise_m: float = 0.02, accel_m_s2: float = 3.0, max_gap_s: float = 1.0) -> None:
        self.noise_m, self.accel_m_s2, self.max_gap_s = noise_m, accel_m_s2, max_gap_s
        self._names: tuple[str, ...] | None = None
        self._stamp = math.nan
        self._x: np.ndarray | None = None  # (2, 2K, 3): position, velocity of every end point
        self._p: np.ndarray | None = None  # (2K, 3, 2, 2) covariances
        self.updates = 0

    def update(self, human: HumanState) -> np.ndarray | None:
        """Feed one state; the (K, 3) velocity estimate once two or more have been seen, else None."""
        z = np.concatenate((human.a_m, human.b_m)) if human.n_parts else np.zeros((0, 3))
        dt = human.stamp_s - self._stamp
        if self._x is None or human.names != self._names or z.shape != self._x.shape[1:] or not (
                0.0 < dt <= self.max_gap_s):
            if self._x is not None and human.names == self._names and dt == 0.0:
                return self._velocity()  # the same sample again
            self._names, self._stamp = human.names, human.stamp_s
            self._x = np.stack((z, np.zeros_like(z)))
            self._p = np.broadcast_to(np.diag([self.noise_m**2, 4.0]), (*z.shape, 2, 2)).copy()
            self.updates = 1
            return None
        f = np.array([[1.0, dt], [0.0, 1.0]])
        q = self.accel_m_s2**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
        x = np.einsum("ij,j...->i...", f, self._x)
        p = f @ self._p @ f.T + q
        gain = p[..., :, 0] / (p[..., 0, 0] + self.noise_m**2)[..., None]  # (2K, 3, 2)
        x = x + np.moveaxis(gain, -1, 0) * (z - x[0])
        self._p = p - gain[..., :, None] * p[..., 0, :][..., None, :]
        self._x, self._stamp = x, human.stamp_s
        self.updates += 1
        return self._velocity()

    def _velocity(self) -> np.ndarray | None:
        if self.updates < 2 or self._x is None:
            return None
        v = self._x[1]
        k = v.shape[0] // 2
        return 0.5 * (v[:k] + v[k:])


__all__ = ["HUMAN_MODELS", "STAMP_S", "HumanForecast", "HumanModelParams", "VelocityEstimator", "forecast_human"]
