"""``cellctl sim``: starts on loopback, prints where it listens, serves, exits 0 on Ctrl-C."""

from __future__ import annotations

import re
import signal
import socket
import struct
import subprocess
import sys

import pytest

pytestmark = pytest.mark.timeout(60)


def test_cellctl_sim_serves_until_interrupted(tmp_path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "cellctl", "sim", "--ephemeral", "--log-level", "WARNING"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lines = []
        while not lines or not lines[-1].startswith("Ctrl-C"):
            line = proc.stdout.readline()
            assert line, f"cellctl sim exited early: {proc.stderr.read()}"
            lines.append(line.strip())
        text = "\n".join(lines)
        assert "listening on 127.0.0.1" in text
        rtde = int(re.search(r"RTDE\s+(\d+)", text).group(1))
        dashboard = int(re.search(r"Dashboard\s+(\d+)", text).group(1))
        with socket.create_connection(("127.0.0.1", rtde), timeout=10) as s:
            s.sendall(struct.pack(">HBH", 5, ord("V"), 2))
            assert s.recv(4) == b"\x00\x04V\x01"
        with socket.create_connection(("127.0.0.1", dashboard), timeout=10) as s:
            assert s.makefile().readline().startswith("Connected: Universal Robots Dashboard Server")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
        assert proc.returncode == 0, err
        assert "simulator stopped" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_cellctl_sim_reports_a_bad_config(tmp_path) -> None:
    bad = tmp_path / "cellctl.toml"
    bad.write_text("[robot]\npayload_kg = 99.0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "cellctl", "sim", "--config", str(bad), "--ephemeral"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "robot.payload_kg" in proc.stderr


def test_a_busy_port_is_a_clear_error() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        args = ["--rtde-port", str(port), "--dashboard-port", "0", "--primary-port", "0", "--secondary-port", "0",
                "--realtime-port", "0"]  # fmt: skip
        proc = subprocess.run(
            [sys.executable, "-m", "cellctl", "sim", *args], capture_output=True, text=True, timeout=60
        )
    assert proc.returncode == 1
    assert f"cannot listen on 127.0.0.1:{port}" in proc.stderr
