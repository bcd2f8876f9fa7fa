"""A simulated participant of the assembly experiment: a behaviour model on the simulated operator.

The person works at the table across from the robot, takes each part the robot puts down in a
hand-over area, assembles it, sometimes walks to a shelf, sometimes reaches into the robot's path,
and talks to the cell through the entry points a real operator uses:

- **voice** through the Alexa webhook of the voice API (``POST /alexa`` IntentRequests in local
  mode, the same code path as a real Echo), and it *hears* the robot's prompts by polling the
  API's event feed (``GET /v1/events``), as a REST client or the notifier would deliver them;
- **gestures** as synthetic landmark sequences (:mod:`cellctl.gestures.synthetic`) fed frame by
  frame through the LSTM gesture recogniser, whose events go to fusion like a camera's.

Its body is the simulated operator of :mod:`sim_backend.operator` (six capsules driven by
keyframes); the behaviour model adds keyframes as it decides, and truncates its plan when it
reacts (the body then starts from where it is). Time is virtual: everything happens in
:meth:`Participant.step` at the times the experiment passes in.

Per-person parameters are drawn once from :class:`Distributions` (fixed before any result was
looked at; docs/experiment.md gives the reasons), per-part choices from :func:`plan_steps` with
random streams that do not depend on the mode, so a participant meets the same parts, areas,
habits and missing parts in both modes. Reactions (delays, compliance) are drawn as they occur.

Behaviour, in both modes:

- *Glances*: while busy the person looks at the robot at exponential intervals (mean
  ``glance_interval_s``) and when an activity ends. Seeing the robot held or crawling near them
  for ≥ 0.5 s, they make room (step back until the robot has passed); seeing it wait for a
  target area, a refill or a "go", they give it. Reaction delay before acting.
- *Prompts* (only the proposed mode's robot asks): heard through the voice API; after the gist
  (the first ten words at 2.5 words/s, or the whole prompt) and the reaction delay the person
  answers. "Can you move?": complies with ``comply_probability`` ("yes" and makes room), else
  says "I can't move". "Where shall I put it?": names the area. A missing part: "yes" and
  refills now if complying, else "no" (and refills when they next notice). Fusion's "Did you
  mean ...?": "yes".
- *Habits* (drawn per part): forgetting to say where the next part goes; pointing ("put it
  there" + point-at) instead of naming the area; a STOP gesture when the robot comes close
  (then "you can go" after 1.5-3 s); reaching into the shared space or walking to a bin while
  the robot works; shelf trips after a part.
"""

from __future__ import annotations

import collections
import datetime
import math
import uuid
from collections.abc import Callable, Generator
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from sim_backend.operator import (
    REST_HAND,
    SHELF_A,
    SHELF_B,
    TABLE_FRONT_X_M,
    Body,
    Keyframe,
    OperatorSource,
    Pose,
    ScriptedOperator,
    reach,
)

WORDS_PER_S = 2.5  # text-to-speech rate (≈150 words per minute)
GIST_WORDS = 10  # a request is understood after this many words
STUCK_ALPHA = 0.1  # "the robot is held" as a person sees it: barely moving
STUCK_FOR_S = 0.5
NEAR_M = 1.0  # the robot is "near me" when the safety layer's separation is below this
MAKE_ROOM_MAX_S = 15.0
TURN_GAP_S = 2.4  # one command at a time: the next one after the fusion window (2 s) and the robot's reply
ACTIVE_PHASES = ("to_bin", "carry", "retreat", "home")
MODE_STREAMS = {"baseline": 1, "proposed": 2}  # separate reaction streams per mode (plans are shared)


# ---------------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class Distributions:
    """Where the per-person parameters come from (uniform ranges unless named otherwise)."""

    walk_speed_m_s: tuple[float, float] = (0.8, 1.4)
    reaction_median_s: tuple[float, float] = (0.6, 1.2)  # per person; each reaction lognormal, σ = 0.35
    glance_interval_s: tuple[float, float] = (3.0, 10.0)  # mean of the exponential gaps between glances
    comply_beta: tuple[float, float] = (8.0, 2.0)  # Beta(a, b): mean 0.8
    step_back_m: tuple[float, float] = (0.45, 0.7)
    work_y_m: tuple[float, float] = (-0.2, 0.2)
    work_lean_m: tuple[float, float] = (0.05, 0.2)
    assembly_median_s: tuple[float, float] = (5.0, 10.0)  # per person; each part lognormal, σ = 0.3
    pick_s: tuple[float, float] = (0.8, 1.5)
    forget_probability: tuple[float, float] = (0.0, 0.3)
    point_probability: tuple[float, float] = (0.2, 0.8)
    area_dirichlet: float = 2.0
    shelf_probability: tuple[float, float] = (0.1, 0.35)
    intrude_probability: tuple[float, float] = (0.1, 0.5)
    stop_gesture_probability: tuple[float, float] = (0.0, 0.15)
    status_question_probability: float = 0.1


