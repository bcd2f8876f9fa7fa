"""``cellctl run`` and ``cellctl demo`` as a user runs them: real processes, loopback sockets.

Each test starts ``python -m cellctl ...`` in its own session (like a terminal job), reads its
output, and checks the supervisor's promises: the robot is stopped first whenever something
ends, a dead part is reported with exit status 1, Ctrl-C exits 0. Timeouts are generous (the
machine is shared); nothing here asserts speed.
"""

from __future__ import annotations

import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from cellctl.run import SWEEP_A_RAD

TOKEN = "test-token-0123456789abcdef"
STARTUP_S = 90.0


class CellRun:
    """A ``cellctl`` subprocess whose output is collected line by line."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        full_env = dict(os.environ, CELLCTL_TOKENS=f"{TOKEN}=viewer,operator", PYTHONUNBUFFERED="1")
        full_env.update(env or {})
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cellctl", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=full_env,
            start_new_session=True,  # its own process group, like a terminal job
        )
        self.lines: list[str] = []
        self._new_line = threading.Condition()
        threading.Thread(target=self._collect, daemon=True).start()

    def _collect(self) -> None:
        for line in self.proc.stdout:
            with self._new_line:
                self.lines.append(line.rstrip("\n"))
                self._new_line.notify_all()

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_for(self, pattern: str, timeout_s: float = STARTUP_S) -> re.Match:
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        seen = 0
        with self._new_line:
            while True:
                for line in self.lines[seen:]:
                    match = regex.search(line)
                    if match:
                        return match
                seen = len(self.lines)
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and seen == len(self.lines)):
                    raise AssertionError(f"no line matching {pattern!r}; output so far:\n{self.output}")
                self._new_line.wait(min(left, 0.2))

    def wait(self, timeout_s: float = 60.0) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"cellctl did not exit within {timeout_s} s; output:\n{self.output}") from None

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def web_url(self) -> str:
        return self.wait_for(r"web API listening on (http://\S+)").group(1)

    def pids(self) -> tuple[int, int]:
        loop_pid = int(self.wait_for(r"control loop ready \(pid (\d+)\)").group(1))
        web_pid = int(self.wait_for(r"web API listening on .* pid (\d+)").group(1))
        return loop_pid, web_pid


@pytest.fixture
def runs():
    started: list[CellRun] = []

    def start(*args: str, **kwargs) -> CellRun:
        run = CellRun(*args, **kwargs)
        started.append(run)
        return run

    yield start
    for run in started:
        run.kill()


SIM_ARGS = ("run", "--backend", "sim", "--cycle", "--port", "0", "--status-interval", "0.2")
LEAN = ("--no-predictor", "--no-fusion")  # tests of the loop/web supervision: fewer processes to start


def test_run_sim_smoke_status_api_trace_and_sigterm(runs, tmp_path):
    trace = tmp_path / "run.npz"
    run = runs(*SIM_ARGS, *LEAN, "--trace", str(trace))
    url = run.web_url()
    headers = {"Authorization": f"Bearer {TOKEN}"}
    assert httpx.get(f"{url}/healthz", timeout=10).status_code == 200
    body = httpx.get(f"{url}/v1/status", headers=headers, timeout=10).json()
    cell = body["cell"]
    assert {"robot", "safety", "loop"} <= set(cell)
    assert cell["loop"]["state"] in ("idle", "moving") and cell["robot"]["backend"] == "sim"
    assert cell["safety"]["human"]["source"] == "sim"
    assert cell["cell"]["processes"] == {"predictor": False, "fusion": False, "gestures": None}
    run.wait_for(r"\]\s+moving\s")
    time.sleep(1.5)  # > 500 ticks of motion in the trace
    run.proc.send_signal(signal.SIGTERM)
    assert run.wait() == 0, run.output
    assert "SIGTERM received" in run.output and "robot stopped" in run.output
    from cellctl.trace import load_trace

    arrays, meta = load_trace(trace)
    assert len(arrays["q"]) > 500 and meta["ticks"] == len(arrays["q"])
    assert np.abs(arrays["qd_cmd"][-1]).max() == 0.0  # the last command was a stop
    assert np.abs(arrays["alpha"]).max() > 0.5  # it moved


def test_ctrl_c_stops_the_robot_and_exits_0(runs):
    """With every process up (loop, web, predictor, perception): Ctrl-C reaches them all; only the supervisor acts."""
    run = runs(*SIM_ARGS)
    pids = [int(run.wait_for(pattern).group(1)) for pattern in (
        r"control loop ready \(pid (\d+)\)", r"web API listening on .* pid (\d+)", r"predictor running \(pid (\d+)\)",
        r"perception process ready \(pid (\d+)\)")]  # fmt: skip
    run.wait_for(r"\]\s+moving\s")
    os.killpg(run.proc.pid, signal.SIGINT)  # what a terminal sends to the whole job
    assert run.wait() == 0, run.output
    assert "SIGINT received" in run.output
    assert re.search(r"robot stopped \(state idle, max \|qd\| 0\.00\d\d rad/s\)", run.output), run.output
    assert "FAULT" not in run.output
    for pid in pids:  # every child has exited (none was left behind)
        assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()


def test_killed_web_process_stops_the_robot_and_ends_the_run(runs):
    run = runs(*SIM_ARGS, *LEAN)
    _loop_pid, web_pid = run.pids()
    run.wait_for(r"\]\s+moving\s")
    os.kill(web_pid, signal.SIGKILL)
    assert run.wait() == 1, run.output
    out = run.output
    assert re.search(r"FAULT: the web process died \(exit code -9, killed by SIGKILL\)", out), out
    assert out.index("FAULT: the web process died") < out.index("robot stopped") < out.index("cell shut down")
    assert "cell shut down because the web process died" in out


def _blocking_operator():
    """A person at the front of the table reaching into the robot's sweep, and staying there."""
    from dataclasses import replace

    from sim_backend.operator import TABLE_FRONT_X_M, Body, Keyframe, Pose, ScriptedOperator, reach

    body = Body()
    reaching = reach(replace(Pose(TABLE_FRONT_X_M, 0.0, yaw_rad=math.pi), lean_m=0.15), "right", (0.8, 0.0, 0.05), body)
    return ScriptedOperator([Keyframe(0.0, reaching)], body)


