"""``cellctl run``: start the control loop and the web API in their own processes and supervise them.

    cellctl run --backend ur --robot 192.168.1.10 --config cellctl.toml   # a real UR10e
    cellctl run --backend ur --robot 127.0.0.1                            # `cellctl sim` on loopback
    cellctl run --backend sim --cycle --duration 30                       # the in-process simulator

The supervisor (this process) starts, each in its own OS process (DESIGN.md §2):

- the control loop (``cellctl.loop``; the only writer of robot commands);
- the web process (uvicorn on ``voice.bind_host:voice.port``: ``/v1/status``, the voice API);
- the predictor (``cellctl.predictor.process``): snapshots from the loop in, each warning out to the
  loop (telemetry, the ``PREDICTOR WARNING`` line) and to the voice API (a robot-initiated prompt,
  ``predictor.last_warning`` in ``/v1/status``); off with ``--no-predictor`` or ``predictor.enabled``;
- the perception process (``cellctl.perception_process``, where torch lives): the fusion of voice and
  gesture inputs from the web process (and, with ``--gestures SPEC``, the gesture recogniser on a
  landmark source); fused commands go to the web process (``GET /v1/fused``), to the loop's mailbox
  where the loop understands them, and to this output; off with ``--no-fusion``;

and, for the UDP human feed, a relay thread that validates datagrams outside the loop's process.
It prints a status line and watches its children:

- a part dies (any of them, also the predictor or the perception process: a cell that runs
  without the warnings or the gesture STOP it was started with is not the cell the operator
  expects) ⇒ the robot is stopped first (a stop through the loop's mailbox, then the loop's
  own shutdown stops it again); if the loop itself died, the robot-side RTDE watchdog stops the
  arm and the supervisor also sends a Dashboard ``stop``; then the rest shuts down, a message
  says what happened, and the exit status is 1;
- Ctrl-C (SIGINT), SIGTERM or the end of ``--duration`` ⇒ the robot is stopped, everything shuts
  down cleanly, exit status 0;
- a start-up failure (bad config, port taken, robot unreachable) ⇒ exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, TextIO

import numpy as np

from cellctl.config import CellConfig, ConfigError, load_config
from cellctl.messages import LoopCommand

EXIT_OK, EXIT_PART_DIED, EXIT_START_FAILED = 0, 1, 2

# The demo path: the tool sweeps across the front of the table (x ≈ 0.55..0.8 m, z ≈ 0.27 m).
SWEEP_A_RAD = (math.pi - 0.6, -1.2, 1.9, -2.2708, -1.5708, 0.0)
SWEEP_B_RAD = (math.pi + 0.6, -1.2, 1.9, -2.2708, -1.5708, 0.0)
DEFAULT_CYCLE_RAD: tuple[tuple[float, ...], ...] = (SWEEP_A_RAD, SWEEP_B_RAD)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="cellctl.toml (default: the built-in simulated cell)")
    parser.add_argument("--backend", default="sim", help="ur (a UR10e or `cellctl sim` over RTDE), sim (in-process "
                        "simulator) or double (default: sim)")  # fmt: skip
    parser.add_argument("--robot", metavar="HOST", help="controller address for --backend ur (default: robot.host)")
    parser.add_argument("--human", choices=("sim", "udp"), help="human tracking source (default: human.source)")
    parser.add_argument("--feed-port", type=int, metavar="PORT", help="UDP port of the human feed (human.feed_port)")
    parser.add_argument("--host", help="address the web API binds to (default: voice.bind_host)")
    parser.add_argument("--port", type=int, help="web API port (default: voice.port; 0 = any free port)")
    parser.add_argument("--trace", metavar="FILE.npz", help="record every tick into a safety trace")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    parser.add_argument("--cycle", action="store_true", help="follow the demo path back and forth")
    parser.add_argument("--no-predictor", action="store_true", help="do not start the predictor process")
    parser.add_argument("--no-fusion", action="store_true", help="do not start the perception (fusion) process")
    parser.add_argument("--gestures", metavar="SPEC", help="recognise gestures from a landmark source: camera[:N], "
                        "file:PATH.npz or synthetic:POINT_AT@left,STOP,... (default: none; REST gestures only)")
    parser.add_argument("--status-interval", type=float, default=1.0, metavar="S",
                        help="seconds between status lines (0: none)")  # fmt: skip


@dataclass
class RunOptions:
    """Everything :func:`run_cell` needs; ``cellctl demo`` builds one too."""

    config: CellConfig
    backend: str = "sim"
    backend_options: dict[str, Any] = field(default_factory=dict)
    human_source: str = "sim"
    human_options: dict[str, Any] = field(default_factory=dict)
    web_host: str | None = None
    web_port: int | None = None
    trace_path: str | None = None
    duration_s: float | None = None
    cycle_rad: tuple[tuple[float, ...], ...] | None = None
    status_interval_s: float = 1.0
    robot_label: str = ""
    web_tokens: dict[str, set[str]] | None = None  # None: the voice API reads $CELLCTL_TOKENS
    predictor: bool = True  # and config.predictor.enabled
    fusion: bool = True
    gesture_source: str | None = None  # landmark source spec for the perception process
    program: str = "cellctl run"
    out: TextIO = field(default_factory=lambda: sys.stdout)


def main(args: argparse.Namespace) -> int:
    try:
        options = options_from_args(args)
    except (ConfigError, ValueError) as exc:
        print(f"cellctl run: {exc}", file=sys.stderr)
        return EXIT_START_FAILED
    return run_cell(options)


def options_from_args(args: argparse.Namespace) -> RunOptions:
    config = load_config(args.config)
    from cellctl.backend import BACKENDS

    if args.backend not in BACKENDS:
        raise ValueError(f"unknown backend {args.backend!r}; known backends: {', '.join(sorted(BACKENDS))}")
    if args.robot and args.backend != "ur":
        raise ValueError("--robot needs --backend ur (the in-process simulator has no address)")
    if args.feed_port is not None:
        if not 0 <= args.feed_port <= 65535:
            raise ValueError(f"--feed-port must be 0..65535 (0: any free port), got {args.feed_port}")
        config = _replace(config, "human", feed_port=args.feed_port)
    if args.duration is not None and not args.duration > 0:
        raise ValueError(f"--duration must be positive, got {args.duration}")
    if args.gestures and args.no_fusion:
        raise ValueError("--gestures needs the perception process (drop --no-fusion)")
    options = RunOptions(
        config=config,
        backend=args.backend,
        human_source=args.human or config.human.source,
        web_host=args.host,
        web_port=args.port,
        trace_path=args.trace,
        duration_s=args.duration,
        cycle_rad=DEFAULT_CYCLE_RAD if args.cycle else None,
        status_interval_s=args.status_interval,
        predictor=not args.no_predictor,
        fusion=not args.no_fusion,
        gesture_source=args.gestures,
    )
    if args.backend == "ur":
        host = args.robot or config.robot.host
        options.backend_options["host"] = host
        options.robot_label = f"{host}:{config.robot.rtde_port}"
    elif args.backend == "sim":
        options.backend_options.update(realtime=True)
        if args.cycle:
            options.backend_options["q0_rad"] = np.array(SWEEP_A_RAD)
        options.robot_label = "in-process simulator"
    else:
        options.robot_label = args.backend
    return options


def _replace(config: CellConfig, section: str, **values: Any) -> CellConfig:
    return dataclasses.replace(config, **{section: dataclasses.replace(getattr(config, section), **values)})


# ---------------------------------------------------------------------------------- the cell
class Cell:
    """The processes of one run and the supervisor's view of them."""

    def __init__(self, options: RunOptions) -> None:
        self.options = options
        self.out = options.out
        self.loop: Any = None
        self.web: Any = None
        self.relay: Any = None
        self.trace: Any = None
        self.web_channels: Any = None
        self.predictor: Any = None
        self.perception: Any = None
        self.notices: Any = None  # perception → supervisor
        self.stop_requested = threading.Event()
        self.stop_reason = ""
        self.started_s = time.monotonic()
        self._status = None
        self._cycler: Cycler | None = None
        self._tty = hasattr(self.out, "isatty") and self.out.isatty()
        self._line_open = False
        self.parts: list[Part] = []  # helper processes (a simulator, an operator publisher), stopped last
        self.stats: RunStats | None = None
        self._quiet_events = False

    def add_part(self, part: Part) -> None:
        """Supervise another process: if it dies, the cell stops like for any other part."""
        self.parts.append(part)

    @property
    def config(self) -> CellConfig:
        return self.options.config

    # -- output ------------------------------------------------------------------------------
    def say(self, text: str) -> None:
        if self._line_open:
            self.out.write("\n")
            self._line_open = False
        self.out.write(text + "\n")
        self.out.flush()

    def status_line(self, text: str) -> None:
        if self._tty:
            self.out.write("\r\x1b[K" + text)
            self._line_open = True
        else:
            self.out.write(text + "\n")
        self.out.flush()

    # -- start ---------------------------------------------------------------------------------
    def start(self) -> None:
        """Bind the web port, then start the feed relay, the web process and the loop (the robot connects)."""
        from cellctl.channels import Channel
        from cellctl.loop import LoopProcess
        from cellctl.web_process import CellInfo, WebChannels, WebProcess

        opts, config = self.options, self.config
        in_loop_human = opts.human_source != "udp"
        use_predictor = opts.predictor and config.predictor.enabled
        self.loop = LoopProcess(
            config,
            opts.backend,
            opts.backend_options,
            human_source=opts.human_source if in_loop_human else "channel",
            human_options=opts.human_options if in_loop_human else {},
            predictor=use_predictor,
        )
        self.web_channels = WebChannels(
            mailbox=self.loop.channels.mailbox,
            telemetry=self.loop.telemetry,
            robot_events=Channel.create("robot-events", slots=64, slot_bytes=16384, writers="many"),
            fusion_in=Channel.create("fusion-in", slots=64, slot_bytes=4096, writers="many"),
            fused=Channel.create("fused", slots=64, slot_bytes=16384, writers="many") if opts.fusion else None,
        )
        processes = {"predictor": use_predictor, "fusion": opts.fusion, "gestures": opts.gesture_source}
        info = CellInfo(backend=opts.backend, robot=opts.robot_label, human_source=opts.human_source,
                        extra={"processes": processes})  # fmt: skip
        self.web = WebProcess(config, self.web_channels, info, host=opts.web_host, port=opts.web_port,
                              tokens=opts.web_tokens)  # fmt: skip
        if opts.human_source == "udp":
            self._start_relay()
        if opts.trace_path:
            self._start_trace()
        self.say(f"{opts.program}: backend {opts.backend} ({opts.robot_label}), human data from {self._human_text()}")
        host = str(opts.backend_options.get("host", ""))
        if opts.backend == "ur" and opts.human_source == "sim" and not _is_loopback(host):
            self.say(f"WARNING: the robot at {host} is slowed for a SIMULATED person only; people in the real cell "
                     "are not tracked (set human.source = 'udp' and connect the tracker)")  # fmt: skip
        if opts.fusion:
            self._spawn_perception()  # torch imports while the loop connects to the robot
        self.web.spawn()  # it imports the web stack meanwhile too
        if use_predictor:
            self._start_predictor()
        self.loop.start()
        self.say(f"control loop ready (pid {self.loop.pid}){self._realtime_text()}")
        self.web.wait_ready()
        self.say(f"web API listening on {self.web.url}  (GET /v1/status, /healthz)  pid {self.web.pid}")
        if self.predictor is not None:
            self.say(f"predictor running (pid {self.predictor.pid}): warnings go to the loop and the voice API")
        if self.perception is not None:
            what = self.perception.wait_ready()
            self.say(f"perception process ready (pid {self.perception.pid}): {what}; fused commands on "
                     f"{self.web.url}/v1/fused")  # fmt: skip
        if opts.cycle_rad:
            self._cycler = Cycler(self.loop, opts.cycle_rad)

    def _start_predictor(self) -> None:
        from cellctl.predictor.process import PredictorProcess

        outputs = [self.loop.channels.warnings, self.web_channels.robot_events]
        self.predictor = _NamedPart("predictor process", PredictorProcess(self.config, self.loop.channels.snapshots,
                                                                          outputs))  # fmt: skip
        self.predictor.process.start()

    def _spawn_perception(self) -> None:
        from cellctl.channels import Channel
        from cellctl.perception_process import PerceptionChannels, PerceptionProcess

        self.notices = Channel.create("perception-notices", slots=64, slot_bytes=8192, writers="many")
        channels = PerceptionChannels(fusion_in=self.web_channels.fusion_in, mailbox=self.loop.channels.mailbox,
                                      fused=self.web_channels.fused, robot_events=self.web_channels.robot_events,
                                      notices=self.notices)  # fmt: skip
        self.perception = PerceptionProcess(self.config, channels, self.options.gesture_source)
        self.perception.spawn()

    def _human_text(self) -> str:
        if self.options.human_source == "udp":
            host, port = self.relay.feed.address
            return f"the UDP feed on {host}:{port}"
        return "the simulated operator (in the loop's time)"

    def _realtime_text(self) -> str:
        rt = self.loop.reader().realtime()
        if rt.get("sched_fifo"):
            return f", SCHED_FIFO {rt['priority']} on core {rt['pinned_cpu']}"
        return ", normal priority" + (f", core {rt['pinned_cpu']}" if rt.get("pinned_cpu") is not None else "")

    def _start_relay(self) -> None:
        from cellctl.tracking.relay import FeedRelay
        from cellctl.tracking.udp import UdpHumanFeed

        feed = UdpHumanFeed.from_config(self.config, **self.options.human_options)
        self.relay = FeedRelay(feed, self.loop.publish_human).start()

    def _start_trace(self) -> None:
        from cellctl.loop import model_from_config
        from cellctl.trace import TraceWriter, build_meta

        model = model_from_config(self.config)
        meta = build_meta(self.config, model, run={"backend": self.options.backend, "robot": self.options.robot_label,
                                                   "human_source": self.options.human_source})  # fmt: skip
        self.trace = TraceWriter(self.loop.telemetry, self.options.trace_path, meta, model=model).start()

    # -- supervise -----------------------------------------------------------------------------
    def supervise(self) -> int:
        """Watch the parts until the end; returns the exit status."""
        opts = self.options
        reader = self.loop.reader()
        self._status = StatusFormatter(reader, self.started_s)
        self.stats = RunStats(self.loop.reader(), self.config.predictor.slowdown_alpha)
        next_status = time.monotonic() + max(opts.status_interval_s, 0.05)
        ready_s = time.monotonic()
        while True:
            if self.stop_requested.is_set():
                return self.shutdown(self.stop_reason or "stop requested", EXIT_OK)
            for part in self.parts:  # first: a dead simulator takes the loop with it, and is the cause
                if not part.is_alive():
                    return self.part_died(f"the {part.name} died (exit code {_exit_text(part.exitcode)})")
            for part in (self.predictor, self.perception):
                if part is not None and not part.is_alive():
                    return self.part_died(f"the {part.name} died (exit code {_exit_text(part.exitcode)})")
            if not self.loop.is_alive():
                return self.loop_died()
            if not self.web.is_alive():
                return self.part_died(f"the web process died (exit code {_exit_text(self.web.exitcode)})")
            if self.relay is not None and not self.relay.is_alive():
                return self.part_died(f"the human feed relay stopped ({self.relay.error})")
            if opts.duration_s is not None and time.monotonic() - ready_s >= opts.duration_s:
                return self.shutdown(f"--duration {opts.duration_s:g} s elapsed", EXIT_OK)
            self._handle_events()
            self.stats.update()
            if self._cycler is not None:
                self._cycler.step(reader.latest())
            now = time.monotonic()
            if opts.status_interval_s > 0 and now >= next_status:
                self.status_line(self._status.line(self._feed_stats()))
                next_status = now + opts.status_interval_s
            self.stop_requested.wait(0.05)

    def _feed_stats(self) -> dict[str, Any] | None:
        return self.relay.feed.stats() if self.relay is not None else None

    def _handle_events(self) -> None:
        for event in self.loop.poll_events():
            if self._cycler is not None:
                self._cycler.on_event(event)
            text = describe_event(event)
            if text and not self._quiet_events:
                self.say(text)
        self._handle_notices()

    def _handle_notices(self) -> None:
        if self.notices is None:
            return
        for notice in self.notices.poll():
            text = describe_notice(notice)
            if text and not self._quiet_events:
                self.say(text)

    # -- endings -------------------------------------------------------------------------------
    def stop_robot(self, timeout_s: float = 5.0) -> str:
        """Stop through the loop's mailbox and wait for rest; says how it went."""
        if self.loop is None or not self.loop.is_alive():
            return "the control loop is not running"
        if self._cycler is not None:
            self._cycler.enabled = False
        self.loop.send(LoopCommand("stop", time.monotonic(), source="supervisor", detail="shutdown"))
        reader = self.loop.reader()
        sent_at_tick = reader.head  # tick `head` may have polled the mailbox before the send; the next one has not
        rest = self.config.loop.rest_speed_rad_s
        deadline = time.monotonic() + timeout_s
        row = None
        while time.monotonic() < deadline and self.loop.is_alive():
            self._handle_events()
            row = reader.latest()
            if row is None or (row["tick"] or 0) <= sent_at_tick:
                time.sleep(0.005)
                continue
            if row["state"] in ("idle", "fault") and _max_abs(row["qd"]) < max(rest, 0.01):
                return f"robot stopped (state {row['state']}, max |qd| {_max_abs(row['qd']):.4f} rad/s)"
            time.sleep(0.01)
        if row is None:
            return "robot never reported a state"
        return f"robot did not come to rest within {timeout_s:g} s (max |qd| {_max_abs(row['qd']):.3f} rad/s)"

    def shutdown(self, reason: str, code: int) -> int:
        self.say(f"stopping: {reason}")
        self.say(self.stop_robot())
        self._close_all()
        return code

    def part_died(self, what: str) -> int:
        self.say(f"FAULT: {what}; stopping the robot first")
        self.say(self.stop_robot())
        self._close_all()
        self.say(f"cell shut down because {what}")
        return EXIT_PART_DIED

    def loop_died(self) -> int:
        code = self.loop.exitcode
        events = self.loop.poll_events()
        errors = [e for e in events if e.kind == "exception"]
        why = errors[-1].data.get("error", errors[-1].text) if errors else f"exit code {_exit_text(code)}"
        self.say(f"FAULT: the control loop process died ({why})")
        if self.options.backend == "ur":
            period_ms = 1000.0 / self.config.robot.watchdog_min_frequency_hz
            self.say(f"the robot-side RTDE watchdog stops the control program {period_ms:.0f} ms after the last "
                     "command and the arm brakes to rest")  # fmt: skip
            self.say(self._dashboard_stop())
        elif self.options.backend == "sim":
            self.say("the in-process simulated arm ran inside the loop process and stopped with it")
        self._close_all()
        self.say("cell shut down because the control loop died")
        return EXIT_PART_DIED

    def _dashboard_stop(self) -> str:
        """A second line of defence after a dead loop: Dashboard ``stop`` ends the control program."""
        from cellctl.driver.dashboard import DashboardClient

        host = self.options.backend_options.get("host", self.config.robot.host)
        try:
            with DashboardClient(host, self.config.robot.dashboard_port, timeout_s=2.0) as dashboard:
                dashboard.stop()
            return f"sent Dashboard 'stop' to {host}:{self.config.robot.dashboard_port} as well"
        except Exception as exc:  # the watchdog is the guarantee; this is belt and braces
            return f"could not send Dashboard 'stop' ({exc}); rely on the watchdog and check the robot"

    def _close_all(self) -> None:
        if self.relay is not None:
            self.relay.stop()
            self.relay.feed.close()
        # the web, perception and predictor processes (all write to the loop's channels) end together, first
        stopping = [threading.Thread(target=p.stop, name=f"stop-{i}", daemon=True)
                    for i, p in enumerate((self.web, self.perception, self.predictor)) if p is not None]  # fmt: skip
        for thread in stopping:
            thread.start()
        for thread in stopping:
            thread.join(15.0)
        loop_code = None
        if self.loop is not None:
            loop_code = self.loop.shutdown()
            self._handle_events()
        for part in reversed(self.parts):  # after the loop: a simulator must outlive the loop's stop
            part.stop()
        if self.trace is not None:
            try:
                summary = self.trace.close()
                lost = f", {summary.lost_ticks} lost" if summary.lost_ticks else ""
                self.say(f"trace: {summary.ticks} ticks written to {summary.path}{lost}")
            except Exception as exc:
                self.say(f"trace could not be written: {type(exc).__name__}: {exc}")
        if self._status is not None and self.loop is not None:
            self.stats.update()
            self.say(self.stats.summary())
            if self.predictor is not None:
                self.say(self.stats.predictor_summary())
            self.say(self._status.final_figures())
        if self.loop is not None:
            self.loop.close()
        if self.web_channels is not None:
            self.web_channels.robot_events.unlink()
            self.web_channels.fusion_in.unlink()
            if self.web_channels.fused is not None:
                self.web_channels.fused.unlink()
        if self.notices is not None:
            self._handle_notices()
            self.notices.unlink()
        if loop_code not in (None, 0):
            self.say(f"the control loop exited with code {_exit_text(loop_code)}")

    def abort(self) -> None:
        """Start-up failed part way: stop what runs, quietly."""
        self._quiet_events = True  # the failure was reported already
        if self.loop is not None and self.loop.is_alive():
            self.stop_robot(2.0)
        self._close_all()


