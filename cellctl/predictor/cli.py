"""``cellctl predict SCENARIO``: one forecast of a scenario file, printed for tuning the trigger.

    cellctl predict scenario.toml                    # the α timeline, the verdict and the warning
    cellctl predict scenario.toml --model constant_velocity --step 0.01
    cellctl predict scenario.toml --actual           # and the loop's own run in the in-process simulator
    cellctl predict scenario.toml --json             # everything as one JSON object

The forecast runs to the end of the path (or the horizon) so that the timeline and the total
predicted loss are complete; the verdict is the one the predictor process would have reached
(it stops at the moment the rule fires). The scenario format is in :mod:`cellctl.predictor.scenario`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.config import ConfigError, parse_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scenario", metavar="SCENARIO", help="scenario file (.toml or .json)")
    parser.add_argument("--config", metavar="FILE", help="cellctl.toml (the scenario's [config] goes over it)")
    parser.add_argument("--model", choices=("stationary", "constant_velocity"),
                        help="human model (predictor.human_model)")
    parser.add_argument("--step", type=float, metavar="S", help="virtual step t_sim in seconds (predictor.t_sim_s)")
    parser.add_argument("--no-cutoff", action="store_true", help="evaluate every step (the straightforward forecast)")
    parser.add_argument("--horizon", type=float, metavar="S",
                        help="virtual seconds to look ahead (predictor.horizon_s)")
    parser.add_argument("--every", type=float, default=0.25, metavar="S",
                        help="timeline resolution in virtual seconds (default 0.25; 0: every evaluated step)")
    parser.add_argument("--actual", action="store_true",
                        help="also run the control loop in the in-process simulator with the scripted person")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def build_config(scenario, args: argparse.Namespace):
    from cellctl.predictor.scenario import merge_config

    base: dict[str, Any] = {}
    if args.config:
        try:
            base = tomllib.loads(Path(args.config).read_text())
        except OSError as exc:
            raise ConfigError(args.config, f"cannot read ({exc.strerror or exc})") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(args.config, f"not valid TOML: {exc}") from None
    raw = merge_config(base, scenario.config)
    predictor = dict(raw.get("predictor", {}))
    if args.model:
        predictor["human_model"] = args.model
    if args.step is not None:
        predictor["t_sim_s"] = args.step
    if args.no_cutoff:
        predictor["cutoff"] = False
    if args.horizon is not None:
        predictor["horizon_s"] = args.horizon
    raw["predictor"] = predictor
    return parse_config(raw)


def forecast_scenario(scenario, config, record: bool = True, run_to_end: bool = True):
    """``(result, table, warning or None, human forecast)`` for a scenario, as the predictor computes them."""
    from cellctl.loop import model_from_config
    from cellctl.planning.path import JointPath
    from cellctl.predictor.forecast import Forecaster
    from cellctl.predictor.humans import HumanModelParams, forecast_human
    from cellctl.predictor.warning import WarningParams, compose_warning

    model = model_from_config(config)
    path = JointPath.from_waypoints(scenario.waypoints_rad, model.limits)
    fc = Forecaster(model, config)
    table = fc.table(path)
    s0 = min(max(scenario.s, 0.0), path.duration_s)
    if scenario.qd_rad_s is not None:
        qd0 = scenario.qd_rad_s
    else:
        qd0 = np.zeros(6) if s0 <= 0.0 else path.at(s0).dq_ds
    human = scenario.person.state_at(0.0)
    hf = forecast_human(human, HumanModelParams.from_config(config))
    result = fc.run(table, s0, qd0, hf, record=record, run_to_end=run_to_end)
    warning = None
    if result.fired_at_s is not None:
        warning = compose_warning(result, table, path.trajectory_id, WarningParams.from_config(config), human)
    return result, table, warning, hf


def actual_run(scenario, config, max_s: float):
    """The loop on the in-process simulator with the scenario's person: ``(duration_s, cell run, trajectory id)``."""
    from cellctl.predictor.scenario import PersonSource
    from cellctl.predictor.validate import VirtualCell

    cell = VirtualCell(config, scenario.waypoints_rad[0], PersonSource(scenario.person, config.predictor.human_rate_hz),
                       predictor=False)
    try:
        cell.submit_path(scenario.waypoints_rad[1:], trajectory_id=1)
        cell.run_until(lambda c: c.trajectory_done(1), max_s)
        return cell.run.duration_s(1, cell.period_s), cell.run, 1
    finally:
        cell.close()


