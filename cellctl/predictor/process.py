"""The predictor in its own OS process (DESIGN.md §2): snapshots in, warnings out, never blocking.

    from cellctl.predictor.process import PredictorProcess
    pred = PredictorProcess(config, loop.channels.snapshots, [loop.channels.warnings, robot_events])
    pred.start()        # spawn; returns once the child runs (PredictorStartError if it does not)
    ...
    pred.stop()         # set the stop event, join (kill after a timeout); returns the exit code

or, inside a process of your own, :func:`run_predictor_process`. The process only ever polls the
snapshot channel (newest wins: older snapshots are superseded) and puts each warning into every
warning channel (they never block; a full channel drops its oldest message). It lowers its own
priority (``predictor.nice``) and, with ``predictor.avoid_loop_cpu``, keeps off the core the loop
pins itself to, so that its load does not show in the loop's timing.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Sequence
from typing import Any

from cellctl.channels import Channel, ChannelError

log = logging.getLogger("cellctl.predictor")
IDLE_WAIT_S = 0.005
STATS_EVERY_S = 30.0


def lower_priority(config) -> list[str]:
    """``nice`` the process and move it off the loop's core; returns what could not be done."""
    notes = []
    p = config.predictor
    if p.nice:
        try:
            os.nice(p.nice)
        except OSError as exc:
            notes.append(f"could not renice the predictor: {exc}")
    if p.avoid_loop_cpu:
        try:
            allowed = sorted(os.sched_getaffinity(0))
            loop_cpu = allowed[-1] if config.loop.cpu < 0 else config.loop.cpu
            others = [c for c in allowed if c != loop_cpu]
            if others and loop_cpu in allowed:
                os.sched_setaffinity(0, others)
        except (AttributeError, OSError) as exc:
            notes.append(f"could not move the predictor off the loop's core: {exc}")
    return notes


def run_predictor_process(config, snapshot_rx: Channel, warning_tx: Channel | Sequence[Channel], stop_event: Any,
                          *, adjust_priority: bool = True) -> int:
    """Serve until ``stop_event`` is set: poll snapshots, forecast, send warnings. Returns 0."""
    from cellctl.predictor.service import PredictorService

    outputs = [warning_tx] if isinstance(warning_tx, Channel) else [c for c in warning_tx if c is not None]
    for note in lower_priority(config) if adjust_priority else ():
        log.warning("%s", note)
    service = PredictorService(config)
    next_stats = time.monotonic() + STATS_EVERY_S
    while not stop_event.is_set():
        snapshot = snapshot_rx.poll_latest()
        if snapshot is None:
            stop_event.wait(IDLE_WAIT_S)
            continue
        try:
            warning = service.on_snapshot(snapshot)
        except Exception:  # noqa: BLE001 - a forecast bug must not take the predictor down; it is logged
            log.exception("predictor: forecast failed; the predictor keeps serving")
            continue
        if warning is not None:
            for channel in outputs:
                try:
                    channel.put(warning)
                except ChannelError as exc:
                    log.error("predictor: warning not sent on %s: %s", channel.name, exc)
        if time.monotonic() >= next_stats:
            next_stats += STATS_EVERY_S
            log.info("predictor: %s", service.stats.summary())
    log.info("predictor stopping: %s", service.stats.summary())
    return 0


def _process_main(config, snapshot_rx: Channel, warning_tx: list[Channel], stop_event: Any) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor handles Ctrl-C and sets the stop event
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # no lock taken in a signal handler
    logging.basicConfig(level=logging.INFO, format="%(asctime)s predictor[%(process)d] %(levelname)s %(message)s")
    sys.exit(run_predictor_process(config, snapshot_rx, warning_tx, stop_event))


class PredictorStartError(RuntimeError):
    """The predictor process did not come up."""


class PredictorProcess:
    """The predictor in a spawned child process."""

    def __init__(self, config, snapshots: Channel, warnings: Channel | Sequence[Channel]) -> None:
        self.config = config
        self.snapshots = snapshots
        self.warnings = [warnings] if isinstance(warnings, Channel) else [c for c in warnings if c is not None]
        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        self._process = ctx.Process(target=_process_main, args=(config, snapshots, self.warnings, self._stop),
                                    name="cellctl-predictor", daemon=True)

    def start(self, timeout_s: float = 30.0) -> None:
        self._process.start()
        deadline = time.monotonic() + min(timeout_s, 0.5)
        while time.monotonic() < deadline and self._process.is_alive():
            time.sleep(0.01)  # a child that dies at import shows here
        if not self._process.is_alive():
            raise PredictorStartError(f"the predictor process exited with code {self._process.exitcode} at start")

    @property
    def pid(self) -> int | None:
        return self._process.pid

    @property
    def exitcode(self) -> int | None:
        return self._process.exitcode

    def is_alive(self) -> bool:
        return self._process.is_alive()

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """Ask the child to stop; kill it if it does not within ``timeout_s``. Returns the exit code."""
        if self._process.pid is None:
            return None
        self._stop.set()
        self._process.join(timeout_s)
        if self._process.is_alive():
            log.error("predictor process did not exit within %.1f s; killing it", timeout_s)
            self._process.kill()
            self._process.join(5.0)
        return self._process.exitcode


__all__ = ["PredictorProcess", "PredictorStartError", "lower_priority", "run_predictor_process"]
