"""``cellctl demo``: the simulated cell end to end (the README's main job).

    cellctl demo                     # 60 s, web API on voice.port (default 8080)
    cellctl demo --duration 30 --trace demo.npz && cellctl audit demo.npz

The story (about 30 s, then it starts over). The robot fetches a kit — a part from ``bin_b`` on
its right, one from ``bin_c`` behind it on the left (the arm swings round its back) — and brings it
to the ``left`` hand-over area, where the operator works: one trajectory of 7.1 s at full speed
(:func:`demo_route`). The operator walks from the shelf to that area before the robot sets off.

1. *Pass 1 — the operator makes room.* As the robot sets off, the predictor (its default
   settings) rolls the trajectory forward and sees the robot forced to slow down 5.5 s ahead, where
   the operator stands: ``PREDICTOR WARNING ...`` in the output, ``predictor.last_warning`` in
   ``/v1/status``, a robot prompt ("... can you step back?") in the voice API. The simulated
   operator hears it like an operator tool would (``GET /v1/events`` with its token), answers
   "yes" after a human reaction time (``POST /v1/prompts/{id}/answer``) and steps back. The loop
   re-checks the separation before it speeds up; the robot passes without slowing down.
2. *Pass 2 — the operator stays.* The same warning; the operator is busy and answers "no". The
   robot slows down and stops at the distance ISO/TS 15066 SSM requires, waits, and resumes by
   itself once the operator has walked away.

What runs, each in its own process, all on loopback: a simulated UR10e (``sim_backend.server``:
RTDE, Dashboard and script ports, ephemeral), ``cellctl run`` against it over RTDE (loop, web API,
predictor, perception, supervisor), and the simulated operator (``sim_backend.operator``) published
over the UDP human feed that a real tracker uses. :class:`DemoDirector` — in the supervisor, in
place of ``cellctl run --cycle``'s cycler — sends the robot's legs and cues the operator's walks;
the operator process (:class:`DemoActor`) answers the prompts by itself.

At the end: the run's figures, the predictor's warnings against the slowdowns that happened (with
their lead), and a summary of each pass. Exit status 0 after ``--duration`` or Ctrl-C, 1 if a part
died, 2 if start-up failed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import multiprocessing
import os
import queue
import secrets
import signal
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellctl.child import ChildHandle
from cellctl.config import CellConfig, ConfigError, load_config
from cellctl.messages import LoopCommand
from cellctl.run import EXIT_START_FAILED, Cell, Cycler, RunOptions, run_cell

log = logging.getLogger("cellctl.demo")

DEMO_AREA = "left"  # the hand-over area the robot brings the kit to (task.areas)
DEMO_BINS = ("bin_b", "bin_c")  # the bins it picks from, in order (task.bins)
MOODS = ("comply", "stay")  # pass 1, 2, 3, ...: the operator makes room, stays, makes room, ...
_MOOD_TEXT = {"comply": "asked to move, they will step back", "stay": "asked to move, they will say no: busy"}


def _mood(pass_number: int) -> str:
    return MOODS[(pass_number - 1) % len(MOODS)]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="cellctl.toml (default: the built-in simulated cell)")
    parser.add_argument("--duration", type=float, default=60.0, metavar="S", help="seconds to run (default 60)")
    parser.add_argument("--trace", metavar="FILE.npz", help="record every tick into a safety trace")
    parser.add_argument("--host", help="address the web API binds to (default: voice.bind_host)")
    parser.add_argument("--port", type=int, help="web API port (default: voice.port; 0 = any free port)")
    parser.add_argument("--scene", default="demo", choices=("demo", "random"),
                        help="the operator: the demo's story, or random walks (the robot fetches and returns)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random scene")
    parser.add_argument("--reaction", type=float, default=1.2, metavar="S",
                        help="the operator's reaction time to a prompt (default 1.2 s)")  # fmt: skip
    parser.add_argument("--no-predictor", action="store_true", help="do not start the predictor process")
    parser.add_argument("--no-fusion", action="store_true", help="do not start the perception (fusion) process")
    parser.add_argument("--gestures", metavar="SPEC", help="also recognise gestures from a landmark source "
                        "(camera[:N], file:PATH.npz, synthetic:POINT_AT@left,...)")  # fmt: skip
    parser.add_argument("--status-interval", type=float, default=1.0, metavar="S",
                        help="seconds between status lines (0: none)")  # fmt: skip


def main(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.config)
    except ConfigError as exc:
        print(f"cellctl demo: {exc}")
        return EXIT_START_FAILED
    if not args.duration > 0:
        print(f"cellctl demo: --duration must be positive, got {args.duration}")
        return EXIT_START_FAILED
    if not 0.0 <= args.reaction <= 10.0:
        print(f"cellctl demo: --reaction must be within 0..10 s, got {args.reaction}")
        return EXIT_START_FAILED
    if args.gestures and args.no_fusion:
        print("cellctl demo: --gestures needs the perception process (drop --no-fusion)")
        return EXIT_START_FAILED
    return run_demo(
        config,
        duration_s=args.duration,
        trace_path=args.trace,
        web_host=args.host,
        web_port=args.port,
        scene=args.scene,
        seed=args.seed,
        status_interval_s=args.status_interval,
        predictor=not args.no_predictor,
        fusion=not args.no_fusion,
        gesture_source=args.gestures,
        timing=DemoTiming(reaction_s=args.reaction),
    )


# ---------------------------------------------------------------------------------- the robot's route
@dataclass(frozen=True)
class DemoRoute:
    """The robot's two legs, joint space (rad): fetch (park → each bin: above, at, above → the area:
    above, at) and return (→ above the area → park). Each is one trajectory; the loop plans it
    rest-to-rest through the waypoints at the joint limits (``cellctl.planning``)."""

    area: str
    bins: tuple[str, ...]
    park_rad: tuple[float, ...]
    fetch_rad: tuple[tuple[float, ...], ...]
    return_rad: tuple[tuple[float, ...], ...]

    def nominal_s(self, limits: Any) -> tuple[float, float]:
        """Nominal (α = 1) durations of the fetch and the return leg."""
        from cellctl.planning.path import JointPath

        fetch = JointPath.from_waypoints(np.array([self.park_rad, *self.fetch_rad]), limits).duration_s
        back = JointPath.from_waypoints(np.array([self.fetch_rad[-1], *self.return_rad]), limits).duration_s
        return fetch, back


def demo_route(config: CellConfig, model: Any = None, area: str = DEMO_AREA,
               bins: tuple[str, ...] = DEMO_BINS) -> DemoRoute:  # fmt: skip
    """The demo's route from ``config.task`` (bins, areas, home pose) by the task layer's IK.

    Each waypoint's base angle is taken as the 2π-equivalent nearest the previous one, so the arm
    swings the short way: from the park pose behind the robot, past the bins, to the front of the
    table. Raises ``ConfigError`` naming what is missing or unreachable.
    """
    from cellctl.loop import model_from_config
    from cellctl.task.poses import compute_poses

    task = config.task
    missing = [f"task.bins.{b}" for b in bins if b not in task.bins]
    missing += [] if area in task.areas else [f"task.areas.{area}"]
    if missing:
        raise ConfigError(missing[0], f"the demo's route needs bins {', '.join(bins)} and area {area!r}")
    model = model if model is not None else model_from_config(config)
    poses = compute_poses(model, config)
    park = poses.home_rad
    stops = [(b, kind) for b in bins for kind in ("above", "at", "above")] + [(area, "above"), (area, "at")]
    fetch: list[np.ndarray] = []
    for name, kind in stops:
        q = poses.above(name) if kind == "above" else poses.at(name)
        fetch.append(_nearest_turn(q, fetch[-1] if fetch else park, model.limits))
    back = [_nearest_turn(poses.above(area), fetch[-1], model.limits), park]
    return DemoRoute(area, tuple(bins), _floats(park), tuple(map(_floats, fetch)), tuple(map(_floats, back)))


def _floats(q_rad: np.ndarray) -> tuple[float, ...]:
    return tuple(float(v) for v in q_rad)


def _nearest_turn(q_rad: np.ndarray, previous_rad: np.ndarray, limits: Any) -> np.ndarray:
    q = np.array(q_rad, dtype=float)
    options = [q[0] + k * 2.0 * math.pi for k in (-2, -1, 0, 1, 2)]
    options = [x for x in options if limits.q_min_rad[0] <= x <= limits.q_max_rad[0]]
    q[0] = min(options, key=lambda x: abs(x - previous_rad[0]))
    return q


# ---------------------------------------------------------------------------------- the director
@dataclass(frozen=True)
class DemoTiming:
    """The demo's pacing (seconds)."""

    reaction_s: float = 1.2  # the operator: from hearing a prompt to answering it (and moving)
    settle_s: float = 0.5  # the operator stands at the area this long before the robot sets off
    hold_s: float = 1.5  # pass 2: the operator walks away once the robot has been held this long
    walk_back_s: float = 0.4  # the operator walks back to the area this long after the robot has left it
    held_alpha: float = 0.1  # "held": moving, with α below this
    cue_timeout_s: float = 15.0  # an operator cue without an answer: go on anyway
    leg_timeout_s: float = 40.0  # a fetch without an end: the operator walks away anyway


