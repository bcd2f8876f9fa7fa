"""``cellctl gestures``: train, evaluate, generate, detect, record.

- ``train``: generate synthetic clips (and read recorded ``.npz`` files), train the LSTM with early
  stopping, write ``gesture_lstm.pt`` + ``gesture_lstm.json``.
- ``eval``: window accuracy and confusion matrix on a held-out synthetic set (and recorded files),
  live-event behaviour, point-at area accuracy, per-window and per-frame latency.
- ``generate``: write a synthetic session to a recording file.
- ``detect``: run the recogniser over a source and print its events (one JSON object per line).
- ``record``: record camera landmarks to a file (needs the optional landmark model).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict

from cellctl.config import ConfigError, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)

    p = sub.add_parser("train", help="train the gesture classifier (synthetic + recorded data)")
    p.add_argument("--config", help="cellctl.toml (default: built-in defaults)")
    p.add_argument("--out", default="gesture_model", help="output directory or .pt path (default: %(default)s)")
    p.add_argument("--clips-per-class", type=int, default=500, help="synthetic training clips per class")
    p.add_argument("--val-clips-per-class", type=int, default=100, help="synthetic validation clips per class")
    p.add_argument("--windows-per-clip", type=int, default=4)
    p.add_argument("--epochs", type=int, default=60, help="maximum epochs")
    p.add_argument("--patience", type=int, default=10, help="early stopping: epochs without a better validation loss")
    p.add_argument("--idle-factor", type=int, default=2, help="idle (NO_GESTURE) clips per gesture clip")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--lr", type=float, default=2e-3, help="Adam learning rate")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--recorded", action="append", default=[], metavar="FILE.npz",
                   help="labelled recording to train on as well (repeatable)")

    p = sub.add_parser("eval", help="accuracy, confusion matrix, live events and latency")
    p.add_argument("--config")
    p.add_argument("--model", help="model .pt (default: gestures.model_path, else the shipped model)")
    p.add_argument("--clips-per-class", type=int, default=60, help="held-out synthetic clips per class")
    p.add_argument("--seed", type=int, default=7, help="seed of the held-out (test) streams")
    p.add_argument("--recorded", action="append", default=[], metavar="FILE.npz", help="labelled recording to score")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-events", action="store_true", help="skip the (slower) live-recogniser pass")

    p = sub.add_parser("generate", help="write a synthetic session as a recording file")
    p.add_argument("--config")
    p.add_argument("--out", required=True, metavar="FILE.npz")
    p.add_argument("--schedule", default="NO_GESTURE,POINT_AT,STOP,PAUSE",
                   help="comma-separated gestures, POINT_AT@area for a target (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clean", action="store_true", help="exact landmarks: no noise, dropouts or swaps, 30 fps")
    p.add_argument("--left-handed", action="store_true")

    p = sub.add_parser("detect", help="run the live recogniser over a landmark source and print events")
    p.add_argument("--config")
    p.add_argument("--model")
    p.add_argument("--source", default="synthetic:POINT_AT@left,STOP",
                   help="camera[:N] | file:PATH.npz | synthetic:GESTURE[@area],... (default: %(default)s)")
    p.add_argument("--realtime", action="store_true", help="pace recorded/synthetic frames by their stamps")
    p.add_argument("--seed", type=int, default=0, help="seed of a synthetic source")
    p.add_argument("--threads", type=int, default=1)

    p = sub.add_parser("record", help="record camera landmarks to a file (needs the landmark model)")
    p.add_argument("--config")
    p.add_argument("--out", required=True, metavar="FILE.npz")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--label", default=None, help="GestureId name for every frame (default: unlabelled)")
    p.add_argument("--camera", type=int, default=None, help="camera index (default: gestures.camera_index)")


def main(args: argparse.Namespace) -> int:
    from cellctl.gestures.camera import CameraError, LandmarkModelUnavailable
    from cellctl.gestures.frames import FrameError
    from cellctl.gestures.model import GestureModelError
    from cellctl.gestures.recording import RecordingError

    try:
        config = load_config(getattr(args, "config", None))
        return {"train": _train, "eval": _eval, "generate": _generate, "detect": _detect,
                "record": _record}[args.action](args, config)
    except (ConfigError, GestureModelError, RecordingError, FrameError, LandmarkModelUnavailable, CameraError,
            ValueError) as exc:
        print(f"cellctl gestures {args.action}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def _train(args: argparse.Namespace, config) -> int:
    from cellctl.gestures.synthetic import Scene
    from cellctl.gestures.train import TrainSettings, train_and_save

    for name in ("clips_per_class", "val_clips_per_class", "epochs", "patience", "batch_size", "threads",
                 "idle_factor"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least 1")
    settings = TrainSettings(
        clips_per_class=args.clips_per_class, val_clips_per_class=args.val_clips_per_class,
        windows_per_clip=args.windows_per_clip, idle_factor=args.idle_factor, epochs=args.epochs,
        patience=args.patience,
        batch_size=args.batch_size, learning_rate=args.lr, seed=args.seed, threads=args.threads,
        recorded=tuple(args.recorded),
    )
    train_and_save(settings, Scene.from_config(config), args.out, log=lambda m: print(m, flush=True))
    return 0


def _eval(args: argparse.Namespace, config) -> int:
    import torch

    from cellctl.gestures.evaluate import report
    from cellctl.gestures.model import GestureModel

    torch.set_num_threads(max(1, args.threads))
    model = GestureModel.load(args.model or config.gestures.model_path or None)
    text, _ = report(model, config, args.clips_per_class, args.seed, args.recorded, events=not args.no_events)
    print(text)
    return 0


def _generate(args: argparse.Namespace, config) -> int:
    from cellctl.gestures.recording import save_recording
    from cellctl.gestures.synthetic import Augment, Scene, make_session, parse_schedule, rng_for

    scene = Scene.from_config(config)
    seq, labels, clips = make_session(parse_schedule(args.schedule), rng_for(args.seed, "demo"), scene,
                                      Augment.clean() if args.clean else Augment(), left_handed=args.left_handed)
    save_recording(args.out, seq, labels, scene.geometry, note=f"synthetic: {args.schedule} (seed {args.seed})")
    print(f"wrote {args.out}: {len(seq)} frames, {seq.duration_s:.1f} s, clips "
          + ", ".join(c.gesture.name + (f"@{c.area}" if c.area else "") for c in clips))
    return 0


def _detect(args: argparse.Namespace, config) -> int:
    import torch

    from cellctl.gestures.geometry import SensorGeometry
    from cellctl.gestures.model import GestureModel
    from cellctl.gestures.pointat import PointAtSettings
    from cellctl.gestures.recognizer import GestureRecognizer, RecognizerSettings, run_source
    from cellctl.gestures.sources import open_source

    torch.set_num_threads(max(1, args.threads))
    model = GestureModel.load(args.model or config.gestures.model_path or None)
    source = open_source(args.source, config, realtime=args.realtime, seed=args.seed)
    geometry = getattr(source, "geometry", None) or SensorGeometry.from_config(config)
    recognizer = GestureRecognizer(model, geometry, RecognizerSettings.from_config(config),
                                   PointAtSettings.from_config(config))

    def emit(event) -> None:
        record = asdict(event)
        record["gesture"] = event.gesture.name
        print(json.dumps(record), flush=True)

    try:
        n = run_source(source.frames(), recognizer, emit)
    finally:
        source.close()
    s = recognizer.stats
    print(f"# {n} frames, {s.windows} windows, {s.events} events, {s.restarts} window restarts", file=sys.stderr)
    return 0


def _record(args: argparse.Namespace, config) -> int:
    import numpy as np

    from cellctl.gestures.camera import CameraSource
    from cellctl.gestures.frames import LandmarkSequence
    from cellctl.gestures.geometry import SensorGeometry
    from cellctl.gestures.recording import save_recording
    from cellctl.messages import GestureId

    label = None
    if args.label is not None:
        try:
            label = int(GestureId[args.label.upper()])
        except KeyError:
            known = ", ".join(g.name for g in GestureId)
            raise ValueError(f"unknown gesture {args.label!r} (known: {known})") from None
    source = CameraSource.from_config(config, args.camera)
    frames = []
    try:
        end = time.monotonic() + args.seconds
        while time.monotonic() < end:
            frames.append(source.read())
    finally:
        source.close()
    seq = LandmarkSequence.from_frames(frames)
    labels = None if label is None else np.full(len(seq), label, np.int8)
    save_recording(args.out, seq, labels, SensorGeometry.from_config(config), note="camera recording")
    print(f"wrote {args.out}: {len(seq)} frames, {len(seq) / max(seq.duration_s, 1e-9):.1f} fps")
    return 0