def _proc_maps(pid: int) -> str:
    return Path(f"/proc/{pid}/maps").read_text()


def test_run_with_predictor_and_fusion_warning_fused_command_and_a_dead_predictor(runs):
    """The whole process layout: a blocking operator is warned about (output, /v1/status, a robot prompt); a
    spoken command becomes a fused command (/v1/fused) that pauses the loop; torch only in the perception
    process; a killed predictor stops the robot first and ends the run with status 1."""
    from sim_backend.operator import OperatorPublisher

    run = runs("run", "--backend", "sim", "--cycle", "--human", "udp", "--feed-port", "0", "--port", "0",
               "--status-interval", "0.5")  # fmt: skip
    host, port = run.wait_for(r"human data from the UDP feed on ([\d.]+):(\d+)").groups()
    stop_publishing = threading.Event()
    publisher = OperatorPublisher(_blocking_operator(), (host, int(port)), rate_hz=50.0)
    threading.Thread(target=publisher.run, kwargs={"should_stop": stop_publishing.is_set}, daemon=True).start()
    try:
        loop_pid, _web_pid = run.pids()
        predictor_pid = int(run.wait_for(r"predictor running \(pid (\d+)\)").group(1))
        perception_pid = int(run.wait_for(r"perception process ready \(pid (\d+)\)").group(1))
        url = run.web_url()
        headers = {"Authorization": f"Bearer {TOKEN}"}
        assert "libtorch" in _proc_maps(perception_pid) and "libtorch" not in _proc_maps(loop_pid)

        run.wait_for(r"PREDICTOR WARNING \(trajectory \d+\): .+")
        deadline = time.monotonic() + 30.0
        while (warning := httpx.get(f"{url}/v1/status", headers=headers, timeout=10).json()["cell"]["predictor"]
               ["last_warning"]) is None:  # fmt: skip
            assert time.monotonic() < deadline, "the warning never reached /v1/status"
            time.sleep(0.2)
        assert warning["seconds_lost"] > 0 and warning["text"] and warning["robot_part"]
        prompts = httpx.get(f"{url}/v1/prompts", headers=headers, timeout=10).json()["prompts"]
        assert any(p["source"] == "predictor" and p["trajectory_id"] == warning["trajectory_id"] for p in prompts)

        said = httpx.post(f"{url}/v1/commands", headers=headers, json={"text": "wait for my command"}, timeout=10)
        assert said.status_code == 200, said.text
        run.wait_for(r"FUSED: WAIT_FOR_COMMAND .*voice WAIT_FOR_COMMAND.* → loop pause", timeout_s=30.0)
        fused = httpx.get(f"{url}/v1/fused", headers=headers, timeout=10).json()["fused"]
        assert [f["command"] for f in fused] == ["WAIT_FOR_COMMAND"]
        status = httpx.get(f"{url}/v1/status", headers=headers, timeout=10).json()["cell"]
        assert status["fusion"]["last_fused"]["command"] == "WAIT_FOR_COMMAND"
        assert status["cell"]["processes"] == {"predictor": True, "fusion": True, "gestures": None}
        deadline = time.monotonic() + 10.0
        while status["loop"]["state"] != "paused":  # the fused command's pause, through the loop's mailbox
            assert time.monotonic() < deadline, f"the loop did not pause: {status['loop']}"
            time.sleep(0.1)
            status = httpx.get(f"{url}/v1/status", headers=headers, timeout=10).json()["cell"]

        os.kill(predictor_pid, signal.SIGKILL)
        assert run.wait() == 1, run.output
    finally:
        stop_publishing.set()
    out = run.output
    assert "FAULT: the predictor process died (exit code -9, killed by SIGKILL)" in out
    assert out.index("FAULT: the predictor process died") < out.index("robot stopped") < out.index("cell shut down")
    assert re.search(r"predictor: \d+ warning\(s\)", out), out