@dataclass
class PassRecord:
    """What happened in one pass (times: loop clock for the robot, monotonic for the operator)."""

    number: int
    mood: str
    fetch_trajectory: int | None = None
    fetch_start_s: float | None = None
    fetch_end_s: float | None = None
    warning: dict[str, Any] | None = None
    heard_s: float | None = None
    answer: str | None = None
    answered_s: float | None = None
    answer_error: str = ""
    stepped_back: bool = False
    left_after_hold_s: float | None = None


class DemoDirector(Cycler):
    """Stage manager in the supervisor: sends the robot's legs and cues the operator's walks.

    Used like :class:`cellctl.run.Cycler` (``step(row)`` at the supervisor's rate with the newest
    telemetry row, ``on_event(event)`` for each loop event, ``enabled`` cleared when the run stops
    the robot). Per pass: cue the operator to the area (``("station", mood)``; the operator answers
    ``("eta", what, t_monotonic)``), wait until they have stood there ``settle_s``, send the fetch
    leg, then the return leg. When the robot has been held for ``hold_s`` during a fetch (the
    operator stayed), cue ``("leave",)``: the operator walks to the shelf and the robot resumes.
    ``actor`` (a ``multiprocessing`` connection to the operator process) None: no cues (a random
    or no operator); the robot fetches and returns in turn.
    """

    def __init__(self, loop: Any, route: DemoRoute, actor: Any = None, timing: DemoTiming | None = None,
                 say: Any = print, limits: Any = None, retry_s: float = 2.0, clock: Any = time.monotonic) -> None:
        super().__init__(loop, (route.park_rad,), retry_s=retry_s)
        self.route, self.actor, self.timing, self.say, self.clock = route, actor, timing or DemoTiming(), say, clock
        self.nominal_s = route.nominal_s(limits) if limits is not None else (math.nan, math.nan)
        self.passes: list[PassRecord] = []
        self.phase = "cue" if actor is not None else "fetch"
        self._ready_at: float | None = None
        self._cued_at = 0.0
        self._leg_kind: str | None = None  # the leg sent and not yet over
        self._leg_started = False
        self._leg_started_at: float | None = None
        self._leg_sent_at: float | None = None
        self._held_since: float | None = None
        self._next_cued = False  # the operator has been sent to the area for the next pass
        self._new_pass()

    # -- the supervisor's calls --------------------------------------------------------------
    def step(self, row: dict[str, Any] | None) -> None:
        self._read_actor()
        if not self.enabled or row is None:
            return
        now = self.clock()
        if self.phase == "cue":
            self._cue_station(self.current, now)
            self.phase = "walking"
        elif self.phase == "walking":
            if self._ready_at is not None and now >= self._ready_at + self.timing.settle_s:
                self.phase = "fetch"
            elif self._ready_at is None and now - self._cued_at > self.timing.cue_timeout_s:
                self.phase = "fetch"  # the operator never said when they would be there
        elif self.phase in ("fetch", "return"):
            self._run_leg(row, now)

    def _cue_station(self, record: PassRecord, now: float) -> None:
        """Send the operator to the area for ``record``'s pass (with that pass's mood)."""
        self._cue(("station", record.mood))
        self._ready_at, self._cued_at, self._next_cued = None, now, True
        where = "to" if record.number == 1 else "back to"
        self.say(f"DEMO pass {record.number}: the operator walks {where} the {self.route.area} area and works "
                 f"there, in the robot's way ({_MOOD_TEXT.get(record.mood, record.mood)})")  # fmt: skip

    def on_event(self, event: Any) -> None:
        kind, data = event.kind, event.data
        if kind == "warning":
            record = self._pass_of(data.get("trajectory_id"))
            if record is not None and record.warning is None:
                record.warning = {"stamp_s": event.stamp_s, "text": event.text, **data}
            return
        if kind != "state" or self._leg_kind is None:
            return
        previous = data.get("previous")
        if not self.enabled:
            return  # the run is stopping the robot: what follows is not the demo's
        if event.state == "moving" and previous == "idle" and not self._leg_started:
            self._leg_started = True
            self._leg_started_at = self.clock()
            if self._leg_kind == "fetch":
                self.current.fetch_trajectory = data.get("trajectory_id")
                self.current.fetch_start_s = event.stamp_s
                self.say(f"DEMO pass {self.current.number}: the robot sets off to fetch parts from "
                         f"{' and '.join(self.route.bins)} for the {self.route.area} area (trajectory "
                         f"{data.get('trajectory_id')}, {self.nominal_s[0]:.1f} s at full speed)")  # fmt: skip
        elif event.state == "idle" and previous == "moving" and self._leg_started:
            self._leg_over(event.stamp_s)  # "trajectory N done"
        elif event.state in ("idle", "stopping") and self._leg_started:
            self.enabled = False  # a stop from outside the demo (REST, voice, gesture): it stays stopped
            self.say(f"DEMO: the robot was stopped ({event.text}); the demo sends no more motions "
                     "(Ctrl-C ends it)")  # fmt: skip

    # -- legs ----------------------------------------------------------------------------------
    def _run_leg(self, row: dict[str, Any], now: float) -> None:
        if self._leg_kind is None:
            self._leg_kind, self._leg_started, self._leg_sent_at, self._held_since = self.phase, False, None, None
        if not self._leg_started:
            if row["state"] == "idle" and (self._leg_sent_at is None or now - self._leg_sent_at >= self.retry_s):
                waypoints = self.route.fetch_rad if self._leg_kind == "fetch" else self.route.return_rad
                self.loop.send(LoopCommand("path", now, source="demo", waypoints_rad=waypoints, detail=self._leg_kind))
                self._leg_sent_at = now
                self.legs_sent += 1
            return
        if self.actor is None:
            return
        if self._leg_kind == "fetch" and self.current.left_after_hold_s is None:
            self._watch_hold(row, now)
        elif self._leg_kind == "return" and not self._next_cued:
            if now - self._leg_started_at >= self.timing.walk_back_s:  # the robot is leaving the area
                self._cue_station(PassRecord(self.current.number + 1, _mood(self.current.number + 1)), now)

    def _watch_hold(self, row: dict[str, Any], now: float) -> None:
        """Pass 2: once the robot has been held for ``hold_s``, the operator finishes and walks away."""
        alpha = row.get("alpha")
        held = row["state"] == "moving" and alpha is not None and alpha < self.timing.held_alpha
        self._held_since = (self._held_since or now) if held else None
        overdue = self._leg_sent_at is not None and now - self._leg_sent_at > self.timing.leg_timeout_s
        if (self._held_since is not None and now - self._held_since >= self.timing.hold_s) or overdue:
            held_s = now - self._held_since if self._held_since is not None else 0.0
            self.current.left_after_hold_s = held_s
            self._cue(("leave",))
            self.say(f"DEMO pass {self.current.number}: the robot has waited {held_s:.1f} s at a safe distance; "
                     "the operator finishes and walks away to the shelf")  # fmt: skip

    def _leg_over(self, stamp_s: float) -> None:
        leg, self._leg_kind = self._leg_kind, None
        if leg == "fetch":
            self.current.fetch_end_s = stamp_s
            self.phase, self._next_cued = "return", False
            return
        self._new_pass()
        if self.actor is None:
            self.phase = "fetch"
        else:
            self.phase = "walking" if self._next_cued else "cue"

    # -- the operator ------------------------------------------------------------------------
    def _cue(self, message: tuple) -> None:
        if self.actor is None:
            return
        try:
            self.actor.send(message)
        except (OSError, ValueError) as exc:  # the operator process is gone: the supervisor reports it
            log.warning("demo: cannot cue the operator: %s", exc)

    def _read_actor(self) -> None:
        if self.actor is None:
            return
        try:
            while self.actor.poll():
                self._on_actor(self.actor.recv())
        except (OSError, EOFError, ValueError):
            self.actor = None  # the operator process ended; the supervisor sees it die

    def _on_actor(self, message: tuple) -> None:
        kind = message[0]
        if kind == "eta" and message[1] == "station":
            self._ready_at = float(message[2])
        elif kind == "heard":
            _, prompt_id, trajectory_id, t_s, text = message
            record = self._pass_of(trajectory_id) or self.current
            record.heard_s = t_s
            self.say(f"OPERATOR hears the robot's prompt {prompt_id} (GET /v1/events): \u00ab{text}\u00bb")
        elif kind == "answered":
            _, prompt_id, trajectory_id, answer, t_s, error = message
            record = self._pass_of(trajectory_id) or self.current
            record.answer, record.answered_s, record.answer_error = answer, t_s, error
            delay = f" {t_s - record.heard_s:.1f} s after hearing it" if record.heard_s is not None else ""
            what = ("and steps back from the table" if answer == "yes" else
                    "and stays where they are (busy at the area)")  # fmt: skip
            if error:
                self.say(f"OPERATOR could not answer {prompt_id} ({error}) {what}")
            else:
                self.say(f"OPERATOR answers {answer!r} (POST /v1/prompts/{prompt_id}/answer){delay} {what}")
        elif kind == "stepping_back":
            (self._pass_of(message[1]) or self.current).stepped_back = True

    # -- records -------------------------------------------------------------------------------
    @property
    def current(self) -> PassRecord:
        return self.passes[-1]

    def _new_pass(self) -> None:
        number = len(self.passes) + 1
        self.passes.append(PassRecord(number, _mood(number) if self.actor is not None else "-"))

    def _pass_of(self, trajectory_id: Any) -> PassRecord | None:
        for record in reversed(self.passes):
            if trajectory_id is not None and record.fetch_trajectory == trajectory_id:
                return record
        return None

    def summary_lines(self, stats: Any = None) -> list[str]:
        """One line per pass that set off: the warning, the operator's answer, what the robot did."""
        lines = []
        for record in self.passes:
            if record.fetch_trajectory is None:
                continue
            lines.append(f"  pass {record.number} (trajectory {record.fetch_trajectory}): " + "; ".join(
                self._pass_parts(record, stats)))  # fmt: skip
        return lines

    def _pass_parts(self, record: PassRecord, stats: Any) -> list[str]:
        parts = []
        w = record.warning
        if w is None:
            parts.append("no predictor warning")
        else:
            slow_in = w.get("slowdown_in_s")
            lost = w.get("seconds_lost")
            warned = f"warned {w['stamp_s'] - record.fetch_start_s:.2f} s after setting off" \
                if record.fetch_start_s is not None else "warned"  # fmt: skip
            if isinstance(slow_in, (int, float)):
                warned += f", slowdown predicted in {slow_in:.1f} s"
            if isinstance(lost, (int, float)):
                warned += f" (at least {lost:.1f} s lost)"
            parts.append(warned)
        if record.answer is not None:
            after = f" {record.answered_s - record.heard_s:.1f} s after hearing it" if record.heard_s else ""
            parts.append(f"operator answered {record.answer!r}{after}" + (", stepped back" if record.stepped_back
                                                                           else ""))  # fmt: skip
        elif record.mood != "-":
            parts.append("operator did not answer")
        slowed = stats.slowed_at_s.get(record.fetch_trajectory) if stats is not None else None
        warned_s = stats.warned_at_s.get(record.fetch_trajectory) if stats is not None else None
        if stats is None:
            pass
        elif slowed is None:
            parts.append(f"robot did not slow down for the operator (α ≥ {stats.slowed_alpha:g})")
        elif warned_s is None:
            parts.append("robot slowed down for the operator without a warning")
        elif warned_s <= slowed:
            parts.append(f"robot slowed down {slowed - warned_s:.2f} s after the warning (the lead)")
        else:
            parts.append(f"robot slowed down {warned_s - slowed:.2f} s before the warning came")
        if record.left_after_hold_s is not None:
            parts.append(f"held {record.left_after_hold_s:.1f} s, resumed when the operator walked away")
        if record.fetch_end_s is not None and record.fetch_start_s is not None:
            parts.append(f"fetch took {record.fetch_end_s - record.fetch_start_s:.1f} s "
                         f"(nominal {self.nominal_s[0]:.1f} s)")  # fmt: skip
        else:
            parts.append("fetch unfinished at the end of the run")
        return parts