@dataclass(frozen=True)
class ParticipantParams:
    participant: int
    walk_speed_m_s: float
    reaction_median_s: float
    glance_interval_s: float
    comply_probability: float
    step_back_m: float
    work_y_m: float
    work_lean_m: float
    assembly_median_s: float
    pick_s: float
    forget_probability: float
    point_probability: float
    area_weights: tuple[float, ...]
    shelf_probability: float
    intrude_probability: float
    stop_gesture_probability: float
    status_question_probability: float

    @classmethod
    def draw(cls, participant: int, seed: int, n_areas: int, dist: Distributions | None = None) -> ParticipantParams:
        d = dist or Distributions()
        rng = np.random.default_rng([int(seed), 11, int(participant)])

        def u(rng_range: tuple[float, float]) -> float:
            return float(rng.uniform(*rng_range))

        return cls(
            participant=int(participant),
            walk_speed_m_s=u(d.walk_speed_m_s),
            reaction_median_s=u(d.reaction_median_s),
            glance_interval_s=u(d.glance_interval_s),
            comply_probability=float(rng.beta(*d.comply_beta)),
            step_back_m=u(d.step_back_m),
            work_y_m=u(d.work_y_m),
            work_lean_m=u(d.work_lean_m),
            assembly_median_s=u(d.assembly_median_s),
            pick_s=u(d.pick_s),
            forget_probability=u(d.forget_probability),
            point_probability=u(d.point_probability),
            area_weights=tuple(float(w) for w in rng.dirichlet([d.area_dirichlet] * n_areas)),
            shelf_probability=u(d.shelf_probability),
            intrude_probability=u(d.intrude_probability),
            stop_gesture_probability=u(d.stop_gesture_probability),
            status_question_probability=d.status_question_probability,
        )

    def as_row(self) -> dict[str, Any]:
        row = asdict(self)
        row["area_weights"] = " ".join(f"{w:.3f}" for w in self.area_weights)
        return row


@dataclass(frozen=True)
class StepPlan:
    """What the person will do around part ``index`` (the same in both modes)."""

    index: int
    area: str
    forget: bool
    point: bool
    assembly_s: float
    shelf: bool
    shelf_dwell_s: float
    shelf_side: int  # 0: shelf A, 1: shelf B
    intrude: bool
    intrude_kind: str  # "reach" (into the shared space) | "bin" (walks to a robot bin)
    intrude_at: float  # fraction of the assembly time at which it starts
    intrude_s: float
    intrude_target_m: tuple[float, float, float]
    stop_gesture: bool
    missing: bool  # the world: the part is not in its bin when the robot first looks


def plan_steps(params: ParticipantParams, steps: int, areas: tuple[str, ...], bins: dict[str, tuple[float, ...]],
               seed: int, missing_probability: float) -> tuple[StepPlan, ...]:  # fmt: skip
    """Per-part choices, from a random stream per (seed, participant, part) only."""
    plans = []
    side_bins = [b for b, xyz in bins.items() if abs(xyz[1]) > 0.3] or list(bins)
    for i in range(steps):
        rng = np.random.default_rng([int(seed), 13, params.participant, i])
        area = areas[int(rng.choice(len(areas), p=np.asarray(params.area_weights)))]
        kind = "reach" if rng.random() < 0.6 else "bin"
        if kind == "reach":
            target = (float(rng.uniform(0.5, 0.7)), params.work_y_m + float(rng.uniform(-0.35, 0.35)), 0.08)
        else:
            xyz = bins[side_bins[int(rng.integers(len(side_bins)))]]
            target = (float(xyz[0]), float(xyz[1]), float(xyz[2]) + 0.08)
        plans.append(StepPlan(
            index=i, area=area,
            forget=bool(rng.random() < params.forget_probability),
            point=bool(rng.random() < params.point_probability),
            assembly_s=float(params.assembly_median_s * math.exp(0.3 * rng.normal())),
            shelf=bool(rng.random() < params.shelf_probability),
            shelf_dwell_s=float(rng.uniform(2.0, 4.0)),
            shelf_side=int(rng.integers(2)),
            intrude=bool(rng.random() < params.intrude_probability),
            intrude_kind=kind,
            intrude_at=float(rng.uniform(0.1, 0.7)),
            intrude_s=float(rng.uniform(1.5, 4.0)),
            intrude_target_m=target,
            stop_gesture=bool(rng.random() < params.stop_gesture_probability),
            missing=bool(rng.random() < missing_probability),
        ))  # fmt: skip
    return tuple(plans)


# ---------------------------------------------------------------------------------- what is seen
@dataclass(frozen=True)
class CellView:
    """What the person can see and know at an instant (the robot, the table, their own plan)."""

    now_s: float
    task: dict[str, Any]  # TaskLayer.status(): phase, step, area, hold, waiting_for, trajectory_id
    loop_state: str
    alpha: float
    min_separation_m: float
    tcp_m: np.ndarray | None
    on_table: dict[str, list[str]]  # area -> parts lying there