def run_cell(
    options: RunOptions,
    before_start: Callable[[Cell], None] | None = None,
    after_start: Callable[[Cell], None] | None = None,
) -> int:
    """Run the cell until the end; the exit status of :mod:`cellctl.run`.

    ``before_start(cell)`` runs before the loop starts (e.g. start a simulator and point the
    config at it), ``after_start(cell)`` once everything runs (e.g. start an operator publisher);
    either may :meth:`Cell.add_part`.
    """
    cell = Cell(options)
    previous = _install_signal_handlers(cell)
    try:
        try:
            if before_start is not None:
                before_start(cell)
            cell.start()
            if after_start is not None:
                after_start(cell)
        except Exception as exc:
            cell.say(f"{options.program}: start-up failed: {exc}")
            cell.abort()
            return EXIT_START_FAILED
        return cell.supervise()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _install_signal_handlers(cell: Cell) -> dict[int, Any]:
    previous: dict[int, Any] = {}
    if threading.current_thread() is not threading.main_thread():
        return previous

    def handler(signum: int, _frame: Any) -> None:
        cell.stop_reason = f"{signal.Signals(signum).name} received"
        cell.stop_requested.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    return previous


# ---------------------------------------------------------------------------------- helpers
class Part(Protocol):
    """A helper process the supervisor watches (a simulator, an operator publisher)."""

    name: str

    def is_alive(self) -> bool: ...

    @property
    def exitcode(self) -> int | None: ...

    def stop(self) -> None: ...


