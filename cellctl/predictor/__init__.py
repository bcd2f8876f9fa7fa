"""The predictive simulator (paper §IV-B, Algorithm 2; reference/safety.md §7; docs/predictor.md).

A virtual robot rolls the rest of the current path with the loop's own safety function and a
predicted person, much faster than real time, and warns the operator once per trajectory when
the forecast slowdown costs enough time to be worth saying.

- :mod:`~cellctl.predictor.forecast`: one pass of Algorithm 2 (:class:`Forecaster`);
- :mod:`~cellctl.predictor.table`: the per-trajectory table in s and the exact cutoff;
- :mod:`~cellctl.predictor.humans`: how the predicted person moves;
- :mod:`~cellctl.predictor.trigger`: ``checkTime``, the trigger rule and the lead window;
- :mod:`~cellctl.predictor.warning`: the warning's content;
- :mod:`~cellctl.predictor.service`: snapshots → forecasts → one warning per trajectory;
- :mod:`~cellctl.predictor.process`: the predictor process;
- :mod:`~cellctl.predictor.scenario` and :mod:`~cellctl.predictor.cli`: ``cellctl predict``.
"""

from cellctl.predictor.forecast import Forecaster, ForecastResult, Slowdown, TimelinePoint
from cellctl.predictor.humans import HumanForecast, HumanModelParams, forecast_human
from cellctl.predictor.service import PredictorService
from cellctl.predictor.table import PathTable
from cellctl.predictor.trigger import TriggerRule
from cellctl.predictor.warning import WarningParams, compose_warning

__all__ = [
    "ForecastResult",
    "Forecaster",
    "HumanForecast",
    "HumanModelParams",
    "PathTable",
    "PredictorService",
    "Slowdown",
    "TimelinePoint",
    "TriggerRule",
    "WarningParams",
    "compose_warning",
    "forecast_human",
]