# ---------------------------------------------------------------------------------- the operator process
class OperatorToolError(RuntimeError):
    """The web API did not answer as expected (status and detail in the message)."""


class OperatorTool:
    """What an operator's tool does with the REST API: poll the cell's events, answer a prompt."""

    def __init__(self, base_url: str, token: str, timeout_s: float = 5.0) -> None:
        self.base_url, self.timeout_s = base_url.rstrip("/"), timeout_s
        self._headers = {"Authorization": f"Bearer {token}", "Accept": "application/json"}

    def _request(self, method: str, path: str, body: dict | None = None, timeout_s: float | None = None) -> dict:
        data = json.dumps(body).encode() if body is not None else None
        headers = dict(self._headers, **({"Content-Type": "application/json"} if data is not None else {}))
        request = urllib.request.Request(self.base_url + path, data=data, headers=headers, method=method)
        try:
            with urllib.request.urlopen(request, timeout=timeout_s or self.timeout_s) as response:
                return json.loads(response.read() or b"{}")
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode(errors="replace")[:200]
            raise OperatorToolError(f"{method} {path}: HTTP {exc.code} {detail}") from None
        except (urllib.error.URLError, OSError, ValueError) as exc:
            raise OperatorToolError(f"{method} {path}: {exc}") from None

    def events(self, after: int, wait_s: float = 1.0) -> tuple[list[dict], int]:
        """Events after the cursor (a long poll of up to ``wait_s``) and the new cursor."""
        body = self._request("GET", f"/v1/events?after={int(after)}&wait_s={wait_s:g}", timeout_s=wait_s + 5.0)
        return list(body.get("events", [])), int(body.get("cursor", after))

    def answer(self, prompt_id: str, answer: str, utterance: str = "") -> dict:
        return self._request("POST", f"/v1/prompts/{prompt_id}/answer",
                             {"answer": answer, "source": "ui", "utterance": utterance})  # fmt: skip


