"""Training of the gesture classifier on synthetic (and optionally recorded) windows, with early stopping."""

from __future__ import annotations

import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import torch
from torch import nn

from cellctl.gestures.dataset import Windows, WindowSpec, recorded_windows, synthetic_windows
from cellctl.gestures.model import GestureModel, ModelSpec
from cellctl.gestures.synthetic import GENERATOR_VERSION, Scene


@dataclass(frozen=True)
class TrainSettings:
    clips_per_class: int = 500
    val_clips_per_class: int = 100
    windows_per_clip: int = 4
    idle_factor: int = 2  # idle clips per gesture clip
    epochs: int = 60
    patience: int = 10
    batch_size: int = 128
    learning_rate: float = 2e-3
    weight_decay: float = 1e-4
    label_smoothing: float = 0.05
    seed: int = 0
    threads: int = 2
    recorded: tuple[str, ...] = field(default_factory=tuple)
    model: ModelSpec = field(default_factory=ModelSpec)


@dataclass(frozen=True)
class TrainResult:
    model: GestureModel
    epochs_run: int
    best_epoch: int
    best_val_loss: float
    val_accuracy: float
    train_windows: int
    val_windows: int
    seconds: float
    history: list[dict[str, float]]


def _window_spec(model: ModelSpec) -> WindowSpec:
    return WindowSpec(window_frames=model.window_frames, rate_hz=model.rate_hz,
                      visibility_threshold=model.visibility_threshold)


def build_datasets(settings: TrainSettings, scene: Scene, log: Callable[[str], None]) -> tuple[Windows, Windows]:
    spec = _window_spec(settings.model)
    log(f"generating {settings.clips_per_class} training clips per gesture class and "
        f"{settings.idle_factor * settings.clips_per_class} idle clips (seed {settings.seed}) ...")
    train = synthetic_windows(settings.clips_per_class, settings.seed, "train", scene, spec,
                              windows_per_clip=settings.windows_per_clip, idle_factor=settings.idle_factor)
    val = synthetic_windows(settings.val_clips_per_class, settings.seed, "val", scene, spec,
                            windows_per_clip=settings.windows_per_clip, idle_factor=settings.idle_factor)
    if settings.recorded:
        rec = recorded_windows(list(settings.recorded), scene.geometry.up_in_sensor, spec)
        log(f"recorded windows: {len(rec)} {rec.counts()}")
        if len(rec):
            # Every fifth recorded window validates, the rest trains.
            is_val = (np.arange(len(rec)) % 5) == 4
            train = Windows.concat([train, Windows(rec.x[~is_val], rec.y[~is_val], rec.source[~is_val])])
            val = Windows.concat([val, Windows(rec.x[is_val], rec.y[is_val], rec.source[is_val])])
    log(f"train windows {len(train)} {train.counts()}; validation windows {len(val)} {val.counts()}")
    return train, val


def _evaluate(net: nn.Module, x: torch.Tensor, y: torch.Tensor, loss_fn: nn.Module) -> tuple[float, float]:
    net.eval()
    with torch.inference_mode():
        logits = torch.cat([net(x[i: i + 2048]) for i in range(0, len(x), 2048)])
        return float(loss_fn(logits, y)), float((logits.argmax(1) == y).float().mean())


