"""Loop timing against `cellctl sim` over loopback, idle and under load; the in-process simulator's speed.

    .venv/bin/python benchmarks/loop.py                 # 60 s per phase (the issue's figure)
    .venv/bin/python benchmarks/loop.py --seconds 10    # a quick look

The cell is the demo's (``cellctl demo``): a simulated UR10e in its own process on ephemeral
loopback ports, the control loop over RTDE following the demo path back and forth, the web API,
the predictor and the perception (fusion) process (``--no-predictor`` / ``--no-fusion`` leave them
out, for a comparison), and the scripted operator over the UDP human feed. Two phases are measured from the loop's own
telemetry (period = time between state arrivals, compute = state arrival to command sent):

(a) idle: nothing else to do;
(b) loaded: a separate process sends ``--http-rate`` requests/s to ``GET /v1/status`` of the web
    process (bounded: a fixed rate, not a flood), and ``--burners`` processes spin the CPU.

Then the in-process simulator in virtual time: the simulator alone (read + speedj per cycle)
and the whole loop on it (safety scaling, path tracking, the simulated operator), as multiples
of real time. Targets (issue 4): no missed cycle, period p99.9 within ±200 µs of 2 ms, compute
p99 ≤ 300 µs, in-process simulator ≥ 20× real time.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cellctl.config import CellConfig, load_config  # noqa: E402
from cellctl.telemetry import TelemetryReader, timing_figures  # noqa: E402

TOKEN = "bench-token-0123456789abcdef"


# ---------------------------------------------------------------------------------- load
def _http_load(url: str, rate_hz: float, stop_at: float, results: Any, workers: int = 8) -> None:
    """``rate_hz`` GET /v1/status in all, from ``workers`` paced threads (a slow answer does not cut the rate)."""
    import httpx

    latencies: list[float] = []
    errors = [0]
    lock = threading.Lock()

    def worker(offset_s: float) -> None:
        period = workers / rate_hz
        next_s = time.monotonic() + offset_s
        with httpx.Client(headers={"Authorization": f"Bearer {TOKEN}"}, timeout=5.0) as client:
            while time.monotonic() < stop_at:
                time.sleep(max(0.0, next_s - time.monotonic()))
                start = time.perf_counter()
                try:
                    ok = client.get(f"{url}/v1/status").status_code == 200
                except httpx.HTTPError:
                    ok = False
                with lock:
                    latencies.append(time.perf_counter() - start)
                    errors[0] += not ok
                next_s = max(next_s + period, time.monotonic() - period)  # no burst after a stall

    threads = [threading.Thread(target=worker, args=(i / rate_hz,)) for i in range(workers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    results.put((latencies, errors[0]))


def _burn(stop_at: float) -> None:
    a = np.random.default_rng(0).standard_normal((120, 120))
    while time.monotonic() < stop_at:
        a = np.tanh(a @ a.T * 1e-2)


# ---------------------------------------------------------------------------------- phases
class Recorder:
    """Copies the loop's telemetry every 0.25 s (the ring holds ~8 s) into per-phase arrays."""

    def __init__(self, reader: TelemetryReader) -> None:
        self.reader = reader
        self.phase: str | None = None
        self.columns: dict[str, dict[str, list[np.ndarray]]] = {}
        self.lost = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self.reader.cursor = self.reader.head
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.25):
            self.drain()

    def drain(self) -> None:
        rows = self.reader.read_new()
        self.lost += rows.lost
        if self.phase is None or not len(rows):
            return
        store = self.columns.setdefault(self.phase, {})
        for name in ("period_s", "compute_s", "dt_s", "skipped_packages", "state"):
            store.setdefault(name, []).append(rows.col(name).copy())

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()
        self.drain()

    def figures(self, phase: str) -> dict[str, Any]:
        cols = {k: np.concatenate(v) for k, v in self.columns.get(phase, {}).items()}
        if not cols:
            return {}
        fig = timing_figures(cols["period_s"], cols["compute_s"], cols["dt_s"])
        fig["missed_cycles"] = int(np.nansum(cols["skipped_packages"]))
        fig["moving_fraction"] = float(np.mean(cols["state"] == 1))
        return fig