def _timeline_rows(result, every_s: float) -> list[dict[str, Any]]:
    """Timeline points every ``every_s`` of virtual time, and where α moves by 0.1 or the limit changes."""
    rows, next_t, last_kind, last_alpha = [], -math.inf, None, math.nan
    for p in result.timeline:
        changed = (p.limited_by != last_kind and p.alpha < 0.999) or not abs(p.alpha - last_alpha) < 0.1
        if every_s <= 0.0 or p.t_virt_s >= next_t or changed or p is result.timeline[-1]:
            rows.append({"t_virt_s": p.t_virt_s, "s": p.s, "alpha": p.alpha, "limited_by": p.limited_by,
                         "pair": f"{p.robot_part}~{p.human_part}" if p.robot_part else "",
                         "min_separation_m": p.min_separation_m if math.isfinite(p.min_separation_m) else None,
                         "kind": p.kind, "steps": p.steps})
            if p.t_virt_s >= next_t:
                next_t = p.t_virt_s + every_s
            last_alpha = p.alpha
        last_kind = p.limited_by
    return rows


def _jsonable(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    return value


def main(args: argparse.Namespace) -> int:
    from cellctl.predictor.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
        config = build_config(scenario, args)
    except (ScenarioError, ConfigError) as exc:
        print(f"cellctl predict: {exc}", file=sys.stderr)
        return 2
    try:
        result, table, warning, hf = forecast_scenario(scenario, config)
    except ValueError as exc:  # e.g. a waypoint outside the joint limits
        print(f"cellctl predict: {exc}", file=sys.stderr)
        return 2
    # the predictor process stops where the rule fires: time that pass alone
    pass_result = None
    if result.fired_at_s is not None:
        pass_result = forecast_scenario(scenario, config, record=False, run_to_end=False)[0]
    actual = None
    if args.actual:
        if scenario.s > 0.0:
            print("cellctl predict: --actual needs a scenario that starts at s = 0", file=sys.stderr)
            return 2
        started = time.perf_counter()
        duration, _run, _tid = actual_run(scenario, config, max_s=3.0 * table.s_end + 10.0)
        actual = {"duration_s": duration, "wall_s": time.perf_counter() - started}
    rows = _timeline_rows(result, args.every)
    out = {
        "scenario": scenario.name,
        "path": {"waypoints": len(scenario.waypoints_rad), "duration_s": table.s_end, "s0": result.s0},
        "predictor": dataclasses.asdict(config.predictor),
        "human": {"model": hf.name, "parts": list(hf.base.names), "moving": hf.moving},
        "timeline": rows,
        "result": {k: v for k, v in dataclasses.asdict(result).items() if k not in ("timeline", "slowdown")},
        "fired": result.fired_at_s is not None,
        "warning": dataclasses.asdict(warning) if warning is not None else None,
        "until_fire": None if pass_result is None else {"wall_s": pass_result.wall_s, "steps": pass_result.steps,
                                                        "steps_evaluated": pass_result.steps_evaluated},
        "actual": actual,
    }
    if args.json:
        print(json.dumps(_jsonable(out), indent=2))
        return 0
    _print_text(out, result, warning)
    return 0


def _print_text(out: dict, result, warning) -> None:
    p = out["predictor"]
    print(f"scenario {out['scenario']}: path of {out['path']['waypoints']} waypoints, "
          f"{out['path']['duration_s']:.3f} s "
          f"nominal, robot at s = {out['path']['s0']:.3f} s; person {', '.join(out['human']['parts'])} "
          f"({out['human']['model']}{', moving' if out['human']['moving'] else ''})")
    print(f"forecast: t_sim {p['t_sim_s'] * 1e3:g} ms, cutoff {'on' if p['cutoff'] else 'off'}, rule: loss > "
          f"max({p['relative_threshold']:g}·T_rem, {p['min_loss_s']:g} s) [{p['check']}], lead ≤ {p['max_lead_s']:g} s")
    print(f"{'T_virt[s]':>9} {'s[s]':>7} {'α':>6}  {'limited by':<16} {'pair':<24} {'sep[m]':>6}  note")
    for r in out["timeline"]:
        sep = f"{r['min_separation_m']:.2f}" if r["min_separation_m"] is not None else "-"
        note = {"cruise": f"{r['steps']} steps free at α = 1", "hold": f"held {r['steps']} steps",
                "certified": f"{r['steps']} steps certified α = 1", "coarse": "coarse step",
                "free": "no pair can bind"}.get(r["kind"], "")
        print(f"{r['t_virt_s']:9.3f} {r['s']:7.3f} {r['alpha']:6.3f}  {r['limited_by']:<16} {r['pair']:<24} {sep:>6}  "
              f"{note}")
    t_rem, t_virt = result.t_rem_s, result.t_virt_s
    ended = "reached the end" if result.completed else f"stopped at the horizon ({p['horizon_s']:g} s)"
    print(f"virtual robot {ended}: T_virt {t_virt:.3f} s for T_rem {t_rem:.3f} s "
          f"(loss {t_virt - t_rem if result.completed else result.delay_s:.3f} s), min α {result.min_alpha:.3f}")
    if result.fired_at_s is None:
        print(f"verdict: no warning (loss stays ≤ threshold {result.threshold_s:.3f} s)")
    else:
        verdict = "WARN" if result.status == "warn" else "fires, but deferred (slowdown beyond max_lead_s)"
        print(f"verdict: {verdict} at T_virt {result.fired_at_s:.3f} s (loss passed {result.threshold_s:.3f} s)")
    if warning is not None:
        print(f"warning: \"{warning.text}\"")
        print(f"  slowdown in {warning.slowdown_in_s:.2f} s at s = {warning.s_slowdown:.3f} s; "
              f"{warning.robot_part or '?'} ~ {warning.human_part or '?'}"
              f"{' near ' + repr(warning.near_area) if warning.near_area else ''}; min separation "
              f"{warning.min_separation_m:.2f} m; lost {warning.seconds_lost:.2f} s; action {warning.suggested_action}")
    steps = (f"{result.scaler_calls} scaler calls for {result.steps} steps: {result.steps_evaluated} evaluated, "
             f"{result.steps_free} free, {result.steps_coarse} coarse, {result.steps_certified} certified in "
             f"{result.certificates} batches, {result.steps_skipped} skipped")
    print(f"cost: {steps}; {result.wall_s * 1e3:.1f} ms wall for the whole timeline "
          f"({t_virt / max(result.wall_s, 1e-9):.0f}× real time); table {result.extra['table_points']} points")
    if out["until_fire"] is not None:
        u = out["until_fire"]
        print(f"  until the rule fires (what the predictor process runs): {u['wall_s'] * 1e3:.1f} ms, "
              f"{u['steps']} steps ({u['steps_evaluated']} evaluated)")
    if out["actual"] is not None:
        a = out["actual"]
        if a["duration_s"] is None:
            print("actual run (loop + in-process simulator): did not finish the path")
        else:
            dev = 100.0 * (t_virt - a["duration_s"]) / a["duration_s"] if result.completed else math.nan
            print(f"actual run (loop + in-process simulator, the person as scripted): {a['duration_s']:.3f} s; "
                  f"forecast {t_virt:.3f} s ({dev:+.1f} %)")


__all__ = ["actual_run", "add_arguments", "build_config", "forecast_scenario", "main"]
