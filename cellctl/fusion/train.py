"""Training and evaluation of the fusion MLP (paper §III-A; reference/fusion.md §1.5).

SGD with batch 64 and learning rate 4e-3 on cross-entropy, early stopping with a patience of 100
epochs on the validation loss (the best weights are kept). The paper names no momentum; plain SGD
at 4e-3 needs far more steps on these ordinal inputs, so momentum 0.9 is the default (``--momentum
0`` gives plain SGD). The data come from :mod:`cellctl.fusion.dataset`.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from cellctl.fusion import dataset, grammar
from cellctl.fusion.model import FusionClassifier, FusionMLP, metadata_for
from cellctl.messages import FusedId


@dataclass(frozen=True)
class TrainSettings:
    seed: int = 0
    lr: float = 4e-3
    momentum: float = 0.9
    batch_size: int = 64
    patience: int = 100
    min_delta: float = 1e-5  # a validation-loss drop smaller than this is no improvement
    max_epochs: int = 600
    samples: int = 8000  # generated training windows (plus one copy of every training combination)
    val_samples: int = 2000
    row_copies: int = 20  # extra copies of each table row's tensor in the training set
    holdout_fraction: float = 0.2  # of the undefined combinations, never trained on
    window_s: float = 2.0
    slots_per_channel: int = 2
    time_limit_s: float | None = None  # stop early after this much wall time (tests)
    threads: int = 1  # torch threads while training: one is fastest for this tiny MLP, and far faster on a busy CPU


@dataclass
class TrainResult:
    classifier: FusionClassifier
    epochs: int
    best_epoch: int
    best_val_loss: float
    stopped_by: str
    seconds: float
    history: list[tuple[int, float, float]] = field(default_factory=list)  # (epoch, train loss, val loss)


Progress = Callable[[int, float, float, float, int], None]  # epoch, train loss, val loss, best, epochs since best


def _training_arrays(s: TrainSettings, split: dataset.Split) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    held = set(split.held_out)
    k = s.slots_per_channel
    gen = dataset.generate(s.samples, s.seed, split.train, exclude=held, window_s=s.window_s, slots_per_channel=k)
    cover = dataset.combination_samples(split.train, k)
    rows = dataset.combination_samples(dataset.defined_combinations(k) * s.row_copies, k)
    val = dataset.generate(
        s.val_samples, s.seed + 7919, split.train, exclude=held, window_s=s.window_s, slots_per_channel=k
    )
    x = np.concatenate([gen.x, cover.x, rows.x])
    y = np.concatenate([gen.y, cover.y, rows.y])
    return x, y, val.x, val.y


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the process setting."""
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train(settings: TrainSettings = TrainSettings(), progress: Progress | None = None) -> TrainResult:  # noqa: B008
    """Train a classifier from scratch; deterministic for a given seed on one machine."""
    with torch_threads(settings.threads):
        return _train(settings, progress)


def _train(s: TrainSettings, progress: Progress | None) -> TrainResult:
    start = time.perf_counter()
    torch.manual_seed(s.seed)
    generator = torch.Generator().manual_seed(s.seed)
    split = dataset.split_combinations(s.seed, s.holdout_fraction, s.slots_per_channel)
    x_np, y_np, xv_np, yv_np = _training_arrays(s, split)
    x, y = torch.from_numpy(x_np), torch.from_numpy(y_np)
    xv, yv = torch.from_numpy(xv_np), torch.from_numpy(yv_np)
    net = FusionMLP(input_size=2 * s.slots_per_channel)
    opt = torch.optim.SGD(net.parameters(), lr=s.lr, momentum=s.momentum)
    loss_fn = nn.CrossEntropyLoss()
    best_state = {k: v.clone() for k, v in net.state_dict().items()}
    best_val, best_epoch, since_best, stopped_by = float("inf"), 0, 0, "max_epochs"
    history: list[tuple[int, float, float]] = []
    epoch = 0
    for epoch in range(1, s.max_epochs + 1):
        net.train()
        perm = torch.randperm(len(x), generator=generator)
        total = 0.0
        for i in range(0, len(x), s.batch_size):
            idx = perm[i : i + s.batch_size]
            opt.zero_grad()
            loss = loss_fn(net(x[idx]), y[idx])
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        net.eval()
        with torch.no_grad():
            val_loss = float(loss_fn(net(xv), yv))
        train_loss = total / len(x)
        history.append((epoch, train_loss, val_loss))
        if val_loss < best_val - s.min_delta:
            best_val, best_epoch, since_best = val_loss, epoch, 0
            best_state = {k: v.clone() for k, v in net.state_dict().items()}
        else:
            since_best += 1
        if progress:
            progress(epoch, train_loss, val_loss, best_val, since_best)
        if since_best >= s.patience:
            stopped_by = f"early stopping (patience {s.patience})"
            break
        if s.time_limit_s is not None and time.perf_counter() - start > s.time_limit_s:
            stopped_by = f"time limit {s.time_limit_s:g} s"
            break
    net.load_state_dict(best_state)
    seconds = time.perf_counter() - start
    record: dict[str, Any] = {
        "settings": asdict(s),
        "optimizer": "SGD",
        "loss": "cross-entropy (mean over the batch)",
        "epochs": epoch,
        "best_epoch": best_epoch,
        "best_val_loss": best_val,
        "stopped_by": stopped_by,
        "seconds": round(seconds, 1),
        "train_windows": int(len(x)),
        "torch": torch.__version__,
        "held_out_undefined": [list(c) for c in split.held_out],
    }
    classifier = FusionClassifier(net, metadata_for(s.slots_per_channel, record))
    return TrainResult(classifier, epoch, best_epoch, best_val, stopped_by, seconds, history)