def run_cell_phases(args: argparse.Namespace, config: CellConfig) -> dict[str, Any]:
    from cellctl.demo import ChildProcess, _publisher_main, _simulator_main
    from cellctl.run import DEFAULT_CYCLE_RAD, SWEEP_A_RAD, Cell, RunOptions, run_cell

    results: dict[str, Any] = {"loadavg": " ".join(f"{v:.1f}" for v in os.getloadavg())}
    options = RunOptions(
        config=config, backend="ur", human_source="udp", human_options={"port": 0, "bind_host": "127.0.0.1"},
        web_port=0, cycle_rad=DEFAULT_CYCLE_RAD, status_interval_s=0.0, web_tokens={TOKEN: {"viewer"}},
        program="benchmarks/loop.py", predictor=not args.no_predictor, fusion=not args.no_fusion,
    )  # fmt: skip
    sim = ChildProcess("simulator", _simulator_main, (config, SWEEP_A_RAD))

    def before_start(cell: Cell) -> None:
        ports = sim.start()
        cell.add_part(sim)
        options.robot_label = f"simulated UR10e, RTDE {ports['host']}:{ports['rtde']}"
        if args.sim_priority > 0:  # the simulator stands in for the robot's own controller hardware: its clock
            try:
                for tid in os.listdir(f"/proc/{sim.pid}/task"):  # every thread: the controller runs in one
                    os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(args.sim_priority))
                results["sim_priority"] = f"SCHED_FIFO {args.sim_priority}"
            except OSError as exc:
                results["sim_priority"] = f"normal (SCHED_FIFO refused: {exc})"
        robot = dataclasses.replace(config.robot, host=ports["host"], rtde_port=ports["rtde"],
                                    dashboard_port=ports["dashboard"], script_port=ports["secondary"])  # fmt: skip
        options.config = dataclasses.replace(config, robot=robot)
        options.backend_options["host"] = ports["host"]

    def after_start(cell: Cell) -> None:
        publisher = ChildProcess("operator publisher", _publisher_main, (cell.relay.feed.address, "demo", 0, 50.0))
        publisher.start()
        cell.add_part(publisher)
        threading.Thread(target=phases, args=(cell,), daemon=True).start()

    def phases(cell: Cell) -> None:
        try:
            recorder = Recorder(cell.loop.reader())
            recorder.start()
            time.sleep(args.warmup)
            results["realtime"] = cell.loop.reader().realtime()
            recorder.phase = "idle"
            time.sleep(args.seconds)
            recorder.drain()
            recorder.phase = None
            ctx = multiprocessing.get_context("spawn")
            stop_at = time.monotonic() + args.seconds + 1.0
            queue = ctx.Queue()
            load = [ctx.Process(target=_http_load, args=(cell.web.url, args.http_rate, stop_at, queue), daemon=True)]
            load += [ctx.Process(target=_burn, args=(stop_at,), daemon=True) for _ in range(args.burners)]
            for p in load:
                p.start()
            time.sleep(1.0)  # let the load settle
            recorder.phase = "loaded"
            time.sleep(args.seconds)
            recorder.drain()
            recorder.phase = None
            latencies, errors = queue.get(timeout=30.0)
            for p in load:
                p.join(10.0)
            recorder.stop()
            results["idle"], results["loaded"] = recorder.figures("idle"), recorder.figures("loaded")
            p50, p99 = np.percentile(latencies, [50, 99]) * 1e3 if latencies else (math.nan, math.nan)
            results["http"] = {"requests": len(latencies), "errors": errors, "p50_ms": p50, "p99_ms": p99}
            results["telemetry_rows_lost"] = recorder.lost
        except Exception as exc:  # reported in the table
            results["error"] = f"{type(exc).__name__}: {exc}"
        finally:
            cell.stop_reason = "benchmark done"
            cell.stop_requested.set()

    with open(os.devnull, "w") as quiet:
        options.out = quiet if not args.verbose else sys.stdout
        results["exit_status"] = run_cell(options, before_start, after_start)
    return results


# ---------------------------------------------------------------------------------- in-process speed
def inprocess_speed(config: CellConfig, virtual_s: float) -> dict[str, float]:
    from cellctl.loop import ControlLoop, model_from_config
    from cellctl.messages import LoopCommand
    from cellctl.run import DEFAULT_CYCLE_RAD, SWEEP_A_RAD
    from cellctl.safety import SafetyScaler
    from sim_backend.inprocess import InProcessBackend
    from sim_backend.operator import OperatorSource, demo_scene

    ticks = int(virtual_s / config.ssm.t_ctrl_s)
    backend = InProcessBackend.from_config(config, q0_rad=np.array(SWEEP_A_RAD))
    start = time.perf_counter()
    for _ in range(ticks):
        backend.read()
        backend.send_speedj(np.zeros(6), 5.0)
    sim_alone_s = time.perf_counter() - start
    backend.close()

    backend = InProcessBackend.from_config(config, q0_rad=np.array(SWEEP_A_RAD))
    model = model_from_config(config)
    scaler = SafetyScaler.from_config(model, config)
    loop = ControlLoop(config, backend, scaler, human_source=OperatorSource(demo_scene()), limits=model.limits,
                       clock="robot")  # fmt: skip
    legs = iter(int(i) % 2 for i in range(1, 10**6))

    def next_leg(lp: ControlLoop) -> bool:
        if lp.loop_state.name == "IDLE" and not lp._pending_plans:
            target = DEFAULT_CYCLE_RAD[next(legs)]
            lp.submit(LoopCommand("path", lp.now_s, source="bench", waypoints_rad=(target,)))
        return False

    start = time.perf_counter()
    loop.run(max_ticks=ticks, until=next_leg)
    loop_s = time.perf_counter() - start
    backend.close()
    return {
        "virtual_s": virtual_s,
        "sim_alone_x": virtual_s / sim_alone_s,
        "full_loop_x": virtual_s / loop_s,
        "loop_tick_us": loop_s / ticks * 1e6,
        "trajectories": loop._next_trajectory_id - 1,
    }