class DemoActor:
    """The demo's operator: walks where the director cues, hears the robot's prompts, answers them.

    ``cue(message, now)`` from the director: ``("station", mood)`` — walk to the area and work
    there (``mood`` "comply" or "stay": what to answer when asked to move); ``("leave",)`` — walk
    to the shelf. :meth:`listen` (a thread) long-polls the cell's events; for each new predictor
    prompt the operator waits ``reaction_s``, answers "yes" and steps back (comply) or answers
    "no" and stays. Messages for the director collect in ``outbox``.
    """

    def __init__(self, stage: Any, tool: OperatorTool | None, reaction_s: float = 1.2, clock: Any = time.monotonic):
        from sim_backend.operator import LiveOperator

        self.stage, self.tool, self.reaction_s, self.clock = stage, tool, reaction_s, clock
        self.operator = LiveOperator(stage.at_shelf())
        self.t0_s = clock()
        self.mood = MOODS[0]
        self.lock = threading.Lock()
        self.outbox: queue.Queue = queue.Queue()
        self._heard: set[str] = set()

    def scene_s(self, now_s: float) -> float:
        return now_s - self.t0_s

    def cue(self, message: tuple, now_s: float) -> None:
        stage = self.stage
        if message[0] == "station":
            self.mood = str(message[1])
            with self.lock:
                end = self.operator.walk(self.scene_s(now_s), stage.working(self.operator.body), stage.walk_speed_m_s)
            self.outbox.put(("eta", "station", self.t0_s + end))
        elif message[0] == "leave":
            with self.lock:
                end = self.operator.walk(self.scene_s(now_s), stage.leaving(), stage.walk_speed_m_s)
            self.outbox.put(("eta", "leave", self.t0_s + end))
        else:
            log.warning("demo operator: unknown cue %r", message)

    def listen(self, stop: threading.Event) -> None:
        """Long-poll the cell's events until ``stop``; react to each new predictor prompt."""
        cursor = 0
        while not stop.is_set():
            try:
                events, cursor = self.tool.events(cursor, wait_s=1.0)
            except OperatorToolError as exc:
                log.debug("demo operator: %s", exc)
                stop.wait(0.5)
                continue
            for event in events:
                prompt = event.get("data", {}).get("prompt") or {}
                if event.get("type") == "prompt.created" and prompt.get("source") == "predictor":
                    self.hear(prompt, stop)

    def hear(self, prompt: dict, stop: threading.Event) -> None:
        prompt_id = str(prompt.get("id"))
        if prompt_id in self._heard:
            return
        self._heard.add(prompt_id)
        trajectory_id = prompt.get("trajectory_id")
        self.outbox.put(("heard", prompt_id, trajectory_id, self.clock(), str(prompt.get("text", ""))))
        if stop.wait(self.reaction_s):
            return
        comply = self.mood == "comply"
        answer = "yes" if comply else "no"
        utterance = "Yes, I'm stepping back." if comply else "No, I can't move right now."
        error = ""
        try:
            self.tool.answer(prompt_id, answer, utterance)
        except OperatorToolError as exc:
            error = str(exc)
        self.outbox.put(("answered", prompt_id, trajectory_id, answer, self.clock(), error))
        if comply:
            with self.lock:
                self.operator.go(self.scene_s(self.clock()), self.stage.stepped_back(), self.stage.step_back_s)
            self.outbox.put(("stepping_back", trajectory_id))


