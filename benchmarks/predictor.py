"""Predictor speed: one forecast of a 10 s remaining path with an intruding person, and what the table gains.

    .venv/bin/python benchmarks/predictor.py                 # the forecast table (a minute or two)
    .venv/bin/python benchmarks/predictor.py --repeat 3      # fewer repetitions
    .venv/bin/python benchmarks/predictor.py --with-loop 20  # + loop timing with the predictor at full load

The path: 9 waypoints, 10.19 s nominal — the arm works on the far side of the base for ~7 s, then
swings over to the left hand-over area and back. The person (issue 5: "an intruding person"):

- ``standing``: at the table front, reaching into the left area (stationary model);
- ``walking``: walking in from the shelf towards the left area at 1 m/s (constant-velocity model).

Each forecast runs from s = 0 at rest until the trigger rule fires (what the predictor process runs
per re-check) and, separately, to the end of the path or the horizon. Methods:

- ``straightforward``: ``SafetyScaler.scale`` (forward kinematics inside) on every step, no table;
- ``table``: the per-trajectory table, exact cutoffs (free cruise, free steps, fixed points);
- ``table+coarse``: the Python pass's default, with coarse steps (``predictor.coarse_step_s``) while the
  SSM bound holds α below ``predictor.coarse_alpha``;
- ``compiled``: the default (``predictor.engine = "compiled"``): the straightforward forecast (every step,
  exact, no skips) as one numba loop calling the scaler's own compiled kernel.

Times are wall-clock medians over ``--repeat`` runs on whatever machine runs this (say which and how
loaded when you quote them); "first" includes filling the table, later re-checks reuse it.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cellctl.config import parse_config  # noqa: E402

FAR_0 = (-0.5, -1.2, 1.9, -2.2708, -1.5708, 0.0)
FAR_1 = (0.9, -1.5, 1.6, -1.8, -1.5708, 0.0)
FAR_2 = (-0.2, -1.2, 1.9, -2.2708, -1.5708, 0.0)
SWEEP_A = (2.5416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
SWEEP_B = (3.7416, -1.2, 1.9, -2.2708, -1.5708, 0.0)
WAYPOINTS = (FAR_0, FAR_1, FAR_2, FAR_1, FAR_0, FAR_1, FAR_2, SWEEP_B, SWEEP_A)


def people():
    from cellctl.safety import HumanState

    def body(x, y, v=(0.0, 0.0, 0.0)):
        parts = {"torso": ([x, y, 0.1], [x - 0.07, y, 0.62], 0.2),
                 "head": ([x - 0.02, y, 0.73], [x - 0.02, y, 0.82], 0.12),
                 "right_forearm": ([x - 0.18, y - 0.15, 0.35], [x - 0.43, y, 0.15], 0.07)}
        return HumanState.capsules(parts, 0.0, velocity_m_s=np.tile(np.asarray(v, dtype=float), (3, 1)))

    return {"standing": (body(1.18, 0.45), "stationary", {}),
            "walking": (body(2.6, 1.35, v=(-0.84, -0.54, 0.0)), "constant_velocity", {"cv_horizon_s": 1.6})}


def _median_ms(values) -> float:
    return statistics.median(values) * 1e3


def bench_costs(config, repeat: int) -> dict:
    from cellctl.loop import model_from_config
    from cellctl.planning.path import JointPath
    from cellctl.safety import SafetyScaler

    model = model_from_config(config)
    path = JointPath.from_waypoints(np.array(WAYPOINTS), model.limits)
    kin = model.workspace()
    scaler = SafetyScaler.from_config(model, config)
    human = people()["standing"][0]
    point = path.at(7.5)

    def per_call(fn, n=400):
        best = math.inf
        for _ in range(max(3, repeat)):
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best = min(best, (time.perf_counter() - t0) / n)
        return best * 1e6

    return {
        "path.at": per_call(lambda: path.at(7.5)),
        "capsule_state (FK)": per_call(lambda: kin.capsule_state(point.q_rad)),
        "scaler.scale (FK + 9x3 pairs + LP)": per_call(lambda: scaler.scale(point.q_rad, point.dq_ds, point.dq_ds,
                                                                           human, 0.0)),
    }


def bench_forecasts(repeat: int, steps: tuple[float, ...]) -> list[dict]:
    from cellctl.loop import model_from_config
    from cellctl.planning.path import JointPath
    from cellctl.predictor import Forecaster, HumanModelParams, forecast_human

    rows = []
    for name, (human, model_name, extra) in people().items():
        for step in steps:
            config = parse_config({"predictor": {"human_model": model_name, "t_sim_s": step, **extra}})
            model = model_from_config(config)
            path = JointPath.from_waypoints(np.array(WAYPOINTS), model.limits)
            fc = Forecaster(model, config)
            hf = forecast_human(human, HumanModelParams.from_config(config))
            for method, kwargs in (("straightforward", {"cutoff": False, "coarse": False, "engine": "python"}),
                                   ("table", {"coarse": False, "engine": "python"}),
                                   ("table+coarse", {"engine": "python"}), ("compiled", {"engine": "compiled"})):
                if method == "straightforward" and step < 0.002 - 1e-12:
                    continue
                firsts, walls, result = [], [], None
                for k in range(repeat):
                    table = fc.table(path)
                    t0 = time.perf_counter()
                    result = fc.run(table, 0.0, np.zeros(6), hf, **kwargs)
                    firsts.append(time.perf_counter() - t0)
                    if method not in ("straightforward", "compiled"):
                        t0 = time.perf_counter()
                        result = fc.run(table, 0.0, np.zeros(6), hf, **kwargs)  # a re-check: the table is filled
                        walls.append(time.perf_counter() - t0)
                    else:
                        walls.append(firsts[-1])
                    if k == 0:
                        full = fc.run(fc.table(path), 0.0, np.zeros(6), hf, run_to_end=True, **kwargs)
                wall = statistics.median(walls)
                rows.append({
                    "person": name, "model": model_name, "t_sim_ms": step * 1e3, "method": method,
                    "verdict": result.status, "fired_at_s": result.fired_at_s, "t_virt_s": result.t_virt_s,
                    "slowdown_in_s": result.slowdown_in_s, "scaler_calls": result.scaler_calls,
                    "steps": result.steps, "first_ms": _median_ms(firsts), "recheck_ms": wall * 1e3,
                    "speed_x": result.t_virt_s / wall, "table_points": result.extra["table_points"],
                    "full_t_virt_s": full.t_virt_s, "full_status": full.status, "full_ms": full.wall_s * 1e3,
                })  # fmt: skip
                print(_fmt(rows[-1]), flush=True)
    return rows


HEADER = (f"{'person':<9} {'t_sim':>5} {'method':<15} {'verdict':<9} {'fires@':>7} {'slow@':>6} {'calls':>6} "
          f"{'steps':>6} {'first':>8} {'recheck':>8} {'×real':>7} {'full T_virt':>11}")


def _fmt(r: dict) -> str:
    fired = f"{r['fired_at_s']:.3f}" if r["fired_at_s"] is not None else "-"
    return (f"{r['person']:<9} {r['t_sim_ms']:>3.0f}ms {r['method']:<15} {r['verdict']:<9} {fired:>7} "
            f"{r['slowdown_in_s']:>6.2f} {r['scaler_calls']:>6} {r['steps']:>6} {r['first_ms']:>6.1f}ms "
            f"{r['recheck_ms']:>6.1f}ms {r['speed_x']:>7.0f} {r['full_t_virt_s']:>7.2f} ({r['full_status']})")


# ---------------------------------------------------------------------------------- loop under predictor load
def loop_with_predictor(seconds: float) -> dict:
    """Loop timing (in-process simulator paced in real time, the demo operator) without and with the
    predictor process at full load: the straightforward forecast (no table, no coarse steps) re-run on
    every snapshot (50 Hz) and never warning, so the process is never idle."""
    from cellctl.loop import LoopProcess
    from cellctl.messages import LoopCommand
    from cellctl.predictor.process import PredictorProcess
    from cellctl.telemetry import timing_figures

    config = parse_config({"loop": {"snapshot_rate_hz": 50.0},
                           "predictor": {"recheck_rate_hz": 100.0, "cutoff": False, "coarse_step_s": 0.0,
                                         "min_loss_s": 600.0, "relative_threshold": 10.0}})
    out = {}
    for phase in ("without", "with"):
        proc = LoopProcess(config, "sim", {"realtime": True, "q0_rad": np.array(SWEEP_A)}, human_source="sim")
        pred = None
        try:
            proc.start()
            if phase == "with":
                pred = PredictorProcess(config, proc.channels.snapshots, proc.channels.warnings)
                pred.start()
            reader = proc.reader()
            targets = (SWEEP_B, SWEEP_A, FAR_1, SWEEP_A)
            cols = {"period_s": [], "compute_s": [], "dt_s": []}
            moving = True
            proc.send(LoopCommand("path", time.monotonic(), waypoints_rad=(targets[0],)))
            legs, warm_until, end = 0, time.monotonic() + 5.0, time.monotonic() + 5.0 + seconds
            recording = False
            while time.monotonic() < end:
                if not recording and time.monotonic() >= warm_until:  # after start-up (spawn, imports, compiles)
                    reader.cursor, recording = reader.head, True
                time.sleep(0.2)
                for event in proc.poll_events():
                    if event.kind == "state" and event.state == "idle":
                        moving = False
                if not moving:
                    legs += 1
                    proc.send(LoopCommand("path", time.monotonic(), waypoints_rad=(targets[legs % len(targets)],)))
                    moving = True
                rows = reader.read_new()
                if recording:
                    for k in cols:
                        cols[k].append(rows.col(k).copy())
            arrays = {k: np.concatenate(v) for k, v in cols.items()}
            out[phase] = timing_figures(arrays["period_s"], arrays["compute_s"], arrays["dt_s"])
            out[phase]["legs"] = legs
        finally:
            if pred is not None:
                try:
                    with open(f"/proc/{pred.pid}/stat") as f:
                        fields = f.read().rsplit(")", 1)[1].split()
                    out["predictor_cpu_s"] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
                except (OSError, IndexError, ValueError):
                    pass
                pred.stop()
            proc.shutdown()
            proc.close()
    return out


# ---------------------------------------------------------------------------------- person models
def kalman_velocity(points: np.ndarray, dt: float, noise_m: float, accel_m_s2: float = 3.0) -> tuple:
    """A constant-velocity Kalman filter per coordinate over (N, ...) noisy positions: (positions, velocities)."""
    f = np.array([[1.0, dt], [0.0, 1.0]])
    q = accel_m_s2**2 * np.array([[dt**4 / 4, dt**3 / 2], [dt**3 / 2, dt**2]])
    r = noise_m**2
    shape = points.shape[1:]
    x = np.stack((points[0], np.zeros(shape)))  # (2, ...)
    p = np.broadcast_to(np.diag([r, 1.0]), (*shape, 2, 2)).copy()
    pos, vel = [x[0].copy()], [x[1].copy()]
    for z in points[1:]:
        x = np.einsum("ij,j...->i...", f, x)
        p = f @ p @ f.T + q
        s_ = p[..., 0, 0] + r
        k = p[..., :, 0] / s_[..., None]  # (..., 2)
        innov = z - x[0]
        x = x + np.moveaxis(k, -1, 0) * innov
        p = p - k[..., :, None] * p[..., 0, :][..., None, :]
        pos.append(x[0].copy())
        vel.append(x[1].copy())
    return np.array(pos), np.array(vel)


def bench_person_models(seconds: float = 60.0, rate_hz: float = 20.0, noise_m: float = 0.02) -> list[dict]:
    """Prediction error of the person models on the simulated operator (demo and random scenes) with tracker noise."""
    from sim_backend.operator import demo_scene, random_scene

    rng = np.random.default_rng(7)
    dt = 1.0 / rate_hz
    rows = []
    for scene_name, scene in (("demo", demo_scene()), ("random", random_scene(3, seconds))):
        times = np.arange(0.0, seconds, dt)
        samples = [scene.sample(t) for t in times]
        truth = np.array([np.concatenate((smp.a_m, smp.b_m)) for smp in samples])  # (N, 12, 3)
        v_tracker = np.array([np.concatenate((smp.velocity_m_s, smp.velocity_m_s)) for smp in samples])
        measured = truth + rng.normal(0.0, noise_m, truth.shape)
        v_diff = np.vstack((np.zeros((1, *truth.shape[1:])), np.diff(measured, axis=0) / dt))
        kf_pos, kf_vel = kalman_velocity(measured, dt, noise_m)
        for horizon in (0.5, 1.0):
            k = int(round(horizon / dt))
            future = truth[k:]
            models = {
                "stationary": measured[:-k],
                "cv, tracker velocity": measured[:-k] + _clamp(v_tracker[:-k]) * horizon,
                "cv, 2-sample difference": measured[:-k] + _clamp(v_diff[:-k]) * horizon,
                "cv, Kalman filter": kf_pos[:-k] + _clamp(kf_vel[:-k]) * horizon,
                "cv, Kalman velocity only": measured[:-k] + _clamp(kf_vel[:-k]) * horizon,
            }
            for name, pred in models.items():
                err = np.linalg.norm(pred - future, axis=-1)
                moving = np.linalg.norm(v_tracker[:-k], axis=-1) > 0.2
                rows.append({"scene": scene_name, "horizon_s": horizon, "model": name, "rms_m": float(np.sqrt(
                    np.mean(err**2))), "p95_m": float(np.percentile(err, 95)), "moving_rms_m": float(np.sqrt(
                    np.mean(err[moving] ** 2))) if moving.any() else math.nan})  # fmt: skip
    return rows


def _clamp(v: np.ndarray, max_speed: float = 1.6) -> np.ndarray:
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    return v * np.minimum(1.0, max_speed / np.maximum(speed, 1e-12))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5, help="runs per figure (median)")
    parser.add_argument("--steps", default="0.002,0.01", help="virtual steps t_sim to measure, seconds")
    parser.add_argument("--models", action="store_true", help="also measure the person models' prediction error")
    parser.add_argument("--forecasts", action=argparse.BooleanOptionalAction, default=True,
                        help="measure the forecasts (default on)")
    parser.add_argument("--with-loop", type=float, default=0.0, metavar="S",
                        help="also measure the loop's timing without/with the predictor at full load, S s each")
    args = parser.parse_args(argv)
    config = parse_config({})
    rows = []
    if args.forecasts:
        print("per call (best of runs):")
        for name, us in bench_costs(config, args.repeat).items():
            print(f"  {name:<40} {us:8.1f} µs")
        print("\none forecast from s = 0, 10.19 s remaining (until the rule fires; 'full' = to the end/horizon):")
        print(HEADER)
        rows = bench_forecasts(args.repeat, tuple(float(x) for x in args.steps.split(",")))
    for person in ("standing", "walking"):
        base = [r for r in rows if r["person"] == person and r["method"] == "straightforward" and r["t_sim_ms"] == 2]
        best = [r for r in rows if r["person"] == person and r["method"] == "table+coarse" and r["t_sim_ms"] == 2]
        table = [r for r in rows if r["person"] == person and r["method"] == "table" and r["t_sim_ms"] == 2]
        comp = [r for r in rows if r["person"] == person and r["method"] == "compiled" and r["t_sim_ms"] == 2]
        if base and best and table:
            print(f"  {person}: table gains {base[0]['recheck_ms'] / table[0]['recheck_ms']:.1f}× (exact), "
                  f"table+coarse {base[0]['recheck_ms'] / best[0]['recheck_ms']:.1f}× over the straightforward step")
        if base and comp:
            print(f"  {person}: the compiled loop (every step, exact) gains "
                  f"{base[0]['recheck_ms'] / comp[0]['recheck_ms']:.1f}× over the Python straightforward step")
    if args.models:
        print("\nperson models on the simulated operator, 20 Hz samples (the snapshot rate) with 2 cm tracker noise "
              "(error of the predicted capsule end points):")
        print(f"  {'scene':<7} {'horizon':>7} {'model':<26} {'rms':>7} {'p95':>7} {'rms moving':>10}")
        for r in bench_person_models():
            print(f"  {r['scene']:<7} {r['horizon_s']:>6.1f}s {r['model']:<26} {r['rms_m']:>6.3f}m {r['p95_m']:>6.3f}m "
                  f"{r['moving_rms_m']:>9.3f}m")
    if args.with_loop > 0:
        print(f"\nloop timing, in-process simulator paced in real time, {args.with_loop:g} s per phase:")
        figures = loop_with_predictor(args.with_loop)
        if "predictor_cpu_s" in figures:
            print(f"  (the predictor process used {figures['predictor_cpu_s']:.1f} s of CPU in its "
                  f"{args.with_loop:g} s phase)")
        for phase, f in figures.items():
            if not isinstance(f, dict) or "legs" not in f:
                continue
            print(f"  predictor {phase:<7}: period p50 {f.get('period_p50_us', math.nan):.0f} µs, "
                  f"p99 {f.get('period_p99_us', math.nan):.0f}, p99.9 {f.get('period_p999_us', math.nan):.0f}, "
                  f"max {f.get('period_max_us', math.nan):.0f}; compute p50 {f.get('compute_p50_us', math.nan):.0f} "
                  f"µs, p99 {f.get('compute_p99_us', math.nan):.0f}; overruns {f.get('overruns', 0)}; "
                  f"{f.get('samples', 0)} ticks, {f['legs']} legs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
