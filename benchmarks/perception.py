"""Perception latency: gesture inference, the landmark source's frame rate, and the fusion after a window closes.

Rows (batch 1, CPU, the thread count given):

- gesture LSTM inference per window (target: median <= 3 ms), landmark encoding per frame, and the
  live recogniser's whole per-frame step (encode + point-at filter + LSTM on model ticks), on
  held-out synthetic clips with the shipped model (or ``--model``);
- frames per second of the landmark source: MediaPipe Holistic on frames from ``--video`` or the
  camera (``--camera N``), or on a synthetic image when neither is given; "not installed" without
  the optional landmark model;
- the fusion rows of ``cellctl.fusion.bench.measure_latency()`` (target <= 1 ms), when it exists.

    .venv/bin/python benchmarks/perception.py [--repeats 2000] [--threads 1] [--camera 0 | --video F]
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time

import numpy as np

TARGET_GESTURE_MS = 3.0
TARGET_FUSION_MS = 1.0


def gesture_rows(model_path: str | None, repeats: int, clips_per_class: int) -> list[tuple[str, float, float, str]]:
    from cellctl.config import CellConfig
    from cellctl.gestures.evaluate import heldout_clips, measure_latency
    from cellctl.gestures.model import GestureModel
    from cellctl.gestures.synthetic import Scene

    config = CellConfig()
    model = GestureModel.load(model_path)
    clips = heldout_clips(clips_per_class, 7, Scene.from_config(config))
    rows = []
    for item in measure_latency(model, clips, config, repeats=repeats):
        target = f"<= {TARGET_GESTURE_MS:g} ms" if "inference" in item.name else ""
        rows.append((item.name + f" [{model.spec.window_frames} x {model.spec.feature_size}]"
                     if "inference" in item.name else item.name, item.median_ms, item.p99_ms, target))
    return rows


def landmark_fps(camera: int | None, video: str | None, frames: int) -> str:
    from cellctl.gestures.camera import LandmarkModelUnavailable, load_holistic

    try:
        holistic = load_holistic(1)
    except LandmarkModelUnavailable as exc:
        return f"not installed ({str(exc).split(':')[0]})"
    import cv2

    source = "synthetic 640x480 image (no person: a lower bound)"
    images: list[np.ndarray] = []
    cap = None
    if camera is not None or video is not None:
        cap = cv2.VideoCapture(camera if camera is not None else video)
        if not cap.isOpened():
            holistic.close()
            return f"cannot open {'camera ' + str(camera) if camera is not None else video}"
        source = f"camera {camera}" if camera is not None else video
    else:
        rng = np.random.default_rng(0)
        images = [rng.integers(0, 255, (480, 640, 3), dtype=np.uint8) for _ in range(4)]
    times = []
    try:
        for i in range(frames + 3):
            if cap is not None:
                ok, bgr = cap.read()
                if not ok:
                    break
                rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            else:
                rgb = images[i % len(images)]
            t = time.perf_counter()
            holistic.process(rgb)
            if i >= 3:  # the first frames include model start-up
                times.append(time.perf_counter() - t)
    finally:
        holistic.close()
        if cap is not None:
            cap.release()
    if not times:
        return f"no frames from {source}"
    median = float(np.median(times))
    return f"{1.0 / median:.1f} fps (median {1e3 * median:.1f} ms/frame over {len(times)} frames, {source})"


def fusion_rows() -> list[tuple[str, float, float, str]] | str:
    try:
        bench = importlib.import_module("cellctl.fusion.bench")
    except ImportError as exc:
        return f"cellctl.fusion.bench not available ({exc})"
    measure = getattr(bench, "measure_latency", None)
    if measure is None:
        return "cellctl.fusion.bench has no measure_latency()"
    return [(f"fusion: {name}", float(med), float(p99), f"<= {TARGET_FUSION_MS:g} ms")
            for name, med, p99 in measure()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=None, help="gesture model .pt (default: the shipped model)")
    parser.add_argument("--repeats", type=int, default=2000, help="inference repetitions")
    parser.add_argument("--clips-per-class", type=int, default=3, help="clips whose frames feed the per-frame rows")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--camera", type=int, default=None, help="measure the landmark source on this camera")
    parser.add_argument("--video", default=None, help="measure the landmark source on this video file")
    parser.add_argument("--landmark-frames", type=int, default=60)
    parser.add_argument("--json", action="store_true", help="print the rows as JSON too")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    rows = gesture_rows(args.model, args.repeats, args.clips_per_class)
    fusion = fusion_rows()
    if isinstance(fusion, list):
        rows += fusion
    fps = landmark_fps(args.camera, args.video, args.landmark_frames)

    width = max(len(r[0]) for r in rows) + 2
    print(f"perception latency, batch 1, torch threads {args.threads}, torch {torch.__version__}")
    print("stage".ljust(width) + "median ms".rjust(11) + "p99 ms".rjust(10) + "   target")
    for name, med, p99, target in rows:
        verdict = ""
        if target:
            limit = float(target.split()[1])
            verdict = "  ok" if med <= limit else "  MISSED"
        print(name.ljust(width) + f"{med:11.3f}{p99:10.3f}   {target}{verdict}")
    if isinstance(fusion, str):
        print(f"fusion: {fusion}")
    print(f"landmark source: {fps}")
    if args.json:
        print(json.dumps({"rows": [dict(zip(("name", "median_ms", "p99_ms", "target"), r, strict=True)) for r in rows],
                          "landmark_source": fps}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
