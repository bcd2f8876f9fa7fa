"""``cellctl demo``: the simulated cell end to end (the README's main job).

    cellctl demo                     # 60 s, web API on voice.port (default 8080)
    cellctl demo --duration 20 --trace demo.npz && cellctl audit demo.npz

What runs, each in its own process, all on loopback:

1. a simulated UR10e (``sim_backend.server.SimServer``: RTDE, Dashboard and script ports, on
   ephemeral ports), with the arm at the start of the demo path;
2. ``cellctl run`` against it over RTDE — the control loop, the web API, the supervisor — with
   the robot following the demo path back and forth across the front of the table;
3. the simulated operator (``sim_backend.operator``, the ``demo`` scene), published over the UDP
   human feed that a real tracker uses: they walk from a shelf into the robot's path, reach into
   the shared space and walk out again, every 30 s;
4. the predictor and the perception (fusion) process of ``cellctl run``. Without ``--config`` the
   demo's predictor uses the constant-velocity person model re-checked at 10 Hz
   (:func:`demo_predictor`): the operator walks in, and a stationary prediction would only see
   them once they stand in the way.
   The predictor's warning (``PREDICTOR WARNING: ...``, ``/v1/status`` → ``predictor.last_warning``,
   and a robot prompt in the voice API) comes before the robot slows; the end of the run says how
   far ahead it came for each trajectory that slowed for the operator.

The live status line shows the loop state, α, what limited it and the separation; at the end the
run's figures. Exit status 0 after ``--duration`` or Ctrl-C, 1 if a part died, 2 if start-up failed.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import multiprocessing
import os
import secrets
import signal
import threading
from typing import Any

import numpy as np

from cellctl.config import CellConfig, ConfigError, load_config
from cellctl.run import DEFAULT_CYCLE_RAD, EXIT_START_FAILED, SWEEP_A_RAD, Cell, RunOptions, run_cell

log = logging.getLogger("cellctl.demo")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="cellctl.toml (default: the built-in simulated cell)")
    parser.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds to run (default 60)")
    parser.add_argument("--trace", metavar="FILE.npz", help="record every tick into a safety trace")
    parser.add_argument("--host", help="address the web API binds to (default: voice.bind_host)")
    parser.add_argument("--port", type=int, help="web API port (default: voice.port; 0 = any free port)")
    parser.add_argument("--scene", default="demo", choices=("demo", "random"), help="the operator's scene")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random scene")
    parser.add_argument("--no-predictor", action="store_true", help="do not start the predictor process")
    parser.add_argument("--no-fusion", action="store_true", help="do not start the perception (fusion) process")
    parser.add_argument("--gestures", metavar="SPEC", help="also recognise gestures from a landmark source "
                        "(camera[:N], file:PATH.npz, synthetic:POINT_AT@left,...)")  # fmt: skip
    parser.add_argument("--status-interval", type=float, default=1.0, metavar="S",
                        help="seconds between status lines (0: none)")  # fmt: skip


def main(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"cellctl demo: {exc}")
        return EXIT_START_FAILED
    if not args.duration > 0:
        print(f"cellctl demo: --duration must be positive, got {args.duration}")
        return EXIT_START_FAILED
    if args.gestures and args.no_fusion:
        print("cellctl demo: --gestures needs the perception process (drop --no-fusion)")
        return EXIT_START_FAILED
    if not args.config:
        config = demo_predictor(config)
    return run_demo(
        config,
        duration_s=args.duration,
        trace_path=args.trace,
        web_host=args.host,
        web_port=args.port,
        scene=args.scene,
        seed=args.seed,
        status_interval_s=args.status_interval,
        predictor=not args.no_predictor,
        fusion=not args.no_fusion,
        gesture_source=args.gestures,
    )


def demo_predictor(config: CellConfig) -> CellConfig:
    """The demo's predictor settings (used without ``--config``).

    The demo's operator walks into the path while the robot sweeps in legs of ~1.1 s: a stationary
    prediction sees them only once they stand in the way, and a re-check every 0.5 s comes after
    the robot has started to slow. A constant-velocity prediction re-checked at 10 Hz (a forecast
    costs a few ms) warns before the robot slows.
    """
    p = dataclasses.replace(config.predictor, human_model="constant_velocity",
                            recheck_rate_hz=max(config.predictor.recheck_rate_hz, 10.0))  # fmt: skip
    return dataclasses.replace(config, predictor=p)


def run_demo(
    config: CellConfig,
    duration_s: float | None = 60.0,
    trace_path: str | None = None,
    web_host: str | None = None,
    web_port: int | None = None,
    scene: str = "demo",
    seed: int = 0,
    status_interval_s: float = 1.0,
    out: Any = None,
    predictor: bool = True,
    fusion: bool = True,
    gesture_source: str | None = None,
) -> int:
    """Simulator + ``cellctl run`` over RTDE + the operator over UDP; returns the exit status."""
    options = RunOptions(
        config=config,
        backend="ur",
        human_source="udp",
        human_options={"port": 0, "bind_host": "127.0.0.1"},
        web_host=web_host,
        web_port=web_port,
        trace_path=trace_path,
        duration_s=duration_s,
        cycle_rad=DEFAULT_CYCLE_RAD,
        status_interval_s=status_interval_s,
        program="cellctl demo",
        predictor=predictor,
        fusion=fusion,
        gesture_source=gesture_source,
    )
    if out is not None:
        options.out = out
    demo_token = None
    if not (os.environ.get(config.voice.token_env) or os.environ.get(config.voice.token_file_env)):
        demo_token = secrets.token_urlsafe(24)  # this run only; printed below, never stored
        options.web_tokens = {demo_token: {"viewer", "operator"}}
    sim = ChildProcess("simulator", _simulator_main, (config, SWEEP_A_RAD))

    def before_start(cell: Cell) -> None:
        ports = sim.start()
        cell.add_part(sim)
        robot = dataclasses.replace(
            config.robot, host=ports["host"], rtde_port=ports["rtde"], dashboard_port=ports["dashboard"],
            script_port=ports["secondary"],
        )  # fmt: skip
        options.config = dataclasses.replace(config, robot=robot)
        options.backend_options["host"] = ports["host"]
        options.robot_label = f"simulated UR10e, RTDE {ports['host']}:{ports['rtde']}"
        cell.say(f"cellctl demo: simulated UR10e (pid {sim.pid}) on {ports['describe']}")
        if predictor and config.predictor.enabled:
            p = config.predictor
            cell.say(f"predictor: {p.human_model.replace('_', '-')} person model, re-checked at "
                     f"{p.recheck_rate_hz:g} Hz")  # fmt: skip

    def after_start(cell: Cell) -> None:
        host, port = cell.relay.feed.address
        publisher = ChildProcess("operator publisher", _publisher_main, ((host, port), scene, seed, 50.0))
        publisher.start()
        cell.add_part(publisher)
        cell.say(f"simulated operator (scene {scene!r}, pid {publisher.pid}) publishing to udp://{host}:{port}")
        if demo_token is not None:
            cell.say(f"web API token for this demo (viewer, operator): {demo_token}")
            cell.say(f"  curl -H 'Authorization: Bearer {demo_token}' {cell.web.url}/v1/status")
        else:
            cell.say(f"web API: {cell.web.url}/v1/status with a token from ${config.voice.token_env}")

    return run_cell(options, before_start, after_start)


# ---------------------------------------------------------------------------------- child processes
class ChildProcess:
    """A helper process (spawned) that reports one ready message, then runs until stopped.

    The child ignores SIGINT (the supervisor stops the robot first), ends on SIGTERM, and ends
    by itself when its parent dies.
    """

    def __init__(self, name: str, target: Any, args: tuple) -> None:
        self.name = name
        self._target, self._args = target, args
        self._process: Any = None

    def start(self, timeout_s: float = 30.0) -> Any:
        ctx = multiprocessing.get_context("spawn")
        receiver, sender = ctx.Pipe(duplex=False)
        self._process = ctx.Process(target=_child_main, args=(self._target, self._args, sender, os.getpid()),
                                    name=f"cellctl-{self.name.replace(' ', '-')}", daemon=True)  # fmt: skip
        self._process.start()
        sender.close()
        if not receiver.poll(timeout_s):
            self.stop()
            raise RuntimeError(f"the {self.name} did not start within {timeout_s:.0f} s")
        try:
            kind, value = receiver.recv()
        except EOFError:
            self._process.join(5.0)
            raise RuntimeError(f"the {self.name} exited with code {self._process.exitcode} while starting") from None
        if kind == "error":
            self.stop()
            raise RuntimeError(f"the {self.name} failed to start: {value}")
        return value

    @property
    def pid(self) -> int | None:
        return self._process.pid if self._process is not None else None

    @property
    def exitcode(self) -> int | None:
        return self._process.exitcode if self._process is not None else None

    def is_alive(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def stop(self, timeout_s: float = 5.0) -> None:
        if self._process is None:
            return
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(5.0)


def _child_main(target: Any, args: tuple, ready: Any, parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def watch_parent() -> None:
        while not stop.wait(0.5):
            if os.getppid() != parent_pid:
                stop.set()

    threading.Thread(target=watch_parent, daemon=True).start()
    try:
        target(*args, ready=ready, stop=stop)
    except Exception as exc:
        try:
            ready.send(("error", f"{type(exc).__name__}: {exc}"))
        except (OSError, ValueError):
            pass
        raise


def _simulator_main(config: CellConfig, q0_rad: tuple[float, ...], *, ready: Any, stop: threading.Event) -> None:
    from sim_backend.server import SimServer

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s sim[%(process)d] %(levelname)s %(message)s")
    server = SimServer.from_config(config, rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0),
                                   q0_rad=np.array(q0_rad))  # fmt: skip
    ports = server.start()
    try:
        ready.send(("ready", {**dataclasses.asdict(ports), "describe": ports.describe()}))
        stop.wait()
    finally:
        server.stop()


def _publisher_main(
    address: tuple[str, int], scene: str, seed: int, rate_hz: float, *, ready: Any, stop: threading.Event
) -> None:
    from sim_backend.operator import OperatorPublisher, make_scene

    publisher = OperatorPublisher(make_scene(scene, seed), address, rate_hz)
    ready.send(("ready", address))
    try:
        publisher.run(should_stop=stop.is_set)
    finally:
        publisher.close()

