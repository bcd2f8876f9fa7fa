"""``cellctl fusion train | eval | bench`` and the latency measurement used by benchmarks/perception.py."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from cellctl.cli import main
from cellctl.fusion.bench import measure_latency
from cellctl.fusion.model import FusionClassifier


def test_eval_prints_row_accuracy_held_out_figures_and_the_confusion_matrix(capsys: pytest.CaptureFixture) -> None:
    assert main(["fusion", "eval", "--sequences", "200", "--seed", "7"]) == 0
    out = capsys.readouterr().out
    assert "table rows (grammar combinations): 15/15 = 100.0 %" in out
    assert "held-out undefined combinations (never trained on): 241" in out
    assert "classifier alone gives a motion command for 0" in out
    assert "held-out generated windows (new seed, all combinations):" in out
    assert "confusion matrix" in out and " 3 PLACE_OBJECT_POINT_AT" in out


def test_eval_of_a_bad_model_file_says_what_is_wrong(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 10)
    assert main(["fusion", "eval", "--model", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "fusion model" in err and "bad.json: file not found" in err


def test_train_shows_progress_and_saves_a_model_that_loads(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out_path = tmp_path / "m.pt"
    args = ["fusion", "train", "--out", str(out_path), "--epochs", "2", "--samples", "200", "--every", "1"]
    args += ["--val-samples", "100", "--eval-sequences", "100"]
    assert main(args + ["--seed", "4"]) == 1  # two epochs cannot learn the table: not saved
    assert not out_path.exists()
    assert main(args + ["--seed", "4", "--force"]) == 0
    out = capsys.readouterr().out
    assert "seed 4" in out and "epoch     1  train loss" in out and "epoch     2" in out
    assert f"saved {out_path}" in out
    model = FusionClassifier.load(out_path)
    assert model.metadata["training"]["settings"]["seed"] == 4
    assert model.metadata["training"]["evaluation"]["rows"].endswith("/15")


def test_bench_prints_the_latency_table(capsys: pytest.CaptureFixture) -> None:
    assert main(["fusion", "bench", "--windows", "20"]) == 0
    out = capsys.readouterr().out
    assert "window close -> FusedCommand" in out and "median ms" in out


def test_measure_latency_returns_named_medians_and_p99s() -> None:
    rows = measure_latency(windows=30)
    assert [name for name, *_ in rows] == [
        "window close -> FusedCommand (FusionService.step)",
        "MLP forward + softmax (1 window)",
        "grammar check + arguments (decide)",
        "time manager add + close + encode",
    ]
    for _name, median_ms, p99_ms in rows:
        assert math.isfinite(median_ms) and 0.0 < median_ms <= p99_ms
