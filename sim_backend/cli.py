"""``cellctl sim``: serve a simulated UR10e on loopback until interrupted (Ctrl-C exits 0)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

import numpy as np

from sim_backend.arm import ArmOptions
from sim_backend.rtde_server import RtdeOptions


def _version(text: str) -> tuple[int, int, int, int]:
    parts = text.split(".")
    if not 2 <= len(parts) <= 4 or not all(p.isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"version must look like 5.17.0.0, got {text!r}")
    numbers = [int(p) for p in parts] + [0] * (4 - len(parts))
    return (numbers[0], numbers[1], numbers[2], numbers[3])


def _joints(text: str) -> np.ndarray:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 6 comma-separated joint positions in rad, got {text!r}") from None
    if len(values) != 6:
        raise argparse.ArgumentTypeError(f"expected 6 joint positions, got {len(values)}")
    return np.array(values)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", help="cellctl.toml (tool offset, payload, ports); defaults otherwise")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback)")
    parser.add_argument("--rtde-port", type=int, default=None, help="RTDE port (default 30004; 0 = ephemeral)")
    parser.add_argument("--dashboard-port", type=int, default=None, help="Dashboard port (default 29999)")
    parser.add_argument("--primary-port", type=int, default=30001, help="primary script port")
    parser.add_argument("--secondary-port", type=int, default=30002, help="secondary script port")
    parser.add_argument("--realtime-port", type=int, default=30003, help="real-time script port")
    parser.add_argument("--ephemeral", action="store_true", help="every port ephemeral (overrides the port options)")
    parser.add_argument("--controller-version", type=_version, default=(5, 17, 0, 0), help="reported version")
    parser.add_argument("--q0", type=_joints, default=None, help="initial joints, rad: 0,-1.57,1.57,-1.57,-1.57,0")
    parser.add_argument(
        "--initial-mode", choices=("running", "idle", "power_off"), default="running", help="robot mode at start"
    )
    parser.add_argument("--local-control", action="store_true", help="start in Local control (scripts refused)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))


def main(args: argparse.Namespace) -> int:
    from cellctl.config import ConfigError, load_config
    from sim_backend.server import SimServer

    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"cellctl sim: configuration error: {exc}", file=sys.stderr)
        return 2
    ports = (args.rtde_port, args.dashboard_port, args.primary_port, args.secondary_port, args.realtime_port)
    if args.ephemeral:
        ports = (0, 0, 0, 0, 0)
    rtde_port = config.robot.rtde_port if ports[0] is None else ports[0]
    dashboard_port = config.robot.dashboard_port if ports[1] is None else ports[1]
    arm_options = ArmOptions(
        period_s=config.ssm.t_ctrl_s, initial_mode=args.initial_mode, remote_control=not args.local_control
    )
    try:
        sim = SimServer.from_config(
            config,
            host=args.host,
            rtde_port=rtde_port,
            dashboard_port=dashboard_port,
            script_ports=ports[2:],
            q0_rad=args.q0,
            arm_options=arm_options,
            rtde_options=RtdeOptions(controller_version=args.controller_version),
        )
        bound = sim.start()
    except (OSError, ValueError) as exc:
        print(f"cellctl sim: {exc}", file=sys.stderr)
        return 1
    version = ".".join(map(str, args.controller_version))
    print(f"simulated UR10e (controller {version}) listening on {bound.host}:", flush=True)
    print(f"  RTDE       {bound.rtde}", flush=True)
    print(f"  Dashboard  {bound.dashboard}", flush=True)
    print(f"  scripts    primary {bound.primary}, secondary {bound.secondary}, real-time {bound.realtime}", flush=True)
    print("Ctrl-C to stop.", flush=True)
    stopped = threading.Event()
    # explicit handlers: SIGINT may arrive ignored (a background job), and SIGTERM should stop cleanly too
    previous = {sig: signal.signal(sig, lambda *_: stopped.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not stopped.wait(0.2):
            if not sim.reactor.running:
                print("cellctl sim: the controller thread died", file=sys.stderr)
                return 1
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        sim.stop()
    print("simulator stopped", flush=True)
    return 0