# what limited α when a person (or the lack of valid data about one) slowed or stopped the robot
PERSON_LIMITS = frozenset({"ssm", "protective_stop", "human_invalid", "human_data", "recheck"})


class RunStats:
    """What happened during the run, from the telemetry (read outside the loop, between status lines)."""

    def __init__(self, reader: Any, slowed_alpha: float = 0.9) -> None:
        self.reader = reader
        self.reader.cursor = reader.head
        self.slowed_alpha = slowed_alpha  # a trajectory "slows for a person" when α drops below this
        self.warnings = 0
        self._warnings_seen: float | None = None
        self.warned_at_s: dict[int, float] = {}  # trajectory id -> loop time its predictor warning arrived
        self.slowed_at_s: dict[int, float] = {}  # trajectory id -> loop time α first dropped for a person
        self.ticks = 0
        self.min_separation_m = math.inf
        self.stopped_by_ssm_ticks = 0  # moving, α = 0 because of a person (SSM or invalid human data)
        self.slowed_ticks = 0  # moving, 0 < α < 1 because of a person
        self.moving_ticks = 0
        self.trajectories: set[int] = set()
        self.lost_rows = 0

    def update(self) -> None:
        rows = self.reader.read_new()
        self.lost_rows += rows.lost
        if not len(rows):
            return
        self.ticks += len(rows)
        sep = rows.col("min_separation_m")
        if np.isfinite(sep).any():
            self.min_separation_m = min(self.min_separation_m, float(np.nanmin(sep)))
        moving = rows.col("state") == 1
        alpha = rows.col("alpha")
        limited = rows.col("limited_by")
        codes = np.unique(limited[np.isfinite(limited)])
        person = np.isin(limited, [c for c in codes if self.reader.string(c) in PERSON_LIMITS])
        self.moving_ticks += int(moving.sum())
        self.stopped_by_ssm_ticks += int((moving & person & (alpha <= 1e-6)).sum())
        self.slowed_ticks += int((moving & person & (alpha > 1e-6) & (alpha < 0.999)).sum())
        tid = rows.col("trajectory_id")
        self.trajectories.update(int(t) for t in np.unique(tid[np.isfinite(tid)]))
        self._update_warnings(rows, moving & person & (alpha < self.slowed_alpha), tid)

    def _update_warnings(self, rows: Any, slowed: np.ndarray, tid: np.ndarray) -> None:
        """When each trajectory's predictor warning arrived, and when it first slowed for a person."""
        t_loop, count = rows.col("t_loop"), rows.col("warnings")
        finite = np.isfinite(count)
        if finite.any():
            previous = self._warnings_seen if self._warnings_seen is not None else float(count[finite][0])
            steps = np.diff(np.concatenate(([previous], np.where(finite, count, np.nan))))
            warned_tid = rows.col("last_warning_trajectory_id")
            for i in np.flatnonzero(steps > 0):
                if np.isfinite(warned_tid[i]):
                    self.warned_at_s.setdefault(int(warned_tid[i]), float(t_loop[i]))
            self.warnings += int(np.nansum(np.clip(steps, 0, None)))
            self._warnings_seen = float(count[finite][-1])
        for trajectory in np.unique(tid[slowed & np.isfinite(tid)]):
            first = int(np.flatnonzero(slowed & (tid == trajectory))[0])
            self.slowed_at_s.setdefault(int(trajectory), float(t_loop[first]))

    def predictor_summary(self) -> str:
        """How the predictor's warnings compared with the slowdowns that really happened."""
        ahead, late, unwarned = [], [], 0
        for trajectory, slowed_s in sorted(self.slowed_at_s.items()):
            warned_s = self.warned_at_s.get(trajectory)
            if warned_s is None:
                unwarned += 1
            elif warned_s <= slowed_s:
                ahead.append(slowed_s - warned_s)
            else:
                late.append(warned_s - slowed_s)
        text = (f"predictor: {self.warnings} warning(s); {len(self.slowed_at_s)} trajectories slowed for a person "
                f"(α < {self.slowed_alpha:g}): warned ahead on {len(ahead)}")  # fmt: skip
        if ahead:
            text += f" (lead {min(ahead):.2f}..{max(ahead):.2f} s)"
        text += f", warned after the slowdown began on {len(late)}"
        if late:
            text += f" (late by {min(late):.2f}..{max(late):.2f} s)"
        text += f", not warned on {unwarned}"
        return text

    def summary(self) -> str:
        if not self.ticks:
            return "run: no ticks recorded"
        period = 0.002
        sep = f"{self.min_separation_m:.2f} m" if math.isfinite(self.min_separation_m) else "n/a"
        return (
            f"run: {len(self.trajectories)} trajectories, moving {self.moving_ticks * period:.1f} s, "
            f"of which stopped for a person {self.stopped_by_ssm_ticks * period:.1f} s and slowed "
            f"{self.slowed_ticks * period:.1f} s; closest separation {sep}"
        )