def train_model(
    settings: TrainSettings,
    scene: Scene,
    log: Callable[[str], None] = print,
    datasets: tuple[Windows, Windows] | None = None,
) -> TrainResult:
    """Train a fresh model; keeps the weights of the best validation loss (early stopping)."""
    t_start = time.perf_counter()
    torch.set_num_threads(settings.threads)
    train, val = datasets if datasets is not None else build_datasets(settings, scene, log)
    if len(train) == 0 or len(val) == 0:
        raise ValueError("no training or validation windows: increase clips_per_class")
    model = GestureModel.new(settings.model, settings.seed)
    net = model.net
    gen = torch.Generator().manual_seed(settings.seed)
    x_tr, y_tr = torch.from_numpy(train.x), torch.from_numpy(train.y)
    x_va, y_va = torch.from_numpy(val.x), torch.from_numpy(val.y)
    counts = torch.bincount(y_tr, minlength=len(settings.model.classes)).float().clamp(min=1.0)
    weights = (counts.sum() / counts) / len(counts)
    loss_fn = nn.CrossEntropyLoss(weight=weights, label_smoothing=settings.label_smoothing)
    val_loss_fn = nn.CrossEntropyLoss()
    opt = torch.optim.Adam(net.parameters(), lr=settings.learning_rate, weight_decay=settings.weight_decay)
    sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=max(1, settings.patience // 3))
    best = (float("inf"), 0, 0.0)
    best_state = {k: v.clone() for k, v in net.state_dict().items()}
    history: list[dict[str, float]] = []
    epoch = 0
    for epoch in range(1, settings.epochs + 1):
        t_epoch = time.perf_counter()
        net.train()
        order = torch.randperm(len(x_tr), generator=gen)
        total, correct, seen = 0.0, 0, 0
        for start in range(0, len(order), settings.batch_size):
            idx = order[start: start + settings.batch_size]
            logits = net(x_tr[idx])
            loss = loss_fn(logits, y_tr[idx])
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            total += loss.item() * len(idx)
            correct += int((logits.argmax(1) == y_tr[idx]).sum())
            seen += len(idx)
        val_loss, val_acc = _evaluate(net, x_va, y_va, val_loss_fn)
        sched.step(val_loss)
        improved = val_loss < best[0] - 1e-4
        if improved:
            best = (val_loss, epoch, val_acc)
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        history.append({"epoch": epoch, "train_loss": total / seen, "train_acc": correct / seen,
                        "val_loss": val_loss, "val_acc": val_acc})
        log(f"epoch {epoch:3d}/{settings.epochs}  train loss {total / seen:.4f} acc {100 * correct / seen:5.1f}%  "
            f"val loss {val_loss:.4f} acc {100 * val_acc:5.1f}%  lr {opt.param_groups[0]['lr']:.1e}  "
            f"{time.perf_counter() - t_epoch:4.1f} s"
            + ("  *" if improved else ""))
        if epoch - best[1] >= settings.patience:
            log(f"early stop: no better validation loss for {settings.patience} epochs")
            break
    net.load_state_dict(best_state)
    net.eval()
    return TrainResult(model, epoch, best[1], best[0], best[2], len(train), len(val),
                       time.perf_counter() - t_start, history)


def training_record(settings: TrainSettings, result: TrainResult) -> dict[str, object]:
    """What goes into the model metadata's ``training`` entry."""
    s = asdict(settings)
    s.pop("model")
    return {
        **s,
        "recorded": list(settings.recorded),
        "generator_version": GENERATOR_VERSION,
        "epochs_run": result.epochs_run,
        "best_epoch": result.best_epoch,
        "best_val_loss": round(result.best_val_loss, 5),
        "val_accuracy": round(result.val_accuracy, 5),
        "train_windows": result.train_windows,
        "val_windows": result.val_windows,
        "train_seconds": round(result.seconds, 1),
        "torch_version": torch.__version__,
        "python": platform.python_version(),
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def train_and_save(settings: TrainSettings, scene: Scene, out: str | Path, log: Callable[[str], None] = print,
                   datasets: tuple[Windows, Windows] | None = None) -> tuple[Path, TrainResult]:
    result = train_model(settings, scene, log, datasets)
    out = Path(out)
    weights = out / "gesture_lstm.pt" if out.suffix != ".pt" else out
    path = result.model.save(weights, training=training_record(settings, result))
    log(f"best epoch {result.best_epoch}: validation accuracy {100 * result.val_accuracy:.1f}%; "
        f"wrote {path} and {path.with_suffix('.json').name} ({result.seconds:.0f} s)")
    return path, result


def recorded_paths(values: Sequence[str] | None) -> tuple[str, ...]:
    return tuple(values or ())