def _actor_main(address: tuple[str, int], stage: Any, web_url: str, token: str, reaction_s: float, conn: Any,
                rate_hz: float = 50.0, *, ready: Any, stop: threading.Event) -> None:  # fmt: skip
    """The operator process: publish the body over UDP, follow cues, answer prompts (a thread)."""
    from sim_backend.operator import OperatorPublisher

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s operator[%(process)d] %(levelname)s %(message)s")
    actor = DemoActor(stage, OperatorTool(web_url, token), reaction_s)
    publisher = OperatorPublisher(actor.operator, address, rate_hz)
    threading.Thread(target=actor.listen, args=(stop,), name="operator-ears", daemon=True).start()
    ready.send(("ready", address))
    period = 1.0 / rate_hz
    next_s = time.monotonic()
    try:
        while not stop.is_set():
            now = time.monotonic()
            while conn.poll():
                actor.cue(conn.recv(), now)
            while not actor.outbox.empty():
                conn.send(actor.outbox.get_nowait())
            with actor.lock:
                publisher.send(actor.scene_s(now))
            next_s += period
            stop.wait(max(0.0, next_s - time.monotonic()))
            if next_s < time.monotonic() - 1.0:
                next_s = time.monotonic()  # fell behind (a stalled machine): no burst to catch up
    except (EOFError, OSError):
        pass  # the director's end of the pipe closed: the run is ending
    finally:
        publisher.close()


