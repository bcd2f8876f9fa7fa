"""The perception process: multimodal fusion (and, with a landmark source, gesture recognition).

torch lives here and never in the control loop's process (DESIGN.md §2). ``cellctl run`` spawns
one :class:`PerceptionProcess`; inside it a :class:`~cellctl.fusion.service.FusionService`:

- takes voice inputs and gesture events from the ``fusion_in`` channel (the web process writes
  them: REST, Alexa, prompt answers, ``POST /v1/gestures``) and, with ``--gestures SPEC``, from
  the gesture recogniser running on a landmark source in a thread of this process;
- sends every fused command to the web process (``fused``: ``GET /v1/fused``) and a notice to the
  supervisor; the commands the loop understands go to the loop's mailbox (:func:`loop_commands_for`);
- sends its clarification prompts ("Did you mean …?") to the web process's ``robot_events``.

The process ignores SIGINT (Ctrl-C is the supervisor's: it stops the robot first), ends on
SIGTERM, and ends by itself when its parent dies. It lowers its priority and keeps off the
loop's core, like the predictor, so that a forward pass never shows in the loop's timing.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
from dataclasses import dataclass
from typing import Any

from cellctl.channels import Channel, ChannelError
from cellctl.child import ChildHandle
from cellctl.config import CellConfig
from cellctl.messages import FusedCommand, FusedId, GestureEvent, LoopCommand

log = logging.getLogger("cellctl.perception")
STEP_PERIOD_S = 0.01  # the fusion's time manager is stepped this often (window edges to ±10 ms)
NICE = 5  # added niceness: behind the loop, ahead of the predictor (STOP gestures pass through here)

# Fused commands the loop understands directly (the task layer, when hosted, handles all of them).
# Relaxing ones (CAN_GO, USER_MOVED, OBJECT_MOVED) become only a "recheck": the dialogue manager has
# already sent its resume / recheck when the words were spoken, and a resume re-sent when the window
# closes (≥ 2 s later) could undo a pause given in between. "recheck" never makes the robot faster.
LOOP_KIND_OF: dict[FusedId, str] = {
    FusedId.STOP: "stop",
    FusedId.PAUSE: "pause",
    FusedId.WAIT_FOR_COMMAND: "pause",
    FusedId.WAIT_TIME: "pause",  # the timed "go on by itself" is the task layer's
    FusedId.CAN_GO: "recheck",
    FusedId.USER_MOVED: "recheck",
    FusedId.OBJECT_MOVED: "recheck",
}


def loop_commands_for(fused: FusedCommand, now_s: float) -> list[LoopCommand]:
    """The control-loop commands a fused command means without a task layer (often none)."""
    kind = LOOP_KIND_OF.get(fused.command)
    if kind is None:
        return []
    return [LoopCommand(kind, now_s, source="fusion", detail=f"fused {fused.command.name}")]


def describe_fused(fused: FusedCommand) -> str:
    """One line: the command, its area, confidence and the inputs it was made of."""
    inputs = [f"gesture {g.gesture.name}" + (f"@{g.area}" if g.area else "") for g in fused.gestures]
    inputs += [f"voice {v.command.name}" + (f" ({v.text!r})" if v.text else "") for v in fused.voices]
    area = f" area {fused.area}" if fused.area else ""
    wait = f" wait {fused.wait_time_s:g} s" if fused.wait_time_s is not None else ""
    return f"{fused.command.name}{area}{wait} ({fused.confidence:.2f}) from {', '.join(inputs) or 'no inputs'}"


# ---------------------------------------------------------------------------------- in the process
@dataclass(frozen=True)
class PerceptionChannels:
    """What the perception process shares with the cell (picklable)."""

    fusion_in: Channel  # VoiceInput / GestureEvent ← web process (this process is its one reader)
    mailbox: Channel  # LoopCommand → the control loop
    fused: Channel  # FusedCommand → web process (GET /v1/fused)
    robot_events: Channel  # clarification prompts (dicts) → web process (voice API)
    notices: Channel  # dicts → the supervisor: ready, fused, gesture, prompt, source, error


@dataclass(frozen=True)
class PerceptionSpec:
    config: CellConfig
    channels: PerceptionChannels
    parent_pid: int
    gesture_source: str | None = None  # a landmark source spec (cellctl.gestures.sources.open_source)


class Perception:
    """The fusion service wired to the channels; :meth:`step` from the process's main loop."""

    def __init__(self, spec: PerceptionSpec) -> None:
        from cellctl.fusion.service import FusionService

        self.spec = spec
        self.ch = spec.channels
        self.fusion = FusionService.from_config(spec.config, on_fused=self.on_fused, on_prompt=self.on_prompt)
        self.fusion.add_source(self.ch.fusion_in.poll)
        self.gesture_thread: threading.Thread | None = None
        self.step_errors = 0

    def notice(self, kind: str, text: str, **data: Any) -> None:
        try:
            self.ch.notices.put({"kind": kind, "text": text, "stamp_s": time.monotonic(), **data})
        except ChannelError as exc:
            log.warning("notice not sent to the supervisor: %s", exc)

    def on_fused(self, fused: FusedCommand) -> None:
        sent = []
        for command in loop_commands_for(fused, time.monotonic()):
            try:
                self.ch.mailbox.put(command)
                sent.append(command.kind)
            except ChannelError as exc:
                log.error("fused %s not sent to the loop: %s", fused.command.name, exc)
        try:
            self.ch.fused.put(fused)
        except ChannelError as exc:
            log.error("fused %s not published to the web API: %s", fused.command.name, exc)
        self.notice("fused", describe_fused(fused), command=fused.command.name, area=fused.area, loop=sent)

    def on_prompt(self, prompt: dict[str, Any]) -> None:
        try:
            self.ch.robot_events.put(prompt)
        except ChannelError as exc:
            log.error("fusion prompt not sent to the voice API: %s", exc)
        if prompt.get("type") == "prompt":
            self.notice("prompt", str(prompt.get("text", "")), correlation_id=prompt.get("correlation_id"))

    def on_gesture(self, event: GestureEvent) -> None:
        self.fusion.submit(event)
        area = f" at {event.area}" if event.area else ""
        self.notice("gesture", f"{event.gesture.name}{area} ({event.confidence:.2f})", gesture=event.gesture.name)

    def start_gestures(self, stop: threading.Event) -> str:
        """Open the landmark source and the recogniser (errors raise: start-up fails); run them in a thread."""
        from cellctl.gestures.geometry import SensorGeometry
        from cellctl.gestures.model import GestureModel
        from cellctl.gestures.pointat import PointAtSettings
        from cellctl.gestures.recognizer import GestureRecognizer, RecognizerSettings
        from cellctl.gestures.sources import open_source

        config, spec = self.spec.config, self.spec.gesture_source
        model = GestureModel.load(config.gestures.model_path or None)
        source = open_source(spec, config, realtime=True)
        geometry = getattr(source, "geometry", None) or SensorGeometry.from_config(config)
        recognizer = GestureRecognizer(model, geometry, RecognizerSettings.from_config(config),
                                       PointAtSettings.from_config(config))  # fmt: skip
        restamp = not spec.startswith("camera")  # recorded / generated frames get this machine's clock

        def run() -> None:
            from cellctl.gestures.recognizer import run_source

            try:
                frames = run_source(source.frames(), recognizer, self.on_gesture, stop.is_set, restamp=restamp)
                if not stop.is_set():
                    self.notice("source", f"the landmark source {spec!r} ended after {frames} frames; "
                                "gestures are no longer recognised", level="warning")  # fmt: skip
            except Exception as exc:  # noqa: BLE001 - reported to the supervisor; fusion keeps serving voice
                log.exception("landmark source failed")
                self.notice("source", f"the landmark source {spec!r} failed ({type(exc).__name__}: {exc}); "
                            "gestures are no longer recognised", level="error")  # fmt: skip
            finally:
                source.close()

        self.gesture_thread = threading.Thread(target=run, name="gestures", daemon=True)
        self.gesture_thread.start()
        return f"gestures from {spec} (model {model.spec.window_frames} frames at {model.spec.rate_hz:g} Hz)"

    def step(self) -> None:
        try:
            self.fusion.step()
        except Exception:  # noqa: BLE001 - the service keeps serving; the cause is logged and counted
            self.step_errors += 1
            log.exception("fusion step failed")