# ---------------------------------------------------------------------------------- channels
class AlexaChannel:
    """The participant's Echo: intents to ``POST /alexa`` (local mode, bearer token), prompts from ``/v1/events``."""

    def __init__(self, client: Any, token: str, clock: Callable[[], float], *, manager: Any = None,
                 session: str | None = None, skill_id: str = "amzn1.ask.skill.cellctl-experiment") -> None:  # fmt: skip
        self.client = client
        self.headers = {"Authorization": f"Bearer {token}"}
        self.clock = clock  # Unix seconds (virtual), for the request timestamps
        self.manager = manager  # the dialogue manager, only to skip empty polls (its last_seq)
        self.session = session or f"amzn1.echo-api.session.{uuid.uuid4()}"
        self.skill_id = skill_id
        self.cursor = 0
        self.new_session = True
        self.sent: list[tuple[float, str, dict[str, str], str]] = []  # (t, intent, slots, speech)
        self.errors = 0

    def say(self, intent: str, slots: dict[str, str] | None = None) -> str:
        """One utterance as an IntentRequest; returns the robot's spoken reply."""
        slot_objs = {k: {"name": k, "value": v, "confirmationStatus": "NONE"} for k, v in (slots or {}).items()}
        stamp = datetime.datetime.fromtimestamp(self.clock(), tz=datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        user = {"userId": "amzn1.ask.account.participant"}
        app = {"applicationId": self.skill_id}
        body = {
            "version": "1.0",
            "session": {"new": self.new_session, "sessionId": self.session, "application": app, "attributes": {},
                        "user": user},
            "context": {"System": {"application": app, "user": user, "device": {"deviceId": "amzn1.ask.device.sim"}}},
            "request": {"type": "IntentRequest", "requestId": f"amzn1.echo-api.request.{uuid.uuid4()}",
                        "timestamp": stamp, "locale": "en-US", "dialogState": "COMPLETED",
                        "intent": {"name": intent, "confirmationStatus": "NONE", "slots": slot_objs}},
        }  # fmt: skip
        self.new_session = False
        response = self.client.post("/alexa", json=body, headers=self.headers)
        speech = ""
        if response.status_code == 200:
            out = response.json().get("response", {}).get("outputSpeech") or {}
            speech = out.get("text") or out.get("ssml") or ""
        else:
            self.errors += 1
        self.sent.append((self.clock(), intent, dict(slots or {}), speech))
        return speech

    def heard(self) -> list[dict[str, Any]]:
        """New prompt events (created / cancelled / expired / answered) since the last call."""
        if self.manager is not None and self.manager.last_seq == self.cursor:
            return []
        response = self.client.get("/v1/events", params={"after": self.cursor, "limit": 1000}, headers=self.headers)
        if response.status_code != 200:
            self.errors += 1
            return []
        events = response.json().get("events", [])
        out = []
        for event in events:
            self.cursor = max(self.cursor, int(event.get("seq", self.cursor)))
            if str(event.get("type", "")).startswith("prompt."):
                out.append(event)
        return out


class GestureChannel:
    """Synthetic landmark clips played through the gesture recogniser in virtual time."""

    def __init__(self, recognizer: Any, scene: Any, on_event: Callable[[Any], None], seed: int) -> None:
        from cellctl.gestures.synthetic import Augment

        self.recognizer = recognizer
        self.scene = scene
        self.on_event = on_event
        self.augment = Augment()
        self.seed = int(seed)
        self._frames: collections.deque = collections.deque()
        self._count = 0
        self.events: list[Any] = []
        self.performed: list[tuple[float, str, str | None]] = []

    def perform(self, gesture: Any, t0_s: float, operator_xy: tuple[float, float], area: str | None = None):
        """Start a clip at ``t0_s``; returns (hold start, hold end) in the same time base."""
        from cellctl.gestures.synthetic import Scene, make_clip

        self._count += 1
        rng = np.random.default_rng([self.seed, 17, self._count])
        scene = Scene(self.scene.geometry, self.scene.areas, self.scene.table_z_m, operator_xy,
                      self.scene.operator_yaw_rad, self.scene.table_height_m)
        clip = make_clip(gesture, rng, scene, self.augment, area=area, t0_s=t0_s, end_in_hold=False)
        stamps = clip.sequence.stamps_s
        held = np.flatnonzero(clip.labels == int(gesture))
        hold = (float(stamps[held[0]]), float(stamps[held[-1]])) if held.size else (t0_s + 1.0, t0_s + 2.0)
        self.recognizer.reset()
        self._frames.extend(clip.sequence)
        self.performed.append((t0_s, getattr(gesture, "name", str(gesture)), area))
        return hold

    @property
    def busy(self) -> bool:
        return bool(self._frames)

    def step(self, now_s: float) -> None:
        while self._frames and self._frames[0].stamp_s <= now_s:
            event = self.recognizer.push(self._frames.popleft())
            if event is not None:
                self.events.append(event)
                self.on_event(event)


# ---------------------------------------------------------------------------------- the person
@dataclass
class _Wait:
    """What the running activity waits for: an amount of *work* time, or a condition."""

    work_s: float = 0.0
    until: Callable[[CellView], bool] | None = None
    timeout_s: float = math.inf


Activity = Generator[_Wait, None, None]


@dataclass
class _Reaction:
    due_s: float
    kind: str  # make_room | answer | destination | refill | go | status
    data: dict = field(default_factory=dict)
    key: str = ""


class Participant:
    """The behaviour model; call :meth:`step` with a :class:`CellView` at every experiment step."""

    def __init__(
        self,
        params: ParticipantParams,
        plans: tuple[StepPlan, ...],
        *,
        t0_s: float,
        areas: dict[str, tuple[float, float, float]],
        bins: dict[str, tuple[float, float, float]],
        parts: list[str],
        part_bins: list[str],
        inventory: Any,
        voice: AlexaChannel,
        gestures: GestureChannel | None = None,
        rate_hz: float = 50.0,
        seed: int = 0,
        mode: str = "",
    ) -> None:
        self.params = params
        self.plans = plans
        self.areas = {k: np.asarray(v, dtype=float) for k, v in areas.items()}
        self.bins = {k: np.asarray(v, dtype=float) for k, v in bins.items()}
        self.parts = parts  # the assembly sequence: part names, and the bin of each
        self.part_bins = part_bins
        self.inventory = inventory
        self.voice = voice
        self.gestures = gestures
        self.t0_s = float(t0_s)
        self.rng = np.random.default_rng([int(seed), 19, params.participant, MODE_STREAMS.get(mode, 0)])
        self.body = Body()
        self.station = Pose(TABLE_FRONT_X_M, params.work_y_m, yaw_rad=math.pi)
        start = Pose(*SHELF_A).facing(self.station.x_m, self.station.y_m)
        self.script = ScriptedOperator([Keyframe(0.0, start)], self.body)
        self.source = OperatorSource(self.script, rate_hz=rate_hz)
        self.source.poll(self.t0_s)  # the scene's clock starts now
        self.log: list[tuple[float, str, str]] = []
        self.finished_s: float | None = None
        self.said_destination: set[int] = set()
        self.counters: collections.Counter[str] = collections.Counter()
        self._main: Activity = self._work()
        self._main_wait: _Wait | None = None
        self._main_pose: Pose = self.station
        self._reaction: Activity | None = None
        self._reaction_wait: _Wait | None = None
        self._queue: list[_Reaction] = []
        self._open_prompts: dict[str, dict] = {}
        self._now = self.t0_s
        self._last_step = self.t0_s
        self._next_glance = self.t0_s + self._glance_gap()
        self._stuck_since: float | None = None
        self._stop_gestured: set[Any] = set()
        self._abort_intrusion = False
        self._current_part = 0
        self._view: CellView | None = None
        self._running_key = ""
        self._refilled: set[int] = set()
        self._last_say_s = -math.inf
        self._last_command: tuple[str, dict] | None = None
        self._intruding = False

    # ------------------------------------------------------------------ time and body
    def _t(self, now_s: float) -> float:
        return now_s - self.t0_s

    def _pose_now(self) -> Pose:
        return self.script.pose_at(self._t(self._now))

    def _go(self, pose: Pose, duration_s: float) -> float:
        """Move the body from where it is now to ``pose`` in ``duration_s``; drops the rest of the old plan."""
        t = self._t(self._now)
        current = self.script.pose_at(t)
        frames = [k for k in self.script.keyframes if k.t_s < t]
        frames.append(Keyframe(t, current))
        frames.append(Keyframe(t + max(duration_s, 0.05), pose))
        self.script.keyframes = frames
        return max(duration_s, 0.05)

    def _walk_s(self, pose: Pose) -> float:
        here = self._pose_now()
        distance = math.hypot(pose.x_m - here.x_m, pose.y_m - here.y_m)
        if distance < 0.05:
            return 0.6  # a posture change (lean, reach) only
        return 0.4 + 1.875 * distance / self.params.walk_speed_m_s  # the min-jerk blend peaks at 1.875× the mean

    def _working(self) -> Pose:
        p = replace(self.station, lean_m=self.params.work_lean_m)
        y = self.station.y_m
        p = reach(p, "left", (0.98, y + 0.15, 0.06), self.body)
        return reach(p, "right", (0.98, y - 0.15, 0.06), self.body)

    def _stepped_back(self) -> Pose:
        return Pose(self.station.x_m + self.params.step_back_m, self.station.y_m, yaw_rad=math.pi)

    def _reaction_s(self) -> float:
        return float(np.clip(self.params.reaction_median_s * math.exp(0.35 * self.rng.normal()), 0.3, 3.0))

    def _glance_gap(self) -> float:
        return float(self.rng.exponential(self.params.glance_interval_s))

    def note(self, kind: str, text: str) -> None:
        self.log.append((self._now, kind, text))
        self.counters[kind] += 1

    # ------------------------------------------------------------------ the step
    def step(self, view: CellView) -> None:
        self._now = view.now_s
        self._view = view
        dt = view.now_s - self._last_step
        self._last_step = view.now_s
        if self.gestures is not None:
            self.gestures.step(view.now_s)
        self._listen(view)
        self._watch(view)
        if self._reaction is None:
            due = [r for r in self._queue if r.due_s <= view.now_s]
            if due:
                first = min(due, key=lambda r: r.due_s)
                self._queue.remove(first)
                self._running_key = first.key or first.kind
                self._reaction = self._react(first)
                self._reaction_wait = None
        if self._reaction is not None:
            self._reaction_wait = self._advance(self._reaction, self._reaction_wait, view, dt)
            if self._reaction_wait is None:
                self._reaction, self._running_key = None, ""
                self._restore_main_pose()
            return
        if self._main is not None:
            self._main_wait = self._advance(self._main, self._main_wait, view, dt, start=self._main_wait is None)
            if self._main_wait is None:
                self._main = None

    def _advance(self, activity: Activity, wait: _Wait | None, view: CellView, dt: float,
                 start: bool = False) -> _Wait | None:  # fmt: skip
        """Run ``activity`` until it waits again; None when it has finished."""
        if wait is not None and not start:
            wait.timeout_s -= dt
            if wait.until is not None:
                if not (wait.until(view) or wait.timeout_s <= 0):
                    return wait
            else:
                wait.work_s -= dt
                if wait.work_s > 1e-9:
                    return wait
        try:
            return next(activity)
        except StopIteration:
            return None

    def _restore_main_pose(self) -> None:
        """Back to what the main activity was doing (its pose); it resumes once the body is there."""
        here = self._pose_now()
        if _pose_distance(here, self._main_pose) > 0.02:
            duration = self._go(self._main_pose, self._walk_s(self._main_pose))
            self._queue.insert(0, _Reaction(self._now, "settle", {"s": duration}))

    def _schedule(self, kind: str, delay_s: float, key: str = "", **data: Any) -> None:
        if key and (key == self._running_key or any(r.key == key for r in self._queue)):
            return
        self._queue.append(_Reaction(self._now + delay_s, kind, data, key))

    # ------------------------------------------------------------------ main activity
    def _work(self) -> Activity:
        walk = self._walk_s(self.station)
        self._main_pose = self.station
        self._go(self.station, walk)
        yield _Wait(work_s=walk)
        self._main_pose = self._working()
        self._go(self._main_pose, 0.6)
        self._say("StartExperimentIntent")
        yield _Wait(work_s=0.6)
        self._give_destination(0, initial=True)
        yield _Wait(work_s=0.3)
        for i, plan in enumerate(self.plans):
            self._current_part = i
            self._main_pose = self._working()
            yield _Wait(until=lambda v, i=i: self._part_ready(v, i), timeout_s=math.inf)
            yield from self._pick(i)
            if i + 1 < len(self.plans) and not self.plans[i + 1].forget:
                self._give_destination(i + 1)
            yield from self._assemble(plan)
            if plan.shelf:
                yield from self._shelf_trip(plan)
        self.finished_s = self._now
        self.note("done", "assembly finished")

    def _part_ready(self, view: CellView, index: int) -> bool:
        """Part ``index`` lies on the table and the robot has left its area (its retreat is done)."""
        step, phase = int(view.task.get("step", 0)), view.task.get("phase")
        robot_gone = step > index or phase in ("home", "done")
        return robot_gone and self._where(view, index) is not None

    def _where(self, view: CellView, index: int) -> str | None:
        part = self.parts[index]
        return next((a for a, parts in view.on_table.items() if part in parts), None)

    def _pick(self, index: int) -> Activity:
        area = self._where(self._view, index) or self.plans[index].area
        target = self.areas[area] + np.array([0.0, 0.0, 0.05])
        stand = Pose(TABLE_FRONT_X_M - 0.05, float(np.clip(target[1], self.station.y_m - 0.3, self.station.y_m + 0.3)),
                     yaw_rad=math.pi)
        pose = reach(replace(stand, lean_m=0.25), "right", tuple(target), self.body)
        self._main_pose = pose
        t = self._go(pose, max(0.8, self._walk_s(stand)))
        yield _Wait(work_s=t + self.params.pick_s)
        part = self.inventory.pick_up(area)
        self.note("pick", f"took {part} from the {area} area")
        self._main_pose = self._working()
        t = self._go(self._main_pose, 0.8)
        yield _Wait(work_s=t)

    def _assemble(self, plan: StepPlan) -> Activity:
        self._main_pose = self._working()
        if not plan.intrude:
            yield _Wait(work_s=plan.assembly_s)
            return
        before = plan.assembly_s * plan.intrude_at
        yield _Wait(work_s=before)
        yield from self._intrude(plan)
        self._main_pose = self._working()
        t = self._go(self._main_pose, self._walk_s(self._main_pose))
        yield _Wait(work_s=t + plan.assembly_s - before)

    def _intrude(self, plan: StepPlan) -> Activity:
        self._abort_intrusion = False
        target = plan.intrude_target_m
        if plan.intrude_kind == "reach":
            pose = reach(replace(self.station, lean_m=0.3), "right", target, self.body)
            t = 0.7
        else:
            # walk along the table's side to the bin and reach into it
            side = 1.0 if target[1] > 0 else -1.0
            stand = Pose(target[0] + 0.35, target[1] + side * 0.5, yaw_rad=math.atan2(-side * 0.5, -0.35))
            pose = reach(replace(stand, lean_m=0.2), "right", target, self.body)
            t = self._walk_s(stand)
        self.note("intrude", f"{plan.intrude_kind} to {np.round(target, 2).tolist()}")
        self._main_pose = pose
        self._intruding = True
        self._go(pose, t)
        yield _Wait(until=lambda v: self._abort_intrusion, timeout_s=t)
        if not self._abort_intrusion:
            yield _Wait(until=lambda v: self._abort_intrusion, timeout_s=plan.intrude_s)
        self._intruding = False

    def _shelf_trip(self, plan: StepPlan) -> Activity:
        shelf = SHELF_A if plan.shelf_side == 0 else SHELF_B
        pose = Pose(*shelf).facing(shelf[0] + 1.0, shelf[1])
        self._main_pose = pose
        t = self._go(pose, self._walk_s(pose))
        self.note("shelf", f"to the shelf at {shelf}")
        yield _Wait(work_s=t + plan.shelf_dwell_s)
        self._main_pose = self._working()
        t = self._go(self._main_pose, self._walk_s(self.station))
        yield _Wait(work_s=t)

    # ------------------------------------------------------------------ talking and gesturing
    def _say(self, intent: str, slots: dict[str, str] | None = None, command: bool = True) -> str:
        """Speak now, or — within ``TURN_GAP_S`` of the last utterance — as soon as the turn is free."""
        wait = self._last_say_s + TURN_GAP_S - self._now
        if wait > 0:
            self._queue.append(_Reaction(self._now + wait, "speak", {"intent": intent, "slots": slots,
                                                                     "command": command}))
            return ""
        self._last_say_s = self._now
        if command:
            self._last_command = (intent, dict(slots or {}))
        reply = self.voice.say(intent, slots)
        self.note("say", f"{intent} {slots or ''} -> {reply[:80]}")
        return reply

    def _give_destination(self, index: int, initial: bool = False) -> None:
        if index >= len(self.plans) or index in self.said_destination:
            return
        self.said_destination.add(index)
        plan = self.plans[index]
        if plan.point and self.gestures is not None:
            self._schedule("point", 0.0, key=f"point:{index}", area=plan.area)
        else:
            self._say("PlaceObjectIntent", {"area": plan.area})

    # ------------------------------------------------------------------ hearing
    def _listen(self, view: CellView) -> None:
        for event in self.voice.heard():
            prompt = event.get("data", {}).get("prompt", {})
            pid, kind = prompt.get("id"), event.get("type")
            if kind == "prompt.created" and pid not in self._open_prompts:
                self._open_prompts[pid] = prompt
                self._on_prompt(prompt)
            elif kind in ("prompt.cancelled", "prompt.expired", "prompt.answered"):
                self._open_prompts.pop(pid, None)
                self._queue = [r for r in self._queue if r.data.get("prompt_id") != pid]

    def _on_prompt(self, prompt: dict) -> None:
        if prompt.get("kind") == "inform":
            if str(prompt.get("correlation_id") or "").startswith("fusion:") and self._last_command is not None:
                # fusion did not understand ("... Please say it again."): repeat the command, in words
                self.note("heard", str(prompt.get("text", ""))[:100])
                self._schedule("repeat", self._reaction_s(), key="repeat")
            return
        words = len(str(prompt.get("text", "")).split())
        delay = min(words, GIST_WORDS) / WORDS_PER_S + self._reaction_s()
        self.note("heard", str(prompt.get("text", ""))[:100])
        self._schedule("answer", delay, key=f"prompt:{prompt.get('id')}", prompt_id=prompt.get("id"), prompt=prompt)

    # ------------------------------------------------------------------ seeing
    def _watch(self, view: CellView) -> None:
        task = view.task
        active = task.get("phase") in ACTIVE_PHASES and view.loop_state == "moving"
        near = view.min_separation_m < NEAR_M
        if active and near and view.alpha < STUCK_ALPHA:
            self._stuck_since = self._stuck_since if self._stuck_since is not None else view.now_s
        else:
            self._stuck_since = None
        self._maybe_stop_gesture(view, active, near)
        if view.now_s < self._next_glance:
            return
        self._next_glance = view.now_s + self._glance_gap()
        self._glance(view)

    def _glance(self, view: CellView) -> None:
        task = view.task
        if self._stuck_since is not None and view.now_s - self._stuck_since >= STUCK_FOR_S:
            self.note("notice", "the robot is held near me")
            self._schedule("make_room", self._reaction_s(), key="make_room", trajectory_id=task.get("trajectory_id"))
            if self.rng.random() < self.params.status_question_probability:
                self._schedule("status", self._reaction_s(), key="status")
            return
        waiting = task.get("waiting_for")
        if waiting == "area":
            step = int(task.get("step", 0))
            self.note("notice", f"the robot waits for a target area for part {step}")
            self._schedule("destination", self._reaction_s(), key=f"destination:{step}", index=step)
        elif waiting == "refill":
            self.note("notice", "the robot's bin is empty")
            self._schedule("refill", self._reaction_s(), key="refill", step=int(task.get("step", 0)))
        elif waiting == "go":
            self.note("notice", "the robot waits for a go")
            self._schedule("go", self._reaction_s(), key="go")

    def _maybe_stop_gesture(self, view: CellView, active: bool, near: bool) -> None:
        index = min(self._current_part, len(self.plans) - 1)
        plan = self.plans[index]
        if not (active and near and plan.stop_gesture and view.min_separation_m < 0.6) or self.gestures is None:
            return
        if index in self._stop_gestured:
            return  # at most once per part that has the habit drawn
        self._stop_gestured.add(index)
        self._schedule("stop_gesture", self._reaction_s(), key="stop_gesture")

    # ------------------------------------------------------------------ reactions
    def _react(self, r: _Reaction) -> Activity:
        handler = {
            "settle": self._settle, "answer": self._answer, "make_room": self._make_room,
            "destination": self._destination, "refill": self._refill, "go": self._say_go,
            "status": self._ask_status, "point": self._point, "stop_gesture": self._stop_gesture,
            "speak": self._speak, "repeat": self._repeat,
        }[r.kind]  # fmt: skip
        return handler(r)

    def _settle(self, r: _Reaction) -> Activity:
        yield _Wait(work_s=float(r.data.get("s", 0.5)))

    def _answer(self, r: _Reaction) -> Activity:
        prompt = r.data["prompt"]
        pid = prompt.get("id")
        if pid not in self._open_prompts:
            return
        dialog, kind = prompt.get("dialog"), prompt.get("kind")
        cid = str(prompt.get("correlation_id") or "")
        expected = [str(x) for x in prompt.get("expected", [])]
        if dialog in ("MoveAway", "RobotStoppedScaling", "ObstacleDetected"):
            if self.rng.random() < self.params.comply_probability:
                self.note("comply", f"making room ({dialog})")
                self._say("AMAZON.YesIntent", command=False)
                room = _Reaction(self._now, "make_room", {"trajectory_id": prompt.get("trajectory_id")})
                yield from self._make_room(room)
            else:
                self.note("decline", f"staying ({dialog})")
                self._say("UserCantMoveIntent", command=False)
            return
        if cid.startswith("task:missing"):
            if self.rng.random() < self.params.comply_probability:
                self._say("AMAZON.YesIntent", command=False)
                self._running_key = "refill"
                yield from self._refill(_Reaction(self._now, "refill", {"force": True}))
            else:
                self._say("AMAZON.NoIntent", command=False)
            return
        if kind == "elicit":
            step = int(self._view.task.get("step", 0)) if self._view else 0
            area = self.plans[min(step, len(self.plans) - 1)].area
            if expected and area not in expected:
                area = expected[0]
            self.said_destination.add(step)
            self._say("PlaceObjectIntent", {"area": area}, command=False)
            return
        if kind == "confirm":
            self._say("AMAZON.YesIntent" if "yes" in expected or not expected else "AMAZON.NoIntent", command=False)

    def _make_room(self, r: _Reaction) -> Activity:
        if self._intruding:
            self._abort_intrusion = True
            self._main_pose = self._working()  # the reach or bin visit is given up: back to the table after
        back = self._stepped_back()
        self.counters["made_room"] += 1
        t = self._go(back, self._walk_s(back))
        tid = r.data.get("trajectory_id")
        yield _Wait(work_s=t)
        yield _Wait(until=lambda v: _robot_passed(v, tid), timeout_s=MAKE_ROOM_MAX_S)

    def _destination(self, r: _Reaction) -> Activity:
        index = int(r.data["index"])
        if self._view is not None and self._view.task.get("waiting_for") != "area":
            return
        self.said_destination.discard(index)
        self._give_destination(index)
        yield from ()

    def _refill(self, r: _Reaction) -> Activity:
        view = self._view
        step = int(view.task.get("step", 0)) if view else 0
        if view is not None and view.task.get("waiting_for") != "refill" and not r.data.get("force"):
            return
        index = min(step, len(self.part_bins) - 1)
        if index in self._refilled:
            return  # already put one there (the robot has not looked again yet)
        self._refilled.add(index)
        bin_name, part = self.part_bins[index], self.parts[index]
        shelf = SHELF_B if self.bins[bin_name][1] < 0 else SHELF_A
        at_shelf = Pose(*shelf).facing(shelf[0] + 1.0, shelf[1])
        t = self._go(at_shelf, self._walk_s(at_shelf))
        self.note("refill", f"fetching a part for {bin_name}")
        yield _Wait(work_s=t + 2.0)
        target = self.bins[bin_name] + np.array([0.0, 0.0, 0.08])
        side = 1.0 if target[1] > 0 else -1.0
        stand = Pose(target[0] + 0.35, target[1] + side * 0.5, yaw_rad=math.atan2(-side * 0.5, -0.35))
        t = self._go(stand, self._walk_s(stand))
        yield _Wait(work_s=t)
        pose = reach(replace(stand, lean_m=0.2), "right", tuple(target), self.body)
        t = self._go(pose, 0.7)
        yield _Wait(work_s=t + 0.5)
        self.inventory.refill(bin_name, part)
        self.note("refill", f"put a {part} into {bin_name}")
        t = self._go(stand, 0.6)
        yield _Wait(work_s=t)
        self._say("CanGoIntent")

    def _speak(self, r: _Reaction) -> Activity:
        self._say(r.data["intent"], r.data.get("slots"), command=bool(r.data.get("command", True)))
        yield from ()

    def _repeat(self, r: _Reaction) -> Activity:
        intent, slots = self._last_command
        if intent == "PlaceObjectIntent" and slots.get("area") in ("there", "here"):
            step = int(self._view.task.get("step", 0)) if self._view else 0
            slots = {"area": self.plans[min(step, len(self.plans) - 1)].area}  # now in words
        self.counters["repeated"] += 1
        self._say(intent, slots)
        yield from ()

    def _say_go(self, r: _Reaction) -> Activity:
        if self._view is not None and self._view.task.get("waiting_for") == "go":
            self._say("CanGoIntent")
        yield from ()

    def _ask_status(self, r: _Reaction) -> Activity:
        self._say("StatusIntent", command=False)
        yield from ()

    def _point(self, r: _Reaction) -> Activity:
        from cellctl.messages import GestureId

        area = r.data["area"]
        wait = self._last_say_s + TURN_GAP_S - self._now
        if wait > 0:
            yield _Wait(work_s=wait)  # the previous command's turn first
        here = self._pose_now()
        hold0, hold1 = self.gestures.perform(GestureId.POINT_AT, self._now, (here.x_m, here.y_m), area=area)
        yield _Wait(work_s=max(0.0, hold0 - self._now))
        target = self.areas[area]
        shoulder = np.array([here.x_m - 0.2, here.y_m - 0.19, self.body.shoulder_height_m + self.body.floor_z_m])
        direction = (target - shoulder) / max(np.linalg.norm(target - shoulder), 1e-9)
        pointing = reach(here, "right", tuple(shoulder + 0.6 * direction), self.body)
        self._go(pointing, 0.3)
        yield _Wait(work_s=0.3)
        self._last_say_s = -math.inf  # the words belong to the gesture: said now
        self._say("PlaceObjectIntent", {"area": "there"})
        yield _Wait(work_s=max(0.0, hold1 - self._now))
        self._go(here, 0.4)
        yield _Wait(work_s=0.4)

    def _stop_gesture(self, r: _Reaction) -> Activity:
        from cellctl.messages import GestureId

        here = self._pose_now()
        hold0, hold1 = self.gestures.perform(GestureId.STOP, self._now, (here.x_m, here.y_m))
        self.note("gesture", "STOP")
        yield _Wait(work_s=max(0.0, hold1 - self._now) + 0.3)
        yield _Wait(work_s=float(self.rng.uniform(1.5, 3.0)))
        self._say("CanGoIntent")


def _robot_passed(view: CellView, trajectory_id: Any) -> bool:
    """The robot no longer needs the room: its motion ended and it is not placing or retreating."""
    task = view.task
    if task.get("phase") in ("carry", "place", "retreat"):
        return False
    return task.get("trajectory_id") != trajectory_id or view.loop_state != "moving"


def _pose_distance(p: Pose, q: Pose) -> float:
    hands = max(math.dist(p.left_hand, q.left_hand), math.dist(p.right_hand, q.right_hand))
    return max(math.hypot(p.x_m - q.x_m, p.y_m - q.y_m), abs(p.lean_m - q.lean_m), hands)


__all__ = [
    "REST_HAND",
    "AlexaChannel",
    "CellView",
    "Distributions",
    "GestureChannel",
    "Participant",
    "ParticipantParams",
    "StepPlan",
    "plan_steps",
]