# ---------------------------------------------------------------------------------- the run
def run_demo(
    config: CellConfig,
    duration_s: float | None = 60.0,
    trace_path: str | None = None,
    web_host: str | None = None,
    web_port: int | None = None,
    scene: str = "demo",
    seed: int = 0,
    status_interval_s: float = 1.0,
    out: Any = None,
    predictor: bool = True,
    fusion: bool = True,
    gesture_source: str | None = None,
    timing: DemoTiming | None = None,
) -> int:
    """Simulator + ``cellctl run`` over RTDE + the operator over UDP; returns the exit status."""
    from cellctl.loop import model_from_config
    from sim_backend.operator import DemoStage

    timing = timing or DemoTiming()
    options = RunOptions(
        config=config,
        backend="ur",
        human_source="udp",
        human_options={"port": 0, "bind_host": "127.0.0.1"},
        web_host=web_host,
        web_port=web_port,
        trace_path=trace_path,
        duration_s=duration_s,
        cycle_rad=None,  # the director below sends the legs
        status_interval_s=status_interval_s,
        program="cellctl demo",
        predictor=predictor,
        fusion=fusion,
        gesture_source=gesture_source,
    )
    if out is not None:
        options.out = out

    def say(text: str) -> None:
        options.out.write(text + "\n")
        options.out.flush()

    try:
        model = model_from_config(config)
        route = demo_route(config, model)
        tokens, user_token = _demo_tokens(config)
    except (ConfigError, ValueError) as exc:
        say(f"cellctl demo: {exc}")
        return EXIT_START_FAILED
    actor_token = secrets.token_urlsafe(24)  # the simulated operator's tool; this run only, never printed
    options.web_tokens = {**tokens, actor_token: {"operator"}}
    stage = DemoStage.for_area(config.task.areas[route.area])
    nominal = route.nominal_s(model.limits)
    for line in _narrative(route, nominal, scene, timing, predictor and config.predictor.enabled, duration_s):
        say(line)
    sim = ChildProcess("simulator", _simulator_main, (config, route.park_rad))
    held: dict[str, Any] = {}

    def before_start(cell: Cell) -> None:
        held["cell"] = cell
        ports = sim.start()
        cell.add_part(sim)
        robot = dataclasses.replace(
            config.robot, host=ports["host"], rtde_port=ports["rtde"], dashboard_port=ports["dashboard"],
            script_port=ports["secondary"],
        )  # fmt: skip
        options.config = dataclasses.replace(config, robot=robot)
        options.backend_options["host"] = ports["host"]
        options.robot_label = f"simulated UR10e, RTDE {ports['host']}:{ports['rtde']}"
        cell.say(f"cellctl demo: simulated UR10e (pid {sim.pid}) on {ports['describe']}")
        if predictor and config.predictor.enabled:
            p = config.predictor
            cell.say(f"predictor: {p.human_model.replace('_', '-')} person model, re-checked at "
                     f"{p.recheck_rate_hz:g} Hz, warns when the loss exceeds max({p.relative_threshold:g} × the "
                     f"remaining time, {p.min_loss_s:g} s)")  # fmt: skip

    def after_start(cell: Cell) -> None:
        address = cell.relay.feed.address
        conn = None
        if scene == "demo":
            conn, child_conn = multiprocessing.get_context("spawn").Pipe(duplex=True)
            operator = ChildProcess("simulated operator", _actor_main,
                                    (address, stage, cell.web.url, actor_token, timing.reaction_s, child_conn))
            operator.start()
            child_conn.close()
        else:
            operator = ChildProcess("operator publisher", _publisher_main, (address, scene, seed, 50.0))
            operator.start()
        cell.add_part(operator)
        cell.say(f"simulated operator (scene {scene!r}, pid {operator.pid}) publishing to udp://{address[0]}:"
                 f"{address[1]}" + (", answering prompts through the REST API" if conn is not None else ""))
        director = DemoDirector(cell.loop, route, conn, timing, say=cell.say, limits=model.limits)
        cell._cycler = director  # the supervisor steps it (like --cycle's cycler) and disables it on stop
        held["director"] = director
        if user_token is not None:
            cell.say(f"web API token for this demo (viewer, operator): {user_token}")
            cell.say(f"  curl -H 'Authorization: Bearer {user_token}' {cell.web.url}/v1/status")
        else:
            cell.say(f"web API: {cell.web.url}/v1/status with a token from ${config.voice.token_env}")

    code = run_cell(options, before_start, after_start)
    director, cell = held.get("director"), held.get("cell")
    if director is not None:
        lines = director.summary_lines(cell.stats if cell is not None else None)
        if lines:
            say("demo summary:")
            for line in lines:
                say(line)
    return code


