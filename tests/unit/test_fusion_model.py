"""The shipped fusion MLP, its files, and (tiny) training runs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from cellctl.fusion import dataset, grammar
from cellctl.fusion.model import DEFAULT_MODEL_PATH, FusionClassifier, FusionMLP, FusionModelError
from cellctl.fusion.train import TrainSettings, evaluate, held_out_of, train
from cellctl.messages import FusedId


@pytest.fixture(scope="module")
def shipped() -> FusionClassifier:
    return FusionClassifier.load()


def test_the_shipped_model_is_the_paper_mlp(shipped: FusionClassifier) -> None:
    linears = [m for m in shipped.net.layers if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(4, 64), (64, 64), (64, 15)]
    assert sum(isinstance(m, torch.nn.ReLU) for m in shipped.net.layers) == 2
    assert shipped.metadata["input"]["layout"] == ["G_1", "G_2", "V_1", "V_2"]
    settings = shipped.metadata["training"]["settings"]
    assert (settings["lr"], settings["batch_size"], settings["patience"]) == (4e-3, 64, 100)
    assert shipped.metadata["training"]["optimizer"] == "SGD"


def test_every_grammar_combination_maps_to_its_command_with_the_shipped_model(shipped: FusionClassifier) -> None:
    for (g, v), command in grammar.GRAMMAR.items():
        probs = shipped.predict_proba([float(g), 0.0, float(v), 0.0])
        assert probs.sum() == pytest.approx(1.0, abs=1e-5)
        assert FusedId(int(np.argmax(probs))) == command, (g, v)
        assert probs[command] >= 0.8  # above the service's confidence threshold


def test_the_shipped_model_alone_maps_no_undefined_combination_to_a_motion_command(shipped: FusionClassifier) -> None:
    undefined = [c for c in dataset.all_combinations() if not dataset.is_defined_combo(c)]
    predicted = shipped.predict_proba_batch(np.asarray(undefined, np.float32)).argmax(axis=1)
    motion = [c for c, p in zip(undefined, predicted, strict=True) if FusedId(int(p)) in grammar.MOTION_COMMANDS]
    assert motion == []
    held = set(held_out_of(shipped))
    trained = [p for c, p in zip(undefined, predicted, strict=True) if c not in held]
    assert len(held) == 241 and all(p == FusedId.EMPTY_COMMAND for p in trained)


def test_evaluation_reports_rows_held_out_and_a_confusion_matrix(shipped: FusionClassifier) -> None:
    e = evaluate(shipped, seed=3, sequences=300)
    assert (e.rows_correct, e.rows_total) == (15, 15) and e.row_errors == ()
    assert e.undefined_motion == 0 and e.held_out_motion == 0
    assert e.confusion.shape == (15, 15) and e.confusion.sum() == e.sequences_total == 300
    assert e.sequences_correct == int(np.trace(e.confusion))


def test_predict_refuses_a_wrong_input_shape(shipped: FusionClassifier) -> None:
    with pytest.raises(ValueError, match=r"shape \(n, 4\)"):
        shipped.predict_proba([1.0, 2.0])


# ---------------------------------------------------------------------------------- model files
@pytest.fixture
def copy(tmp_path: Path) -> Path:
    pt = tmp_path / "m.pt"
    shutil.copy(DEFAULT_MODEL_PATH, pt)
    shutil.copy(DEFAULT_MODEL_PATH.with_suffix(".json"), pt.with_suffix(".json"))
    return pt


def _edit_meta(pt: Path, **changes: object) -> None:
    path = pt.with_suffix(".json")
    meta = json.loads(path.read_text())
    meta.update(changes)
    path.write_text(json.dumps(meta))


def test_a_copied_model_loads_and_predicts_the_same(copy: Path, shipped: FusionClassifier) -> None:
    other = FusionClassifier.load(copy)
    x = np.asarray(dataset.all_combinations()[:50], np.float32)
    assert np.allclose(other.predict_proba_batch(x), shipped.predict_proba_batch(x))
    assert FusionClassifier.load(copy.with_suffix(".json")).input_size == 4  # either file names the model


def test_missing_files_say_how_to_get_a_model(tmp_path: Path, copy: Path) -> None:
    with pytest.raises(FusionModelError, match="file not found.*cellctl fusion train"):
        FusionClassifier.load(tmp_path / "nothing.pt")
    copy.with_suffix(".json").unlink()
    with pytest.raises(FusionModelError, match=r"m\.json: file not found"):
        FusionClassifier.load(copy)


def test_corrupt_weights_give_a_clear_error(copy: Path) -> None:
    copy.write_bytes(b"this is not a torch file")
    _edit_meta(copy, weights_sha256=None)
    with pytest.raises(FusionModelError, match="not a readable PyTorch weights file"):
        FusionClassifier.load(copy)


def test_weights_that_do_not_match_their_recorded_hash_are_refused(copy: Path) -> None:
    blob = bytearray(copy.read_bytes())
    blob[-30] ^= 0xFF
    copy.write_bytes(bytes(blob))
    with pytest.raises(FusionModelError, match="SHA-256"):
        FusionClassifier.load(copy)


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("{not json", "not valid JSON"),
        ('{"format": "something-else"}', "not cellctl-fusion-mlp metadata"),
        ('["a list"]', "not cellctl-fusion-mlp metadata"),
    ],
)
def test_bad_metadata_gives_a_clear_error(copy: Path, text: str, fragment: str) -> None:
    copy.with_suffix(".json").write_text(text)
    with pytest.raises(FusionModelError, match=fragment):
        FusionClassifier.load(copy)


@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"version": 99}, "format version 99"),
        ({"classes": [c.name for c in FusedId][::-1]}, "classes .* differ"),
        ({"voice_classes": ["NULL", "YES"]}, "voice_classes .* differ"),
        ({"layers": [4, 64, 64, 10]}, "do not fit"),
        ({"input": {}}, "lacks the input layout"),
    ],
)
def test_metadata_that_does_not_fit_this_cellctl_is_refused(copy: Path, changes: dict, fragment: str) -> None:
    _edit_meta(copy, **changes)
    with pytest.raises(FusionModelError, match=fragment):
        FusionClassifier.load(copy)


def test_weights_of_another_shape_are_refused(copy: Path) -> None:
    torch.save(FusionMLP(hidden=32).state_dict(), copy)
    _edit_meta(copy, weights_sha256=None)
    with pytest.raises(FusionModelError, match="has shape"):
        FusionClassifier.load(copy)
    torch.save({"w": torch.zeros(3)}, copy)
    with pytest.raises(FusionModelError, match="are not those of the MLP"):
        FusionClassifier.load(copy)


def test_non_finite_weights_are_refused(copy: Path) -> None:
    net = FusionMLP()
    with torch.no_grad():
        net.layers[0].weight[0, 0] = float("nan")
    torch.save(net.state_dict(), copy)
    _edit_meta(copy, weights_sha256=None)
    with pytest.raises(FusionModelError, match="NaN or infinite"):
        FusionClassifier.load(copy)


# ---------------------------------------------------------------------------------- training
TINY = TrainSettings(samples=256, val_samples=128, max_epochs=2, row_copies=2)


def test_tiny_training_is_deterministic_and_saves_a_loadable_model(tmp_path: Path) -> None:
    a, b = train(TINY), train(TINY)
    state_a, state_b = a.classifier.net.state_dict(), b.classifier.net.state_dict()
    for name, weights in state_a.items():
        assert torch.equal(weights, state_b[name]), name
    assert a.epochs == 2 and len(a.history) == 2 and a.stopped_by == "max_epochs"
    pt, js = a.classifier.save(tmp_path / "tiny.pt")
    loaded = FusionClassifier.load(pt)
    assert loaded.metadata["training"]["settings"]["seed"] == 0
    assert json.loads(js.read_text())["weights_sha256"]
    x = np.asarray(dataset.defined_combinations(), np.float32)
    assert np.allclose(loaded.predict_proba_batch(x), a.classifier.predict_proba_batch(x))


def test_training_learns_and_early_stopping_keeps_the_best_epoch() -> None:
    progress: list[int] = []
    result = train(
        TrainSettings(samples=256, val_samples=128, max_epochs=50, patience=1, min_delta=1e9, row_copies=2),
        progress=lambda epoch, *_: progress.append(epoch),
    )
    assert result.stopped_by == "early stopping (patience 1)"
    assert result.epochs == 2 and result.best_epoch == 1 and progress == [1, 2]
    first_val = result.history[0][2]
    assert result.best_val_loss == pytest.approx(first_val)


def test_a_few_epochs_already_lower_the_loss() -> None:
    result = train(TrainSettings(samples=512, val_samples=128, max_epochs=4, row_copies=2))
    losses = [train_loss for _e, train_loss, _v in result.history]
    assert losses[-1] < losses[0]


def test_dataset_covers_the_finite_input_space() -> None:
    combos = dataset.all_combinations()
    assert len(combos) == 10 * 122 and len(set(combos)) == len(combos)
    split = dataset.split_combinations(seed=0, holdout_fraction=0.2)
    assert set(dataset.defined_combinations()) <= set(split.train)
    assert not set(split.train) & set(split.held_out)
    samples = dataset.generate(400, seed=1, combos=split.train, exclude=set(split.held_out))
    assert samples.x.shape == (400, 4) and samples.x.dtype == np.float32
    assert not {tuple(int(v) for v in row) for row in samples.x} & set(split.held_out)
    for row, label in zip(samples.x, samples.y, strict=True):
        assert dataset.label_of(tuple(int(v) for v in row)) == label
    assert 0.3 < samples.defined.mean() < 0.95