def test_port_taken_fails_before_the_robot_starts(runs):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        run = runs("run", "--backend", "sim", "--port", str(taken.getsockname()[1]))
        assert run.wait() == 2, run.output
    assert "cannot listen on 127.0.0.1" in run.output
    assert "control loop ready" not in run.output


def test_bad_arguments_are_reported(runs):
    run = runs("run", "--backend", "kuka")
    assert run.wait() == 2
    assert "unknown backend 'kuka'; known backends: double, sim, ur" in run.output
    run = runs("run", "--backend", "sim", "--robot", "10.0.0.1")
    assert run.wait() == 2 and "--robot needs --backend ur" in run.output


def test_killed_loop_process_the_watchdog_stops_the_simulated_arm(runs, tmp_path):
    from sim_backend.server import SimServer

    with SimServer(rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0), q0_rad=np.array(SWEEP_A_RAD)) as sim:
        ports = sim.ports
        config = tmp_path / "cell.toml"
        config.write_text(
            f"[robot]\nhost = '127.0.0.1'\nrtde_port = {ports.rtde}\ndashboard_port = {ports.dashboard}\n"
            f"script_port = {ports.secondary}\n"
        )
        run = runs("run", "--backend", "ur", "--config", str(config), "--human", "sim", "--cycle", "--port", "0",
                   "--status-interval", "0.2", *LEAN)  # fmt: skip
        loop_pid, _web = run.pids()
        run.wait_for(r"\]\s+moving\s")
        deadline = time.monotonic() + 30.0
        while np.abs(sim.snapshot()["qd_rad_s"]).max() < 0.05:  # the arm is really moving
            assert time.monotonic() < deadline, "the simulated arm never moved"
            time.sleep(0.01)
        os.kill(loop_pid, signal.SIGKILL)
        killed_at = time.monotonic()
        while np.abs(sim.snapshot()["qd_rad_s"]).max() > 0.0:
            assert time.monotonic() - killed_at < 10.0, "the simulated arm did not stop after the loop died"
            time.sleep(0.005)
        events = " ".join(f"{e.kind} {e.text}" for e in sim.snapshot()["events"]).lower()
        assert "watchdog" in events
        assert run.wait() == 1, run.output
    out = run.output
    assert "FAULT: the control loop process died" in out and "killed by SIGKILL" in out
    assert "RTDE watchdog stops the control program" in out
    assert "cell shut down because the control loop died" in out