class Cycler:
    """Sends the cycle's path one leg at a time: A → B, B → A, ... whenever the loop is idle."""

    def __init__(self, loop: Any, waypoints_rad: tuple[tuple[float, ...], ...], retry_s: float = 2.0) -> None:
        self.loop = loop
        self.waypoints = [tuple(float(v) for v in w) for w in waypoints_rad]
        self.retry_s = retry_s
        self.enabled = True
        self._leg = 1 if len(self.waypoints) > 1 else 0  # the robot starts at the first waypoint
        self._sent_at: float | None = None
        self.legs_sent = 0

    def step(self, row: dict[str, Any] | None) -> None:
        if not self.enabled or row is None or row["state"] != "idle":
            return
        now = time.monotonic()
        if self._sent_at is not None and now - self._sent_at < self.retry_s:
            return  # the last leg has not started yet (planning happens between ticks)
        target = self.waypoints[self._leg % len(self.waypoints)]
        self.loop.send(LoopCommand("path", now, source="cycle", waypoints_rad=(target,)))
        self._sent_at = now
        self.legs_sent += 1

    def on_event(self, event: Any) -> None:
        if event.kind == "state" and event.state == "moving" and event.data.get("previous") == "idle":
            self._sent_at = None  # started: the next idle means this leg is done
            self._leg += 1