def _narrative(route: DemoRoute, nominal_s: tuple[float, float], scene: str, timing: DemoTiming,
               predictor: bool, duration_s: float | None) -> list[str]:  # fmt: skip
    bins = " and ".join(route.bins)
    lines = [
        "cellctl demo: a simulated UR10e cell with one operator, all on this machine "
        f"({'until Ctrl-C' if duration_s is None else f'{duration_s:g} s'}).",
        f"  The robot fetches parts from {bins} and brings them to the {route.area} hand-over area "
        f"({nominal_s[0]:.1f} s at full speed), then returns ({nominal_s[1]:.1f} s).",
    ]
    if scene != "demo":
        return lines + [f"  The operator walks about at random ({scene!r} scene); SSM slows the robot near them."]
    warn = ("the predictor foresees, seconds ahead, that the robot will have to slow down where the operator "
            "stands, and asks them to step back (PREDICTOR WARNING; a prompt in /v1/prompts)") if predictor \
        else "(no predictor: nobody is warned)"  # fmt: skip
    return lines + [
        f"  Pass 1: the operator works at the {route.area} area as the robot sets off; {warn}.",
        f"          The operator answers 'yes' over the REST API after {timing.reaction_s:g} s and steps back; the "
        "robot checks the distance again and passes at full speed.",
        "  Pass 2: the same warning, but the operator is busy and answers 'no': the robot slows down, stops at a "
        "safe distance (ISO/TS 15066 SSM) and resumes by itself once they walk away.",
        "  Then it starts over. At the end: the warnings against the real slowdowns, and each pass.",
    ]


