"""``cellctl gestures`` subcommands through the real command line."""

from __future__ import annotations

import importlib.util
import json

import pytest
import torch

from cellctl.cli import main
from cellctl.gestures.model import GestureModel
from cellctl.gestures.recording import load_recording
from cellctl.messages import GestureId


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """Batch-1 inference runs best on one thread (as the gesture process does); restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_generate_then_detect_place_it_there(tmp_path, capsys):
    out = tmp_path / "session.npz"
    args = ["gestures", "generate", "--out", str(out), "--schedule", "NO_GESTURE,POINT_AT@left", "--seed", "2"]
    assert main(args) == 0
    rec = load_recording(out)
    assert rec.labels is not None and int(GestureId.POINT_AT) in set(rec.labels.tolist())
    capsys.readouterr()
    assert main(["gestures", "detect", "--source", f"file:{out}"]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.strip()]
    points = [e for e in lines if e["gesture"] == "POINT_AT"]
    assert points and points[-1]["area"] == "left"
    assert {e["gesture"] for e in lines} == {"POINT_AT"}
    assert main(["gestures", "eval", "--clips-per-class", "2", "--no-events", "--recorded", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"recorded {out}:" in text and "accuracy" in text


def test_eval_prints_accuracy_confusion_and_latency(capsys):
    assert main(["gestures", "eval", "--clips-per-class", "3", "--no-events"]) == 0
    text = capsys.readouterr().out
    assert "window accuracy:" in text and "true \\ predicted" in text
    assert "gesture LSTM inference per window" in text and "median" in text


def test_train_tiny_run(tmp_path, capsys):
    out = tmp_path / "model"
    args = ["gestures", "train", "--out", str(out), "--clips-per-class", "3", "--val-clips-per-class", "2",
            "--epochs", "1", "--seed", "1", "--threads", "1"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "epoch   1/1" in text and "wrote" in text
    assert GestureModel.load(out).spec.training["clips_per_class"] == 3


def test_errors_are_reported_not_raised(tmp_path, capsys):
    assert main(["gestures", "detect", "--source", f"file:{tmp_path / 'none.npz'}"]) == 2
    assert "recording not found" in capsys.readouterr().err
    assert main(["gestures", "eval", "--model", str(tmp_path / "none.pt"), "--no-events"]) == 2
    assert "gesture model not found" in capsys.readouterr().err
    assert main(["gestures", "detect", "--source", "webcam"]) == 2
    assert "unknown landmark source" in capsys.readouterr().err
    bad_cfg = tmp_path / "bad.toml"
    bad_cfg.write_text("[gestures]\nconfidence_threshold = 3.0\n")
    assert main(["gestures", "eval", "--config", str(bad_cfg)]) == 2
    assert "gestures.confidence_threshold" in capsys.readouterr().err
    assert main(["gestures", "train", "--epochs", "0"]) == 2


@pytest.mark.skipif(importlib.util.find_spec("mediapipe") is not None, reason="a landmark model is installed")
def test_record_without_landmark_model(tmp_path, capsys):
    assert main(["gestures", "record", "--out", str(tmp_path / "r.npz"), "--seconds", "1"]) == 2
    assert "no landmark model package is installed" in capsys.readouterr().err
