"""The fused-command classifier of the paper (§III-A): an MLP 4 → 64 → 64 → 15 with ReLU.

The last layer gives logits; softmax turns them into class probabilities (reference/fusion.md
§1.4). A model is two files side by side: ``<name>.pt`` (a PyTorch ``state_dict``, loaded with
``weights_only=True``) and ``<name>.json`` (architecture, input layout, class names, training
record and the SHA-256 of the ``.pt``). Loading checks all of it and raises
:class:`FusionModelError` naming the file and what is wrong. torch is imported here and nowhere
on the control loop's path.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from cellctl.messages import FusedId, GestureId, VoiceId

FORMAT = "cellctl-fusion-mlp"
FORMAT_VERSION = 1
MODELS_DIR = Path(__file__).resolve().parent / "models"
DEFAULT_MODEL_PATH = MODELS_DIR / "fusion_mlp.pt"
HIDDEN = 64


class FusionModelError(ValueError):
    """A fusion model file is missing, corrupt or does not fit this version of cellctl."""

    def __init__(self, path: str | Path, message: str) -> None:
        super().__init__(f"fusion model {path}: {message}")
        self.path = str(path)


class FusionMLP(nn.Module):
    """Three linear layers with ReLU in between; logits out."""

    def __init__(self, input_size: int = 4, hidden: int = HIDDEN, classes: int = len(FusedId)) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.Linear(input_size, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, classes),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


def layer_sizes(net: FusionMLP) -> list[int]:
    linears = [m for m in net.layers if isinstance(m, nn.Linear)]
    return [linears[0].in_features] + [m.out_features for m in linears]


def metadata_for(slots_per_channel: int, training: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON metadata of a model with the given input layout (weights hash added on save)."""
    k = slots_per_channel
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "layers": [2 * k, HIDDEN, HIDDEN, len(FusedId)],
        "activation": "relu",
        "output": "logits (softmax for probabilities)",
        "input": {
            "slots_per_channel": k,
            "layout": [f"G_{i + 1}" for i in range(k)] + [f"V_{i + 1}" for i in range(k)],
            "value": "i-th distinct GestureId / VoiceId of the window in stamp order as a float; 0 = empty slot",
        },
        "classes": [c.name for c in FusedId],
        "gesture_classes": [g.name for g in GestureId],
        "voice_classes": [v.name for v in VoiceId],
        "training": training or {},
    }


class FusionClassifier:
    """A trained :class:`FusionMLP` with its metadata; ``predict_proba`` is the inference call."""

    def __init__(self, net: FusionMLP, metadata: dict[str, Any]) -> None:
        self.net = net.eval()
        self.metadata = metadata
        self.slots_per_channel = int(metadata["input"]["slots_per_channel"])
        self.input_size = 2 * self.slots_per_channel

    # ------------------------------------------------------------------ inference
    def predict_proba(self, tensor: Sequence[float]) -> np.ndarray:
        """Class probabilities (length 15, indexed by ``FusedId``) for one window tensor."""
        return self.predict_proba_batch(np.asarray(tensor, dtype=np.float32).reshape(1, -1))[0]

    def predict_proba_batch(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.input_size:
            raise ValueError(f"fusion input must have shape (n, {self.input_size}), got {x.shape}")
        with torch.inference_mode():
            logits = self.net(torch.from_numpy(x))
            return torch.softmax(logits, dim=1).numpy()

    def predict(self, tensor: Sequence[float]) -> tuple[FusedId, float]:
        """The arg-max command and its probability."""
        probs = self.predict_proba(tensor)
        best = int(np.argmax(probs))
        return FusedId(best), float(probs[best])

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> tuple[Path, Path]:
        """Write ``path`` (.pt) and its ``.json`` metadata; returns both paths."""
        pt_path = Path(path).with_suffix(".pt")
        pt_path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(self.net.state_dict(), pt_path)
        meta = dict(self.metadata)
        meta["weights_sha256"] = hashlib.sha256(pt_path.read_bytes()).hexdigest()
        json_path = pt_path.with_suffix(".json")
        json_path.write_text(json.dumps(meta, indent=1) + "\n")
        self.metadata = meta
        return pt_path, json_path

    @classmethod
    def load(cls, path: str | Path | None = None) -> FusionClassifier:
        """Load and check a model (``None``: the one shipped in the package)."""
        pt_path = Path(path) if path else DEFAULT_MODEL_PATH
        if pt_path.suffix == ".json":
            pt_path = pt_path.with_suffix(".pt")
        json_path = pt_path.with_suffix(".json")
        for p in (pt_path, json_path):
            if not p.is_file():
                raise FusionModelError(p, "file not found (train one with `cellctl fusion train`)")
        meta = _read_metadata(json_path)
        blob = pt_path.read_bytes()
        want = meta.get("weights_sha256")
        if want is not None and hashlib.sha256(blob).hexdigest() != want:
            raise FusionModelError(pt_path, f"weights do not match the SHA-256 recorded in {json_path.name}")
        try:
            state = torch.load(pt_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several types for a corrupt file
            reason = f"{type(exc).__name__}: {exc}"
            raise FusionModelError(pt_path, f"not a readable PyTorch weights file ({reason})") from None
        layers = meta["layers"]
        net = FusionMLP(input_size=layers[0], hidden=layers[1], classes=layers[-1])
        _check_state(pt_path, net, state)
        net.load_state_dict(state)
        for name, tensor in net.state_dict().items():
            if not torch.isfinite(tensor).all():
                raise FusionModelError(pt_path, f"parameter {name} holds NaN or infinite values")
        return cls(net, meta)


def _read_metadata(json_path: Path) -> dict[str, Any]:
    try:
        meta = json.loads(json_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FusionModelError(json_path, f"metadata is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise FusionModelError(json_path, f"not {FORMAT} metadata (format={_get(meta, 'format')!r})")
    if meta.get("version") != FORMAT_VERSION:
        version = meta.get("version")
        raise FusionModelError(json_path, f"format version {version!r}, this cellctl reads {FORMAT_VERSION}")
    try:
        k = int(meta["input"]["slots_per_channel"])
        layers = [int(n) for n in meta["layers"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise FusionModelError(json_path, f"metadata lacks the input layout or layer sizes ({exc!r})") from None
    expected = metadata_for(k)
    if k < 1 or len(layers) != 4 or layers[0] != 2 * k or layers[-1] != len(FusedId) or layers[1] < 1:
        raise FusionModelError(json_path, f"layer sizes {layers} do not fit {2 * k} inputs and {len(FusedId)} classes")
    for key in ("classes", "gesture_classes", "voice_classes"):
        if meta.get(key) != expected[key]:
            raise FusionModelError(
                json_path, f"{key} {meta.get(key)} differ from this cellctl's {expected[key]}: retrain the model"
            )
    meta["layers"] = layers
    return meta


def _check_state(path: Path, net: FusionMLP, state: Any) -> None:
    if not isinstance(state, dict):
        raise FusionModelError(path, f"expected a state_dict, got {type(state).__name__}")
    want = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items() if isinstance(v, torch.Tensor)}
    if set(got) != set(want) or len(got) != len(state):
        raise FusionModelError(path, f"parameters {sorted(state)} are not those of the MLP {sorted(want)}")
    for k, shape in want.items():
        if got[k] != shape:
            raise FusionModelError(path, f"parameter {k} has shape {got[k]}, the MLP needs {shape}")


def _get(meta: Any, key: str) -> Any:
    return meta.get(key) if isinstance(meta, dict) else None

