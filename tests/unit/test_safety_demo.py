"""The safety demo runs its scripted scene and shows every branch a reader should see."""

from __future__ import annotations

import argparse
import subprocess
import sys

from cellctl import safety_demo


def run_demo(capsys, *argv: str) -> str:
    parser = argparse.ArgumentParser()
    safety_demo.add_arguments(parser)
    assert safety_demo.main(parser.parse_args(list(argv))) == 0
    return capsys.readouterr().out


def test_scene_slows_stops_and_resumes(capsys):
    out = run_demo(capsys, "--duration", "12.5", "--print-every", "0.25")
    rows = [line for line in out.splitlines() if line[:6].strip().replace(".", "").isdigit()]
    limited = [line.split()[7] for line in rows]
    assert "not safety-rated" in out
    assert limited[0] == "none"  # the person starts far away: full speed
    first_ssm = limited.index("ssm")
    first_stop = limited.index("protective_stop")
    assert first_ssm < first_stop  # slows down before it has to stop
    assert "ssm" in limited[first_stop:] or "none" in limited[first_stop:]  # and moves again afterwards
    alphas = [float(line.split()[6]) for line in rows]
    assert min(alphas) == 0.0 and max(alphas) == 1.0 and all(0.0 <= a <= 1.0 for a in alphas)
    assert "[STOP]" in out and "limited by:" in out


def test_bad_arguments_are_reported(capsys):
    parser = argparse.ArgumentParser()
    safety_demo.add_arguments(parser)
    assert safety_demo.main(parser.parse_args(["--duration", "-1"])) == 2
    assert "--duration" in capsys.readouterr().out


def test_control_path_imports_neither_torch_nor_the_web_stack():
    code = (
        "import sys; import cellctl.safety, cellctl.planning, cellctl.kinematics, cellctl.safety_demo; "
        "bad = [m for m in ('torch', 'fastapi', 'uvicorn', 'piqp') if m in sys.modules]; print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]", out.stdout