def describe_event(event: Any) -> str | None:
    """A line for the events a person watching the run should see (routine ones return None)."""
    kind = event.kind
    if kind == "state":
        if event.state in ("fault", "stopping", "paused") or event.data.get("previous") == "fault":
            return f"loop {event.data.get('previous', '?')} → {event.state}: {event.text}"
        return None
    if kind == "warning":
        d = event.data
        figures = []
        if isinstance(d.get("slowdown_in_s"), (int, float)):
            figures.append(f"slowdown in {d['slowdown_in_s']:.1f} s")
        if isinstance(d.get("seconds_lost"), (int, float)):
            figures.append(f"{d['seconds_lost']:.1f} s lost")
        if d.get("suggested_action"):
            figures.append(f"suggested: {d['suggested_action']}")
        tail = f" ({'; '.join(figures)})" if figures else ""
        return f"PREDICTOR WARNING (trajectory {d.get('trajectory_id', '?')}): {event.text}{tail}"
    if kind == "ready" and event.data.get("heavy_modules"):
        return f"WARNING: the loop process imported {', '.join(event.data['heavy_modules'])} (it must not)"
    if kind in ("fault", "rejected", "realtime"):
        return f"loop {kind}: {event.text}"
    if kind == "exception":
        return f"loop exception: {event.data.get('error', event.text.splitlines()[0] if event.text else '')}"
    return None


