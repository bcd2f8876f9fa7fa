"""``checkTime`` of Algorithm 2: when is a forecast slowdown worth a warning (safety.md §7.5).

The paper leaves "significantly exceeds" open. cellctl's rule has two parts, both required:

- relative: ``T_virt / T_rem > 1 + relative`` (ρ);
- absolute: ``T_virt − T_rem > min_loss_s`` (Δ), so that a short path near its end does not
  warn over a few tenths of a second.

Together: ``loss > max(ρ·T_rem, Δ)`` with ``loss = T_virt − T_rem``. When the test is made:

- ``projected`` (default): the virtual robot is never faster than nominal (α ≤ 1, ṡ_nom = 1), so
  its final ``T_virt`` is at least ``T_virt_now + (s_end − s_v)``, i.e. the final loss is at least the
  delay accumulated so far, ``T_virt_now − (s_v − s_0)``. The rule fires at the first step where
  that delay passes the threshold: the same verdict the elapsed test reaches, as early as it is
  certain (and a stuck α = 0 terminates after exactly ``threshold / t_sim`` steps).
- ``elapsed``: the paper's literal test, ``T_virt_now`` against the threshold.

Lead ("how far ahead a warning is worth giving"): a slowdown predicted to start more than
``max_lead_s`` ahead is not announced yet (the person may well move by then; a later re-check
will announce it); one starting in less than ``min_lead_s`` is still sent, flagged late.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

CHECKS = ("projected", "elapsed")


@dataclass(frozen=True)
class TriggerRule:
    relative: float = 0.2
    min_loss_s: float = 1.0
    check: str = "projected"
    max_lead_s: float = 15.0
    min_lead_s: float = 1.0

    def __post_init__(self) -> None:
        if self.check not in CHECKS:
            raise ValueError(f"predictor.check: {self.check!r} is not one of {', '.join(CHECKS)}")
        if not (self.relative >= 0.0 and self.min_loss_s >= 0.0 and self.max_lead_s >= 0.0 and self.min_lead_s >= 0.0):
            raise ValueError("trigger rule: thresholds and leads must be >= 0")

    @classmethod
    def from_config(cls, config) -> TriggerRule:
        p = config.predictor
        return cls(p.relative_threshold, p.min_loss_s, p.check, p.max_lead_s, p.min_lead_s)

    def loss_threshold_s(self, t_rem_s: float) -> float:
        """The loss above which the rule fires: ``max(ρ·T_rem, Δ)``."""
        return max(self.relative * max(t_rem_s, 0.0), self.min_loss_s)

    def fires(self, t_virt_s: float, delay_s: float, t_rem_s: float) -> bool:
        """The rule at one step: ``delay_s = T_virt − (s_v − s_0)`` (the loss so far)."""
        threshold = self.loss_threshold_s(t_rem_s)
        if self.check == "projected":
            return delay_s > threshold
        return t_virt_s - t_rem_s > threshold

    def steps_to_fire(self, t_virt_s: float, delay_s: float, t_rem_s: float, dt_s: float, alpha: float) -> int:
        """Steps at a constant α (0 or 1) after which :meth:`fires` first holds (a large int if never)."""
        threshold = self.loss_threshold_s(t_rem_s)
        if self.check == "projected":
            x0, rate = delay_s, (1.0 - alpha) * dt_s
        else:
            x0, rate = t_virt_s - t_rem_s, dt_s
        if x0 > threshold:
            return 0
        if rate <= 0.0:
            return 1 << 62
        n = max(0, int(math.floor((threshold - x0) / rate)))
        while n > 0 and x0 + (n - 1) * rate > threshold:  # rounding, both ways
            n -= 1
        while not x0 + n * rate > threshold:
            n += 1
        return n

    def lead_ok(self, slowdown_in_s: float) -> bool:
        return slowdown_in_s <= self.max_lead_s

    def is_late(self, slowdown_in_s: float) -> bool:
        return slowdown_in_s < self.min_lead_s


__all__ = ["CHECKS", "TriggerRule"]
