"""``cellctl fusion train | eval | bench``: the fused-command classifier from the command line."""

from __future__ import annotations

import argparse
import sys

from cellctl.fusion.model import DEFAULT_MODEL_PATH, FusionModelError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    train = sub.add_parser("train", help="train the MLP on the grammar-generated dataset and save it")
    train.add_argument("--out", default=str(DEFAULT_MODEL_PATH), help="model path (.pt; the .json goes beside it)")
    train.add_argument("--seed", type=int, default=0, help="seed of the data, the split and the weights")
    train.add_argument("--epochs", type=int, default=300, help="most epochs (early stopping may end sooner)")
    train.add_argument("--patience", type=int, default=100, help="early-stopping patience in epochs (paper: 100)")
    train.add_argument("--lr", type=float, default=4e-3, help="SGD learning rate (paper: 4e-3)")
    train.add_argument("--momentum", type=float, default=0.9, help="SGD momentum (the paper names none; 0 = plain)")
    train.add_argument("--batch-size", type=int, default=64, help="batch size (paper: 64)")
    train.add_argument("--samples", type=int, default=8000, help="generated training windows")
    train.add_argument("--val-samples", type=int, default=2000, help="generated validation windows")
    train.add_argument("--eval-sequences", type=int, default=4000, help="held-out windows of the final evaluation")
    train.add_argument("--holdout", type=float, default=0.2, help="fraction of undefined combinations held out")
    train.add_argument("--window-s", type=float, default=2.0, help="recognition window of the generated sequences")
    train.add_argument("--every", type=int, default=10, help="print progress every N epochs")
    train.add_argument("--force", action="store_true", help="save even if a table row is misclassified")
    ev = sub.add_parser("eval", help="accuracy on the table rows and held-out data, and the confusion matrix")
    ev.add_argument("--model", default="", help="model path (default: the one shipped in the package)")
    ev.add_argument("--seed", type=int, default=12345, help="seed of the held-out generated windows")
    ev.add_argument("--sequences", type=int, default=4000, help="number of held-out generated windows")
    bench = sub.add_parser("bench", help="fusion latency after the window closes")
    bench.add_argument("--model", default="", help="model path (default: the shipped one)")
    bench.add_argument("--windows", type=int, default=2000, help="windows to time")


def main(args: argparse.Namespace) -> int:
    try:
        if args.action == "train":
            return _train(args)
        if args.action == "eval":
            return _eval(args)
        if args.action == "bench":
            return _bench(args)
    except FusionModelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    raise SystemExit(f"unknown action {args.action!r}")


def _train(args: argparse.Namespace) -> int:
    from cellctl.fusion.train import TrainSettings, evaluate, train

    settings = TrainSettings(
        seed=args.seed,
        lr=args.lr,
        momentum=args.momentum,
        batch_size=args.batch_size,
        patience=args.patience,
        max_epochs=args.epochs,
        samples=args.samples,
        val_samples=args.val_samples,
        holdout_fraction=args.holdout,
        window_s=args.window_s,
    )
    print(f"training the fusion MLP 4-64-64-15: SGD lr {settings.lr:g} momentum {settings.momentum:g} "
          f"batch {settings.batch_size}, patience {settings.patience}, at most {settings.max_epochs} epochs, "
          f"seed {settings.seed}")  # fmt: skip

    def progress(epoch: int, train_loss: float, val_loss: float, best: float, since_best: int) -> None:
        if epoch == 1 or epoch % max(args.every, 1) == 0:
            print(f"epoch {epoch:5d}  train loss {train_loss:.5f}  val loss {val_loss:.5f}  "
                  f"best {best:.5f}  ({since_best} since best)", flush=True)  # fmt: skip

    result = train(settings, progress)
    print(f"stopped after {result.epochs} epochs ({result.stopped_by}); best epoch {result.best_epoch}, "
          f"val loss {result.best_val_loss:.5f}; {result.seconds:.1f} s")  # fmt: skip
    evaluation = evaluate(result.classifier, sequences=args.eval_sequences)
    _print_eval(evaluation)
    if evaluation.rows_correct != evaluation.rows_total and not args.force:
        print("not saved: a table row is misclassified (train longer, or --force)", file=sys.stderr)
        return 1
    result.classifier.metadata["training"]["evaluation"] = _summary(evaluation)
    pt_path, json_path = result.classifier.save(args.out)
    print(f"saved {pt_path} and {json_path}")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from cellctl.fusion.model import FusionClassifier
    from cellctl.fusion.train import evaluate

    classifier = FusionClassifier.load(args.model or None)
    training = classifier.metadata.get("training", {})
    print(f"model {args.model or DEFAULT_MODEL_PATH}: seed {training.get('settings', {}).get('seed')}, "
          f"{training.get('epochs')} epochs ({training.get('stopped_by')})")  # fmt: skip
    evaluation = evaluate(classifier, seed=args.seed, sequences=args.sequences)
    _print_eval(evaluation)
    return 0 if evaluation.rows_correct == evaluation.rows_total else 1


def _bench(args: argparse.Namespace) -> int:
    from cellctl.fusion.bench import measure_latency

    print(f"{'stage':<52s} {'median ms':>10s} {'p99 ms':>10s}")
    for name, median_ms, p99_ms in measure_latency(windows=args.windows, model_path=args.model or None):
        print(f"{name:<52s} {median_ms:>10.4f} {p99_ms:>10.4f}")
    return 0


def _summary(e: object) -> dict:
    from cellctl.fusion.train import Evaluation

    assert isinstance(e, Evaluation)
    return {
        "rows": f"{e.rows_correct}/{e.rows_total}",
        "held_out_undefined_to_empty": f"{e.held_out_empty}/{e.held_out_total}",
        "held_out_undefined_to_motion": f"{e.held_out_motion}/{e.held_out_total}",
        "undefined_to_motion": f"{e.undefined_motion}/{e.undefined_total}",
        "held_out_windows_accuracy": round(e.sequences_accuracy, 5),
    }


def _print_eval(e: object) -> None:
    from cellctl.fusion.train import Evaluation, format_confusion

    assert isinstance(e, Evaluation)
    print(f"table rows (grammar combinations): {e.rows_correct}/{e.rows_total} = {100 * e.rows_accuracy:.1f} %")
    for tensor, want, got in e.row_errors:
        print(f"  row {tensor}: expected {want}, got {got}")
    if e.held_out_total:
        print(f"held-out undefined combinations (never trained on): {e.held_out_total}; classifier alone gives "
              f"EMPTY_COMMAND for {e.held_out_empty} ({100 * e.held_out_empty / e.held_out_total:.1f} %), "
              f"a motion command for {e.held_out_motion}")  # fmt: skip
    print(f"all undefined combinations: {e.undefined_total}; classifier alone gives a motion command for "
          f"{e.undefined_motion}; after the grammar check: 0 (by construction, see cellctl.fusion.decision)")
    print(f"held-out generated windows (new seed, all combinations): {e.sequences_correct}/{e.sequences_total} "
          f"= {100 * e.sequences_accuracy:.2f} %")  # fmt: skip
    print("confusion matrix (rows: grammar label, columns: classifier output):")
    print(format_confusion(e.confusion))