def describe_notice(notice: Any) -> str | None:
    """A line for a notice of the perception process (fused commands, gestures, prompts, source trouble)."""
    if not isinstance(notice, dict):
        return None
    kind, text = notice.get("kind"), notice.get("text", "")
    if kind == "fused":
        loop = notice.get("loop") or []
        effect = f"→ loop {', '.join(loop)}" if loop else "→ no loop command (a task-layer command)"
        return f"FUSED: {text} {effect}"
    if kind == "gesture":
        return f"gesture: {text}"
    if kind == "prompt":
        return f"fusion asks: {text}"
    if kind == "source":
        return f"{'ERROR' if notice.get('level') == 'error' else 'WARNING'}: {text}"
    return None


class _NamedPart:
    """A supervised process object with a name for the supervisor's messages."""

    def __init__(self, name: str, process: Any) -> None:
        self.name, self.process = name, process

    @property
    def pid(self) -> int | None:
        return self.process.pid

    @property
    def exitcode(self) -> int | None:
        return self.process.exitcode

    def is_alive(self) -> bool:
        return self.process.is_alive()

    def stop(self) -> None:
        # A dead child needs no stop: a child killed while it held its stop event's lock (multiprocessing.Event
        # takes a shared lock in is_set / wait) would make ``set()`` here wait forever.
        if self.process.is_alive():
            self.process.stop()