def test_demo_warns_seconds_ahead_and_the_operator_answers_over_rest(runs, tmp_path):
    """The README's main job, its first pass (10 s): the operator works at the hand-over area, the robot sets
    off, the predictor (default settings) warns seconds before the slowdown would start (output, /v1/status,
    a prompt), the simulated operator answers it over REST; the trace passes the audit."""
    trace = tmp_path / "demo.npz"
    run = runs("demo", "--duration", "10", "--reaction", "0.6", "--port", "0", "--status-interval", "0.5",
               "--trace", str(trace), env={"CELLCTL_TOKENS": ""})  # fmt: skip
    token = run.wait_for(r"web API token for this demo \(viewer, operator\): (\S+)").group(1)
    url = run.web_url()
    headers = {"Authorization": f"Bearer {token}"}
    body = httpx.get(f"{url}/v1/status", headers=headers, timeout=10).json()
    assert body["cell"]["robot"]["backend"] == "ur" and body["cell"]["safety"]["human"]["source"] == "udp"
    warned = run.wait_for(r"PREDICTOR WARNING \(trajectory (\d+)\): .+\(slowdown in ([\d.]+) s", timeout_s=60.0)
    trajectory, slowdown_in_s = int(warned.group(1)), float(warned.group(2))
    assert slowdown_in_s >= 1.0, run.output  # early enough for a person to react (the scene gives ~5 s)
    deadline = time.monotonic() + 20.0
    while (warning := httpx.get(f"{url}/v1/status", headers=headers, timeout=10).json()["cell"]["predictor"]
           ["last_warning"]) is None:  # fmt: skip
        assert time.monotonic() < deadline, "the warning never reached /v1/status"
        time.sleep(0.2)
    assert warning["trajectory_id"] == trajectory and warning["slowdown_in_s"] >= 1.0
    prompt_id = run.wait_for(r"OPERATOR answers 'yes' \(POST /v1/prompts/(p-\w+)/answer\)", timeout_s=30.0).group(1)
    prompt = httpx.get(f"{url}/v1/prompts/{prompt_id}", headers=headers, timeout=10).json()
    assert prompt["source"] == "predictor" and prompt["trajectory_id"] == trajectory
    assert prompt["state"] == "answered" and prompt["answer"] == "yes" and prompt["answered_via"].startswith("rest")
    assert run.wait() == 0, run.output
    out = run.output
    assert "simulated UR10e" in out and "publishing to udp://127.0.0.1:" in out and "demo summary:" in out
    assert out.index("PREDICTOR WARNING") < out.index("OPERATOR answers 'yes'")
    from cellctl.trace import load_trace

    arrays, _meta = load_trace(trace)
    valid = arrays["human_valid"].astype(bool)  # the operator's datagrams arrived over UDP and validated
    assert valid.any() and np.isfinite(arrays["human_points"][valid]).all()
    assert arrays["human_points"].shape[1:] == (6, 3)  # torso, head, two arms of two capsules
    assert np.nanmax(arrays["alpha"]) > 0.5  # the robot moved
    audit = runs("audit", str(trace))
    assert audit.wait() == 0, audit.output
    assert "verdict: PASS" in audit.output


@pytest.mark.slow
def test_demo_trace_of_both_passes_passes_the_audit(runs, tmp_path):
    """The README's main job for 30 s: pass 1 (warned; the operator steps back; no slowdown), pass 2 (warned;
    the operator stays; the robot slows seconds after the warning, is held, resumes); the trace passes the audit."""
    trace = tmp_path / "demo.npz"
    run = runs("demo", "--duration", "30", "--port", "0", "--status-interval", "1", "--trace", str(trace))
    assert run.wait(150) == 0, run.output
    out = run.output
    held = re.search(r"of which stopped for a person (\d+\.\d) s and slowed (\d+\.\d) s", out)
    assert held and float(held.group(1)) + float(held.group(2)) > 1.0, out  # the operator really held the robot
    # issue 5's done criterion, with a lead that matters: the predictor warned seconds before the robot slowed
    assert len(re.findall(r"PREDICTOR WARNING \(trajectory \d+\)", out)) >= 2, out
    lead = re.search(r"slowed for a person \(α < 0\.9\): warned ahead on [1-9]\d* \(lead ([\d.]+)\.\.([\d.]+) s\)", out)
    assert lead and float(lead.group(1)) >= 1.0, out
    assert re.search(r"pass 1 \(trajectory \d+\): warned .*operator answered 'yes'", out), out
    assert re.search(r"pass 2 \(trajectory \d+\): warned .*operator answered 'no'.*robot slowed down", out), out
    audit = runs("audit", str(trace))
    assert audit.wait() == 0, audit.output
    assert "verdict: PASS" in audit.output