def _demo_tokens(config: CellConfig) -> tuple[dict[str, set[str]], str | None]:
    """The web API's tokens: those of the environment, or else one printed for this run (viewer, operator)."""
    from cellctl.voice_api.security import TokenError, TokenStore, parse_token_file, parse_token_spec

    voice = config.voice
    tokens: dict[str, set[str]] = {}
    try:
        spec = os.environ.get(voice.token_env, "").strip()
        if spec:
            tokens.update(parse_token_spec(spec, source=f"${voice.token_env}"))
        path = os.environ.get(voice.token_file_env, "").strip()
        if path:
            try:
                text = open(path, encoding="utf-8").read()  # noqa: SIM115
            except OSError as exc:
                raise TokenError(f"${voice.token_file_env}: cannot read token file {path}: {exc.strerror}") from None
            tokens.update(parse_token_file(text, source=path))
        TokenStore(tokens)  # what the web API will check: length, characters, scopes
    except TokenError as exc:
        raise ConfigError("voice.tokens", str(exc)) from None
    if tokens:
        return tokens, None
    user_token = secrets.token_urlsafe(24)  # this run only; printed, never stored
    return {user_token: {"viewer", "operator"}}, user_token


# ---------------------------------------------------------------------------------- child processes
class ChildProcess(ChildHandle):
    """A helper process (spawned) that reports one ready message, then runs until stopped.

    The child ignores SIGINT (the supervisor stops the robot first), ends on SIGTERM, and ends
    by itself when its parent dies.
    """

    def __init__(self, name: str, target: Any, args: tuple) -> None:
        self.name = name
        self._target, self._args = target, args
        self._process: Any = None

    def start(self, timeout_s: float = 30.0) -> Any:
        ctx = multiprocessing.get_context("spawn")
        receiver, sender = ctx.Pipe(duplex=False)
        self._process = ctx.Process(target=_child_main, args=(self._target, self._args, sender, os.getpid()),
                                    name=f"cellctl-{self.name.replace(' ', '-')}", daemon=True)  # fmt: skip
        self._process.start()
        sender.close()
        if not receiver.poll(timeout_s):
            self.stop()
            raise RuntimeError(f"the {self.name} did not start within {timeout_s:.0f} s")
        try:
            kind, value = receiver.recv()
        except EOFError:
            self._process.join(5.0)
            raise RuntimeError(f"the {self.name} exited with code {self._process.exitcode} while starting") from None
        if kind == "error":
            self.stop()
            raise RuntimeError(f"the {self.name} failed to start: {value}")
        return value



def _child_main(target: Any, args: tuple, ready: Any, parent_pid: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def watch_parent() -> None:
        while not stop.wait(0.5):
            if os.getppid() != parent_pid:
                stop.set()

    threading.Thread(target=watch_parent, daemon=True).start()
    try:
        target(*args, ready=ready, stop=stop)
    except Exception as exc:
        try:
            ready.send(("error", f"{type(exc).__name__}: {exc}"))
        except (OSError, ValueError):
            pass
        raise


def _simulator_main(config: CellConfig, q0_rad: tuple[float, ...], *, ready: Any, stop: threading.Event) -> None:
    from sim_backend.server import SimServer

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s sim[%(process)d] %(levelname)s %(message)s")
    server = SimServer.from_config(config, rtde_port=0, dashboard_port=0, script_ports=(0, 0, 0),
                                   q0_rad=np.array(q0_rad))  # fmt: skip
    ports = server.start()
    try:
        ready.send(("ready", {**dataclasses.asdict(ports), "describe": ports.describe()}))
        stop.wait()
    finally:
        server.stop()


def _publisher_main(
    address: tuple[str, int], scene: str, seed: int, rate_hz: float, *, ready: Any, stop: threading.Event
) -> None:
    """A time-based scene (``sim_backend.operator.make_scene``) over UDP (also used by ``benchmarks/loop.py``)."""
    from sim_backend.operator import OperatorPublisher, make_scene

    publisher = OperatorPublisher(make_scene(scene, seed), address, rate_hz)
    ready.send(("ready", address))
    try:
        publisher.run(should_stop=stop.is_set)
    finally:
        publisher.close()


__all__ = ["DemoActor", "DemoDirector", "DemoRoute", "DemoTiming", "OperatorTool", "demo_route", "run_demo"]