class StatusFormatter:
    """The live status line from the loop's telemetry."""

    def __init__(self, reader: Any, started_s: float) -> None:
        self.reader = reader
        self.started_s = started_s

    def line(self, feed: dict[str, Any] | None = None) -> str:
        summary = self.reader.summary(window_ticks=500)
        row = summary.get("latest")
        elapsed = time.monotonic() - self.started_s
        if row is None:
            return f"[{elapsed:6.1f} s] loop {summary.get('loop_status')}: no tick yet"
        sep = row.get("min_separation_m")
        sep_text = f"sep {sep:.2f} m" if sep is not None else "sep   -   "
        limited = row.get("limited_by") or "-"
        if row.get("robot_part") and limited == "ssm":
            limited += f" ({row['robot_part']}~{row.get('human_part') or '?'})"
        human = "human ok" if row.get("human_valid") else f"human {row.get('human_reason') or 'invalid'}"
        timing = summary.get("timing", {})
        period = timing.get("period_p99_us")
        period_text = f"p99 {period / 1000:.2f} ms" if period is not None else ""
        parts = [
            f"[{elapsed:6.1f} s]",
            f"{row['state']:<8}",
            f"α {row.get('alpha') or 0.0:4.2f}",
            f"limited by {limited:<14}",
            sep_text,
            human,
            period_text,
            f"overruns {_int(row.get('overruns'))}",
        ]
        if feed is not None and feed.get("rejected"):
            parts.append(f"feed rejected {feed['rejected']}")
        lost = row.get("last_warning_seconds_lost")
        if lost is not None:
            parts.append(f"predictor: slowdown in {row.get('last_warning_slowdown_in_s') or 0.0:.1f} s, −{lost:.1f} s")
        return "  ".join(p for p in parts if p)

    def final_figures(self) -> str:
        summary = self.reader.summary(window_ticks=self.reader.handle.slots)
        t = summary.get("timing", {})
        if not t.get("samples"):
            return "loop figures: no ticks"
        return (
            f"loop figures over the last {t['samples']} ticks: period p50 {t.get('period_p50_us', 0) / 1000:.3f} ms, "
            f"p99 {t.get('period_p99_us', 0) / 1000:.3f} ms, max {t.get('period_max_us', 0) / 1000:.3f} ms; "
            f"compute p50 {t.get('compute_p50_us', 0):.0f} µs, p99 {t.get('compute_p99_us', 0):.0f} µs; "
            f"overruns {t.get('overruns', 0)}"
        )


def _is_loopback(host: str) -> bool:
    import ipaddress
    import socket

    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


def _int(value: Any) -> int:
    return int(value) if isinstance(value, (int, float)) and math.isfinite(value) else 0


def _max_abs(values: Any) -> float:
    finite = [abs(v) for v in values or () if v is not None]
    return max(finite) if finite else math.inf


def _exit_text(code: int | None) -> str:
    if code is None:
        return "unknown"
    if code < 0:
        try:
            return f"{code}, killed by {signal.Signals(-code).name}"
        except ValueError:
            return str(code)
    return str(code)
