"""The gesture model files: the shipped model, a tiny training run, and bad files / bad input → clear errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from cellctl.config import CellConfig
from cellctl.gestures.dataset import WindowSpec, synthetic_windows
from cellctl.gestures.features import FEATURE_SIZE
from cellctl.gestures.model import (
    CLASS_NAMES,
    SHIPPED_MODEL,
    GestureModel,
    GestureModelError,
    ModelSpec,
)
from cellctl.gestures.synthetic import Scene
from cellctl.gestures.train import TrainSettings, train_and_save

SCENE = Scene.from_config(CellConfig())


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """Batch-1 inference runs best on one thread (as the gesture process does); restored afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def shipped() -> GestureModel:
    return GestureModel.load()


@pytest.fixture()
def model_copy(tmp_path):
    shutil.copy(SHIPPED_MODEL, tmp_path / "m.pt")
    shutil.copy(SHIPPED_MODEL.with_suffix(".json"), tmp_path / "m.json")
    return tmp_path / "m.pt"


def test_shipped_model_loads_with_its_contract(shipped):
    spec = shipped.spec
    assert shipped.path == SHIPPED_MODEL
    assert spec.classes == CLASS_NAMES == ("NO_GESTURE", "PAUSE", "POINT_AT", "STOP")
    assert spec.feature_size == FEATURE_SIZE
    assert spec.rate_hz > 0 and spec.window_frames >= 10
    meta = json.loads(SHIPPED_MODEL.with_suffix(".json").read_text())
    assert meta["feature_layout"][0]["name"] == "pose_xyz_body"
    assert meta["training"]["val_accuracy"] > 0.9
    assert SHIPPED_MODEL.stat().st_size < 2_000_000  # small enough to ship
    probs = shipped.predict_proba(np.zeros((3, spec.window_frames, spec.feature_size), np.float32))
    assert probs.shape == (3, 4)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, rtol=1e-5)


def test_wrong_window_shape_is_a_clear_error(shipped):
    w, f = shipped.spec.window_frames, shipped.spec.feature_size
    with pytest.raises(GestureModelError, match=rf"shape \(batch, {w}, {f}\) or \({w}, {f}\), got \(1, {w}, 99\)"):
        shipped.predict_proba(np.zeros((1, w, 99)))
    with pytest.raises(GestureModelError, match="got"):
        shipped.predict_proba(np.zeros((w + 1, f)))
    with pytest.raises(GestureModelError, match="NaN"):
        shipped.predict_proba(np.full((w, f), np.nan))
    assert shipped.predict_proba(np.zeros((w, f))).shape == (1, 4)  # a single window is accepted


def test_missing_files(tmp_path, model_copy):
    with pytest.raises(GestureModelError, match="gesture model not found"):
        GestureModel.load(tmp_path / "nothing.pt")
    model_copy.with_suffix(".json").unlink()
    with pytest.raises(GestureModelError, match="metadata file m.json is missing"):
        GestureModel.load(model_copy)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: "{not json", "not valid JSON"),
        (lambda m: "[1, 2]", "must be a JSON object"),
        (lambda m: {**m, "format": "other"}, "not a cellctl gesture model"),
        (lambda m: {**m, "version": 99}, "version 99 is not supported"),
        (lambda m: {**m, "classes": ["A", "B", "C", "D"]}, "differ from this cell's gesture classes"),
        (lambda m: {**m, "feature_size": 300}, "expects 300 features"),
        (lambda m: {k: v for k, v in m.items() if k != "hidden_size"}, "lacks the key 'hidden_size'"),
        (lambda m: {**m, "hidden_size": "big"}, "malformed metadata"),
        (lambda m: {**m, "hidden_size": 32}, "parameter lstm.weight_ih_l0 has shape"),
        (lambda m: {**m, "fc_sizes": [64]}, "do not fit the architecture"),
    ],
)
def test_bad_metadata(model_copy, edit, message):
    meta_path = model_copy.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    new = edit(meta)
    meta_path.write_text(new if isinstance(new, str) else json.dumps(new))
    with pytest.raises(GestureModelError, match=message):
        GestureModel.load(model_copy)


def test_corrupt_weights(model_copy):
    data = bytearray(model_copy.read_bytes())
    data[len(data) // 2] ^= 0xFF
    model_copy.write_bytes(bytes(data))
    with pytest.raises(GestureModelError, match="SHA-256 differs"):
        GestureModel.load(model_copy)
    # without a digest to compare against, the damage is found by torch
    meta_path = model_copy.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta.pop("weights_sha256")
    meta_path.write_text(json.dumps(meta))
    model_copy.write_bytes(b"definitely not a torch file")
    with pytest.raises(GestureModelError, match="not a readable PyTorch weights file"):
        GestureModel.load(model_copy)
    torch.save({"lstm.weight_ih_l0": "text"}, model_copy)
    with pytest.raises(GestureModelError, match="not a readable PyTorch weights file|state_dict of tensors"):
        GestureModel.load(model_copy)


def test_nan_weights_are_refused(model_copy):
    state = torch.load(model_copy, weights_only=True)
    state["head.0.bias"][0] = float("nan")
    torch.save(state, model_copy)
    meta_path = model_copy.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta.pop("weights_sha256")
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(GestureModelError, match="NaN"):
        GestureModel.load(model_copy)


def test_tiny_training_run_writes_a_loadable_model(tmp_path):
    spec = ModelSpec(hidden_size=16, fc_sizes=(16,))
    settings = TrainSettings(clips_per_class=6, val_clips_per_class=3, epochs=3, patience=2, batch_size=32,
                             seed=3, threads=1, model=spec)
    wspec = WindowSpec()
    datasets = (synthetic_windows(6, 3, "train", SCENE, wspec), synthetic_windows(3, 3, "val", SCENE, wspec))
    lines: list[str] = []
    path, result = train_and_save(settings, SCENE, tmp_path / "out", log=lines.append, datasets=datasets)
    assert path == tmp_path / "out" / "gesture_lstm.pt"
    assert any(line.startswith("epoch   1/3") for line in lines)  # progress is shown
    assert 1 <= result.best_epoch <= result.epochs_run <= 3
    assert result.history[0]["train_loss"] > result.history[-1]["train_loss"]  # it learns something
    loaded = GestureModel.load(path)
    assert loaded.spec.hidden_size == 16
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["training"]["seed"] == 3 and meta["training"]["epochs_run"] == result.epochs_run
    x = datasets[1].x[:5]
    np.testing.assert_allclose(loaded.predict_proba(x), result.model.predict_proba(x), atol=1e-6)


@pytest.mark.slow
def test_full_training_run_reproduces_a_shippable_model(tmp_path):
    """`cellctl gestures train` with its defaults (minutes on 2 cores): the shipped model's recipe."""
    from cellctl.gestures.evaluate import clips_windows, heldout_clips, score_windows

    path, result = train_and_save(TrainSettings(), SCENE, tmp_path, log=lambda _m: None)
    assert result.val_accuracy >= 0.97
    model = GestureModel.load(path)
    score = score_windows(model, clips_windows(model, heldout_clips(25, seed=7, scene=SCENE)))
    assert score.accuracy >= 0.95
