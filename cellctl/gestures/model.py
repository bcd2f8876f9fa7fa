"""The gesture classifier: an LSTM over feature windows followed by fully connected layers (torch).

A model on disk is two files side by side: ``NAME.pt`` (the weights, a plain ``state_dict`` read with
``torch.load(weights_only=True)``) and ``NAME.json`` (metadata: format, version, class names, feature
layout, window length and rate, architecture, training record, and the SHA-256 of the ``.pt``).
:meth:`GestureModel.load` checks all of it and raises :class:`GestureModelError` saying what is wrong.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cellctl.gestures.features import ENCODER_VERSION, FEATURE_SIZE, layout_description
from cellctl.messages import GestureId

MODEL_FORMAT = "cellctl-gesture-model"
MODEL_VERSION = 1
CLASS_NAMES = tuple(g.name for g in GestureId)
SHIPPED_MODEL = Path(__file__).resolve().parent / "models" / "gesture_lstm.pt"


class GestureModelError(ValueError):
    """A gesture model file or its metadata is missing, malformed or does not fit this code."""


@dataclass(frozen=True)
class ModelSpec:
    """Architecture and input contract of a gesture model (stored in its metadata)."""

    window_frames: int = 20
    rate_hz: float = 15.0
    feature_size: int = FEATURE_SIZE
    hidden_size: int = 64
    lstm_layers: int = 1
    fc_sizes: tuple[int, ...] = (64, 32)
    dropout: float = 0.2
    visibility_threshold: float = 0.5
    classes: tuple[str, ...] = CLASS_NAMES
    encoder_version: int = ENCODER_VERSION
    training: dict[str, Any] = field(default_factory=dict, compare=False)


class GestureNet(nn.Module):
    """LSTM(feature_size → hidden) over the window; its last output → FC + ReLU layers → class logits."""

    def __init__(self, spec: ModelSpec) -> None:
        super().__init__()
        self.lstm = nn.LSTM(spec.feature_size, spec.hidden_size, num_layers=spec.lstm_layers, batch_first=True)
        layers: list[nn.Module] = []
        width = spec.hidden_size
        for size in spec.fc_sizes:
            layers += [nn.Linear(width, size), nn.ReLU(), nn.Dropout(spec.dropout)]
            width = size
        layers.append(nn.Linear(width, len(spec.classes)))
        self.head = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(x)
        return self.head(out[:, -1])


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def metadata_path(weights_path: Path) -> Path:
    return weights_path.with_suffix(".json")


def _spec_from_metadata(meta: dict[str, Any], where: str) -> ModelSpec:
    if meta.get("format") != MODEL_FORMAT:
        raise GestureModelError(f"{where}: not a cellctl gesture model (format {meta.get('format')!r}, "
                                f"expected {MODEL_FORMAT!r})")
    if meta.get("version") != MODEL_VERSION:
        raise GestureModelError(f"{where}: model format version {meta.get('version')!r} is not supported "
                                f"(this code reads version {MODEL_VERSION}); retrain with `cellctl gestures train`")
    try:
        spec = ModelSpec(
            window_frames=int(meta["window_frames"]),
            rate_hz=float(meta["rate_hz"]),
            feature_size=int(meta["feature_size"]),
            hidden_size=int(meta["hidden_size"]),
            lstm_layers=int(meta["lstm_layers"]),
            fc_sizes=tuple(int(s) for s in meta["fc_sizes"]),
            dropout=float(meta["dropout"]),
            visibility_threshold=float(meta["visibility_threshold"]),
            classes=tuple(str(c) for c in meta["classes"]),
            encoder_version=int(meta["encoder_version"]),
            training=dict(meta.get("training", {})),
        )
    except KeyError as exc:
        raise GestureModelError(f"{where}: metadata lacks the key {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise GestureModelError(f"{where}: malformed metadata value ({exc})") from None
    if spec.classes != CLASS_NAMES:
        raise GestureModelError(f"{where}: model classes {list(spec.classes)} differ from this cell's gesture "
                                f"classes {list(CLASS_NAMES)}")
    if spec.feature_size != FEATURE_SIZE or spec.encoder_version != ENCODER_VERSION:
        raise GestureModelError(f"{where}: model expects {spec.feature_size} features from encoder version "
                                f"{spec.encoder_version}; this code encodes {FEATURE_SIZE} with version "
                                f"{ENCODER_VERSION}; retrain with `cellctl gestures train`")
    if spec.window_frames < 2 or spec.rate_hz <= 0.0 or spec.hidden_size < 1:
        raise GestureModelError(f"{where}: implausible window_frames/rate_hz/hidden_size in metadata")
    return spec


class GestureModel:
    """A loaded, ready-to-run gesture classifier (eval mode)."""

    def __init__(self, net: GestureNet, spec: ModelSpec, path: Path | None = None) -> None:
        self.net = net.eval()
        self.spec = spec
        self.path = path

    @classmethod
    def new(cls, spec: ModelSpec, seed: int = 0) -> GestureModel:
        torch.manual_seed(seed)
        return cls(GestureNet(spec), spec)

    @classmethod
    def load(cls, path: str | Path | None = None, threads: int | None = None) -> GestureModel:
        """Load ``path`` (a ``.pt`` with its ``.json`` beside it); ``None`` or ``""`` loads the shipped model.

        ``threads`` sets torch's (process-wide) thread count: batch-1 inference is fastest on one.
        """
        if threads is not None:
            torch.set_num_threads(max(1, int(threads)))
        weights = SHIPPED_MODEL if path in (None, "") else Path(path)
        if weights.is_dir():
            weights = weights / "gesture_lstm.pt"
        meta_file = metadata_path(weights)
        if not weights.is_file():
            raise GestureModelError(f"gesture model not found: {weights} (train one with `cellctl gestures train`, "
                                    "or leave gestures.model_path empty for the shipped model)")
        if not meta_file.is_file():
            raise GestureModelError(f"{weights}: its metadata file {meta_file.name} is missing")
        try:
            meta = json.loads(meta_file.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise GestureModelError(f"{meta_file}: not valid JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise GestureModelError(f"{meta_file}: metadata must be a JSON object")
        spec = _spec_from_metadata(meta, str(meta_file))
        digest = meta.get("weights_sha256")
        if digest is not None and digest != _sha256(weights):
            raise GestureModelError(f"{weights}: the weights do not match their metadata (SHA-256 differs): the file "
                                    "is corrupt or belongs to another model")
        try:
            state = torch.load(weights, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types for a bad file
            raise GestureModelError(f"{weights}: not a readable PyTorch weights file ({type(exc).__name__}: "
                                    f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise GestureModelError(f"{weights}: expected a state_dict of tensors")
        net = GestureNet(spec)
        expected = net.state_dict()
        missing = sorted(set(expected) - set(state))
        extra = sorted(set(state) - set(expected))
        if missing or extra:
            raise GestureModelError(f"{weights}: parameters do not fit the architecture in the metadata "
                                    f"(missing {missing[:3]}, unexpected {extra[:3]})")
        for key, tensor in expected.items():
            if tuple(state[key].shape) != tuple(tensor.shape):
                raise GestureModelError(f"{weights}: parameter {key} has shape {tuple(state[key].shape)}, "
                                        f"the architecture needs {tuple(tensor.shape)}")
            if not torch.isfinite(state[key]).all():
                raise GestureModelError(f"{weights}: parameter {key} contains NaN or infinite values")
        net.load_state_dict(state)
        return cls(net, spec, weights)

    def save(self, weights_path: str | Path, training: dict[str, Any] | None = None) -> Path:
        """Write ``NAME.pt`` and ``NAME.json``; returns the ``.pt`` path."""
        weights_path = Path(weights_path)
        weights_path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(self.net.state_dict(), weights_path)
        spec = self.spec if training is None else ModelSpec(**{**asdict(self.spec), "training": training})
        meta = {"format": MODEL_FORMAT, "version": MODEL_VERSION, **asdict(spec),
                "feature_layout": layout_description(), "weights_sha256": _sha256(weights_path)}
        meta["fc_sizes"] = list(spec.fc_sizes)
        meta["classes"] = list(spec.classes)
        metadata_path(weights_path).write_text(json.dumps(meta, indent=2) + "\n")
        self.spec, self.path = spec, weights_path
        return weights_path

    def check_windows(self, windows: np.ndarray) -> np.ndarray:
        """``windows`` as a float32 (B, window_frames, feature_size) array, or a clear error."""
        arr = np.asarray(windows, dtype=np.float32)
        if arr.ndim == 2:
            arr = arr[None]
        want = (self.spec.window_frames, self.spec.feature_size)
        if arr.ndim != 3 or arr.shape[1:] != want:
            raise GestureModelError(f"gesture window must have shape (batch, {want[0]}, {want[1]}) "
                                    f"or ({want[0]}, {want[1]}), got {np.shape(windows)}")
        if not np.all(np.isfinite(arr)):
            raise GestureModelError("gesture window contains NaN or infinite values")
        return arr

    def logits(self, windows: np.ndarray) -> np.ndarray:
        arr = self.check_windows(windows)
        with torch.inference_mode():
            return self.net(torch.from_numpy(arr)).numpy()

    def predict_proba(self, windows: np.ndarray, batch: int = 4096) -> np.ndarray:
        """Class probabilities (B, n_classes), columns in :class:`GestureId` order."""
        arr = self.check_windows(windows)
        parts = []
        with torch.inference_mode():
            for start in range(0, len(arr), batch):
                parts.append(torch.softmax(self.net(torch.from_numpy(arr[start: start + batch])), dim=1).numpy())
        return np.concatenate(parts) if parts else np.zeros((0, len(self.spec.classes)), dtype=np.float32)