def keep_off_loop_core(config: CellConfig, nice: int = NICE) -> list[str]:
    """``nice`` this process and move it off the core the loop pins itself to; returns what failed."""
    notes = []
    try:
        os.nice(nice)
    except OSError as exc:
        notes.append(f"could not renice the perception process: {exc}")
    try:
        allowed = sorted(os.sched_getaffinity(0))
        loop_cpu = allowed[-1] if config.loop.cpu < 0 else config.loop.cpu
        others = [c for c in allowed if c != loop_cpu]
        if others and loop_cpu in allowed:
            os.sched_setaffinity(0, others)
    except (AttributeError, OSError) as exc:
        notes.append(f"could not move the perception process off the loop's core: {exc}")
    return notes


def perception_process_main(spec: PerceptionSpec, ready: Any) -> None:
    """Entry point of the perception process (spawned): reports ("ready", text) or ("error", text)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s perception[%(process)d] %(levelname)s %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        import torch

        torch.set_num_threads(spec.config.gestures.threads)
        perception = Perception(spec)
        what = "fusion (voice and gesture inputs)"
        if spec.gesture_source:
            what += "; " + perception.start_gestures(stop)
    except Exception as exc:  # a bad model file, a missing camera: start-up fails with the reason
        ready.send(("error", f"{type(exc).__name__}: {exc}"))
        raise SystemExit(2) from None
    for note in keep_off_loop_core(spec.config):  # after start-up: torch imports on every core meanwhile
        log.warning("%s", note)
    ready.send(("ready", what))
    ready.close()
    while not stop.is_set():
        perception.step()
        if os.getppid() != spec.parent_pid:
            log.error("the supervisor (pid %d) is gone; the perception process exits", spec.parent_pid)
            break
        stop.wait(STEP_PERIOD_S)
    stats = dict(perception.fusion.stats)
    log.info("perception stopping: %s", stats)


class PerceptionProcess(ChildHandle):
    """The perception process, spawned early (torch imports while the robot connects), then awaited."""

    name = "perception process"

    def __init__(self, config: CellConfig, channels: PerceptionChannels, gesture_source: str | None = None) -> None:
        self.spec = PerceptionSpec(config, channels, os.getpid(), gesture_source)
        self._process: Any = None
        self._ready: Any = None
        self.description = ""

    def spawn(self) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._ready, sender = ctx.Pipe(duplex=False)
        self._process = ctx.Process(target=perception_process_main, args=(self.spec, sender),
                                    name="cellctl-perception", daemon=True)  # fmt: skip
        self._process.start()
        sender.close()

    def wait_ready(self, timeout_s: float = 90.0) -> str:
        """Block until the fusion model (and the landmark source) are up; RuntimeError with the reason if not."""
        if not self._ready.poll(timeout_s):
            self.stop()
            raise RuntimeError(f"the perception process did not start within {timeout_s:.0f} s")
        try:
            kind, text = self._ready.recv()
        except EOFError:
            self._process.join(5.0)
            code = self._process.exitcode
            raise RuntimeError(f"the perception process exited with code {code} while starting") from None
        if kind != "ready":
            self.stop()
            raise RuntimeError(f"the perception process failed to start: {text}")
        self.description = text
        return text



__all__ = ["LOOP_KIND_OF", "Perception", "PerceptionChannels", "PerceptionProcess", "PerceptionSpec",
           "describe_fused", "keep_off_loop_core", "loop_commands_for"]