# ---------------------------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class Evaluation:
    rows_correct: int  # of the 15 table rows, classifier alone
    rows_total: int
    row_errors: tuple[tuple[tuple[int, ...], str, str], ...]  # (tensor, expected, predicted)
    held_out_total: int  # undefined combinations never trained on
    held_out_empty: int  # ... the classifier maps to EMPTY_COMMAND
    held_out_motion: int  # ... the classifier maps to a motion command (the grammar check stops them)
    undefined_total: int  # every undefined combination
    undefined_motion: int  # ... mapped to a motion command by the classifier alone
    sequences_total: int  # generated held-out windows (new seed, all combinations)
    sequences_correct: int
    confusion: np.ndarray  # (15, 15): rows = grammar label, columns = classifier arg-max

    @property
    def rows_accuracy(self) -> float:
        return self.rows_correct / self.rows_total

    @property
    def sequences_accuracy(self) -> float:
        return self.sequences_correct / max(self.sequences_total, 1)


def held_out_of(classifier: FusionClassifier) -> list[tuple[int, ...]]:
    held = classifier.metadata.get("training", {}).get("held_out_undefined", [])
    return [tuple(int(v) for v in c) for c in held]


def evaluate(classifier: FusionClassifier, seed: int = 12345, sequences: int = 4000) -> Evaluation:
    """Table rows, held-out undefined combinations, and generated held-out windows."""
    k = classifier.slots_per_channel
    rows = dataset.combination_samples(dataset.defined_combinations(k), k)
    row_pred = classifier.predict_proba_batch(rows.x).argmax(axis=1)
    errors = tuple(
        (tuple(int(v) for v in rows.x[i]), FusedId(int(rows.y[i])).name, FusedId(int(row_pred[i])).name)
        for i in np.flatnonzero(row_pred != rows.y)
    )
    motion = np.array([int(c) in grammar.MOTION_COMMANDS for c in FusedId])
    held = held_out_of(classifier)
    held_pred = classifier.predict_proba_batch(np.asarray(held, np.float32).reshape(-1, 2 * k)).argmax(axis=1)
    undefined = [c for c in dataset.all_combinations(k) if not dataset.is_defined_combo(c, k)]
    und_pred = classifier.predict_proba_batch(np.asarray(undefined, np.float32)).argmax(axis=1)
    gen = dataset.generate(sequences, seed, dataset.all_combinations(k), slots_per_channel=k)
    gen_pred = classifier.predict_proba_batch(gen.x).argmax(axis=1)
    confusion = np.zeros((len(FusedId), len(FusedId)), dtype=np.int64)
    np.add.at(confusion, (gen.y, gen_pred), 1)
    return Evaluation(
        rows_correct=int((row_pred == rows.y).sum()),
        rows_total=len(rows.y),
        row_errors=errors,
        held_out_total=len(held),
        held_out_empty=int((held_pred == FusedId.EMPTY_COMMAND).sum()),
        held_out_motion=int(motion[held_pred].sum()) if len(held) else 0,
        undefined_total=len(undefined),
        undefined_motion=int(motion[und_pred].sum()),
        sequences_total=len(gen.y),
        sequences_correct=int((gen_pred == gen.y).sum()),
        confusion=confusion,
    )


def format_confusion(confusion: np.ndarray) -> str:
    """The confusion matrix as a table: rows = true (grammar) class, columns = predicted id."""
    head = "true \\ predicted".ljust(34) + "".join(f"{i:>6d}" for i in range(len(FusedId)))
    lines = [head]
    for c in FusedId:
        lines.append(f"{int(c):>2d} {c.name:<31s}" + "".join(f"{n:>6d}" for n in confusion[int(c)]))
    return "\n".join(lines)
