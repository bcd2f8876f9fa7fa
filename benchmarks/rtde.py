"""RTDE driver benchmark: decode time, CPU share of a 500 Hz client, received rate and largest gap.

    python benchmarks/rtde.py                      # starts the simulator in a subprocess, 30 s stream
    python benchmarks/rtde.py --duration 5
    python benchmarks/rtde.py --host 192.168.1.10  # a real controller (needs Remote Control)

1. Median decode time of one 60-field state package (ur_rtde's 58 default fields + 2), no sockets.
2. A URBackend client doing what the control loop does each cycle — ``read()`` (blocks on the
   controller) then ``send_speedj(0)`` — for ``--duration`` seconds: CPU share of this process,
   received package rate (newest + skipped), read rate, and the largest gap between packages in
   wall time and in robot time. The simulator runs in its own process so its CPU is not counted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cellctl.driver import codec as C  # noqa: E402
from cellctl.driver import fields as F  # noqa: E402

STATE_60 = (*F.UR_RTDE_DEFAULT_OUTPUTS, "safety_status", "elbow_position")

_SIM = textwrap.dedent(
    """
    import json, sys, time
    from sim_backend.server import SimServer
    with SimServer(rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0)) as sim:
        p = sim.ports
        print(json.dumps({"rtde": p.rtde, "dashboard": p.dashboard, "script": p.secondary}), flush=True)
        sys.stdin.read()
    """
)


def _sample_values(recipe: C.Recipe) -> list:
    values = []
    for i, t in enumerate(recipe.types):
        code, count, _ = F.TYPE_STRUCT[t]
        one = (0.1 * i) if code.endswith("d") else (True if code == "?" else i)
        values.append(tuple([one] * count) if count > 1 else one)
    return values


def bench_decode(repeats: int = 20000) -> dict:
    recipe = C.Recipe.for_outputs(1, STATE_60)
    payload = C.parse_package(recipe.encode(_sample_values(recipe))).payload
    samples = []
    decode = recipe.decode
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        decode(payload)
        samples.append(time.perf_counter_ns() - t0)
    samples.sort()
    return {
        "fields": len(recipe.names),
        "package_bytes": recipe.package_size,
        "median_us": statistics.median(samples) / 1000,
        "p99_us": samples[int(0.99 * len(samples))] / 1000,
    }


def bench_stream(host: str, ports: dict, duration_s: float) -> dict:
    from cellctl.driver.backend import URBackend

    backend = URBackend(host, rtde_port=ports["rtde"], dashboard_port=ports["dashboard"],
                        script_port=ports["script"], watchdog_hz=10.0, read_timeout_s=2.0)  # fmt: skip
    zero = np.zeros(6)
    try:
        backend.read()
        reads = packages = 0
        max_gap_wall = max_gap_robot = 0.0
        state = backend.read()
        t_prev_wall, t_prev_robot = time.perf_counter(), state.t_robot_s
        cpu0, wall0 = time.process_time(), time.perf_counter()
        while time.perf_counter() - wall0 < duration_s:
            state = backend.read()
            backend.send_speedj(zero, 5.0)
            now = time.perf_counter()
            reads += 1
            packages += 1 + state.skipped_packages
            max_gap_wall = max(max_gap_wall, now - t_prev_wall)
            max_gap_robot = max(max_gap_robot, state.t_robot_s - t_prev_robot)
            t_prev_wall, t_prev_robot = now, state.t_robot_s
        wall = time.perf_counter() - wall0
        cpu = time.process_time() - cpu0
    finally:
        backend.close()
    return {
        "duration_s": wall,
        "cpu_share": cpu / wall,
        "received_hz": packages / wall,
        "read_hz": reads / wall,
        "skipped": packages - reads,
        "max_gap_wall_ms": 1000 * max_gap_wall,
        "max_gap_robot_ms": 1000 * max_gap_robot,
    }


def _start_simulator() -> tuple[subprocess.Popen, dict]:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    proc = subprocess.Popen([sys.executable, "-c", _SIM], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env=env)  # fmt: skip
    line = proc.stdout.readline()
    if not line:
        proc.kill()
        raise SystemExit("the simulator did not start (is sim_backend importable?)")
    return proc, json.loads(line)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0, help="stream duration in seconds (default 30)")
    parser.add_argument("--host", default=None, help="a running controller instead of a simulator subprocess")
    parser.add_argument("--rtde-port", type=int, default=30004)
    parser.add_argument("--dashboard-port", type=int, default=29999)
    parser.add_argument("--script-port", type=int, default=30002)
    parser.add_argument("--skip-stream", action="store_true", help="decode benchmark only")
    args = parser.parse_args(argv)

    d = bench_decode()
    print("RTDE driver benchmark")
    print(f"  decode, {d['fields']}-field state package ({d['package_bytes']} B): "
          f"median {d['median_us']:.2f} µs, p99 {d['p99_us']:.2f} µs (target ≤ 10 µs median)")  # fmt: skip
    if args.skip_stream:
        return 0
    proc = None
    if args.host is None:
        proc, ports = _start_simulator()
        host = "127.0.0.1"
        where = "simulator subprocess (sim_backend.server.SimServer)"
    else:
        host, where = args.host, args.host
        ports = {"rtde": args.rtde_port, "dashboard": args.dashboard_port, "script": args.script_port}
    try:
        s = bench_stream(host, ports, args.duration)
    finally:
        if proc is not None:
            proc.stdin.close()
            proc.wait(10)
    print(f"  500 Hz client (URBackend read + send_speedj) against {where}, {s['duration_s']:.1f} s:")
    print(f"    CPU share of the client process  {100 * s['cpu_share']:.1f} % of one core")
    print(f"    received rate                    {s['received_hz']:.1f} packages/s "
          f"(reads {s['read_hz']:.1f}/s, {s['skipped']} drained as stale)")  # fmt: skip
    print(f"    largest gap between packages     {s['max_gap_wall_ms']:.2f} ms wall, "
          f"{s['max_gap_robot_ms']:.1f} ms robot time")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