# ---------------------------------------------------------------------------------- report
def _row(name: str, f: dict[str, Any]) -> str:
    if not f:
        return f"{name:<8} (no data)"
    us = lambda key: f"{f.get(key, math.nan):8.0f}"  # noqa: E731
    return (f"{name:<8} {f['samples']:>7} {us('period_p50_us')} {us('period_p99_us')} {us('period_p999_us')} "
            f"{us('period_max_us')} {us('compute_p50_us')} {us('compute_p99_us')} {f.get('overruns', 0):>8} "
            f"{f.get('missed_cycles', 0):>7} {f.get('moving_fraction', 0) * 100:>6.0f}%")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="cellctl.toml")
    parser.add_argument("--seconds", type=float, default=60.0, help="length of each phase (default 60)")
    parser.add_argument("--warmup", type=float, default=3.0, help="seconds before the idle phase")
    parser.add_argument("--http-rate", type=float, default=200.0, help="GET /v1/status per second in phase (b)")
    parser.add_argument("--burners", type=int, default=1, help="CPU-spinning processes in phase (b)")
    parser.add_argument("--sim-priority", type=int, default=40,
                        help="SCHED_FIFO priority of the simulator process, below the loop's (0: normal)")  # fmt: skip
    parser.add_argument("--virtual", type=float, default=60.0, help="virtual seconds for the in-process speed")
    parser.add_argument("--skip-cell", action="store_true", help="only the in-process speed")
    parser.add_argument("--no-predictor", action="store_true", help="run the cell without the predictor process")
    parser.add_argument("--no-fusion", action="store_true", help="run the cell without the perception process")
    parser.add_argument("--verbose", action="store_true", help="show the cell's own output")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    voice = dataclasses.replace(config.voice, rate_limit_per_s=max(config.voice.rate_limit_per_s, 4 * args.http_rate),
                                rate_burst=max(config.voice.rate_burst, int(4 * args.http_rate)))  # fmt: skip
    config = dataclasses.replace(config, voice=voice)
    print(f"benchmarks/loop.py on {os.cpu_count()} cores ({os.uname().nodename}); phases of {args.seconds:g} s")
    if not args.skip_cell:
        res = run_cell_phases(args, config)
        if "error" in res or res.get("exit_status") != 0:
            print(f"cell benchmark failed: {res.get('error', 'a part of the cell died')} (exit status "
                  f"{res.get('exit_status')}; run with --verbose to see the cell's output)")  # fmt: skip
            return 1
        print(f"loop against `cellctl sim` over loopback RTDE, 500 Hz; loop real-time: {res.get('realtime')}; "
              f"simulator: {res.get('sim_priority', 'normal')}")  # fmt: skip
        print(f"other processes: web API, predictor {'off' if args.no_predictor else 'on'}, perception (fusion) "
              f"{'off' if args.no_fusion else 'on'}, operator publisher; load average before: {res.get('loadavg')}")
        print("phase      ticks  per p50  per p99 p99.9 us  per max  cmp p50  cmp p99 overruns  missed moving")
        print("                       (µs)     (µs)              (µs)     (µs)     (µs)")
        print(_row("idle", res.get("idle", {})))
        print(_row("loaded", res.get("loaded", {})))
        http = res.get("http", {})
        achieved = http.get("requests", 0) / (args.seconds + 1.0)  # the load ran 1 s longer than the phase
        print(f"load: {args.http_rate:g} req/s GET /v1/status asked, {achieved:.0f} req/s achieved, + {args.burners} "
              f"CPU burner(s): {http.get('errors')} errors, latency p50 {http.get('p50_ms', math.nan):.1f} ms, "
              f"p99 {http.get('p99_ms', math.nan):.1f} ms")  # fmt: skip
        if res.get("telemetry_rows_lost"):
            print(f"(telemetry rows lost by the recorder: {res['telemetry_rows_lost']})")
    speed = inprocess_speed(config, args.virtual)
    print(f"in-process simulator, {speed['virtual_s']:g} s of virtual time: simulator alone "
          f"{speed['sim_alone_x']:.0f}× real time; the whole loop on it (safety, tracking, operator) "
          f"{speed['full_loop_x']:.1f}× ({speed['loop_tick_us']:.0f} µs per tick, "
          f"{speed['trajectories']} trajectories)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
