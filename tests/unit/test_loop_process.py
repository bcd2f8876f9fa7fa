"""The loop as its own OS process: start, command, telemetry from outside, shutdown, failures,
real-time scheduling with a warning (not a failure) where the OS refuses."""

from __future__ import annotations

import multiprocessing
import os
import threading
import time

import numpy as np
import pytest

from cellctl.config import CellConfig
from cellctl.loop import LoopProcess, LoopStartError, apply_realtime
from cellctl.messages import LoopCommand
from cellctl.safety.human import HumanState
from cellctl.telemetry import STATUS_EXITED

Q0 = [0.0, -1.2, 1.2, -1.57, -1.57, 0.0]


def _publish_nobody(proc: LoopProcess, stop: threading.Event) -> None:
    while not stop.is_set():
        proc.publish_human(HumanState(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), time.monotonic()))
        time.sleep(0.01)


def _wait(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.timeout(180)
def test_the_loop_process_moves_the_arm_reports_telemetry_and_shuts_down():
    config = CellConfig()
    proc = LoopProcess(config, "double", {"q0_rad": Q0, "paced": True}, realtime=False)
    stop = threading.Event()
    try:
        proc.start(timeout_s=120)
        publisher = threading.Thread(target=_publish_nobody, args=(proc, stop), daemon=True)
        publisher.start()
        events = proc.poll_events()
        ready = [e for e in events if e.kind == "ready"]
        assert ready and ready[0].data["heavy_modules"] == []  # no torch / web stack in the loop process
        assert ready[0].data["clock"] == "monotonic" and ready[0].data["realtime"]["gc_frozen"]
        assert proc.send(LoopCommand("goto", time.monotonic(), source="test", pose_name="home"))
        reader = proc.reader()
        assert _wait(lambda: (reader.latest() or {}).get("state") == "moving", 60)
        done = []
        assert _wait(lambda: done.extend(e for e in proc.poll_events() if "done" in e.text) or done, 90)
        # The "done" event is sent in the tick that goes idle; its telemetry row follows with the next push.
        assert _wait(lambda: (reader.latest() or {}).get("state") == "idle", 10)
        summary = reader.summary()
        assert summary["loop_status"] == "ready" and summary["ticks"] > 100
        assert summary["latest"]["state"] == "idle"
        home = config.loop.poses_rad["home"]
        np.testing.assert_allclose(summary["latest"]["q"], home, atol=0.003)
        timing = summary["timing"]
        assert timing["samples"] > 0 and timing["period_p50_us"] > 0 and timing["compute_p99_us"] > 0
    finally:
        stop.set()
        code = proc.shutdown(timeout_s=20)
        status = proc.reader().status
        proc.close()
    assert code == 0 and status == STATUS_EXITED


@pytest.mark.timeout(120)
def test_a_loop_that_cannot_start_says_why():
    proc = LoopProcess(CellConfig(), "double", {"q0_rad": [1.0, 2.0]}, realtime=False)
    try:
        with pytest.raises(LoopStartError, match="q0_rad must be 6 finite joint positions"):
            proc.start(timeout_s=100)
        assert proc.exitcode == 2
    finally:
        proc.close()


def test_a_refused_real_time_request_is_a_warning(monkeypatch):
    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "sched_setaffinity", refuse)
    result = apply_realtime(50, -1)
    assert result.fifo_priority is None and result.cpu is None
    assert len(result.warnings) == 2
    assert "SCHED_FIFO 50" in result.warnings[1] and "CAP_SYS_NICE" in result.warnings[1]
    assert "could not pin" in result.warnings[0]


def test_a_core_that_does_not_exist_is_a_warning(monkeypatch):
    monkeypatch.setattr(os, "sched_setscheduler", lambda *args: None)  # keep this process at normal priority
    result = apply_realtime(50, 10_000)
    assert result.cpu is None and "not one of the allowed cores" in result.warnings[0]
    assert result.fifo_priority == 50


def _realtime_child(queue) -> None:
    result = apply_realtime(10, -1)
    queue.put((result.fifo_priority, result.cpu, os.sched_getscheduler(0), sorted(os.sched_getaffinity(0))))


def test_real_time_scheduling_and_pinning_where_the_os_permits():
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    child = ctx.Process(target=_realtime_child, args=(queue,))
    child.start()
    fifo, cpu, policy, affinity = queue.get(timeout=60)
    child.join(30)
    if fifo is None:
        pytest.skip("this machine refuses SCHED_FIFO (the warning path is tested above)")
    assert policy == os.SCHED_FIFO and affinity == [cpu]


def _supervisor(queue) -> None:
    proc = LoopProcess(CellConfig(), "double", {"q0_rad": Q0, "paced": True}, realtime=False)
    proc.start(timeout_s=100)
    queue.put((proc.telemetry, [str(ch._block.path) for ch in (proc.channels.mailbox, proc.channels.human,
                                                                proc.channels.events, proc.channels.snapshots,
                                                                proc.channels.warnings)]))
    time.sleep(600)  # killed by the test


@pytest.mark.timeout(180)
def test_a_loop_whose_supervisor_dies_stops_and_exits():
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    supervisor = ctx.Process(target=_supervisor, args=(queue,))
    supervisor.start()
    telemetry, paths = queue.get(timeout=150)
    try:
        from cellctl.telemetry import TelemetryReader

        reader = TelemetryReader(telemetry)
        assert reader.status == 1  # ready
        supervisor.kill()
        supervisor.join(10)
        assert _wait(lambda: reader.status == STATUS_EXITED, 30)
    finally:
        for path in [*paths, str(telemetry.block.path)]:
            if os.path.exists(path):
                os.unlink(path)
