"""Synthetic landmark sequences of every gesture class, with the failure modes of real landmark pipelines.

A clip is one person in front of the cell: standing at rest, performing one gesture (STOP: arm held
out, palm towards the robot; PAUSE: the two-handed "time-out" T; POINT_AT: forearm and index finger
aimed at a spot on the table) or one of many idle activities (NO_GESTURE: standing, arms crossed,
hands on hips, touching the face, reaching to the table, talking with the hands, waving, holding a
part, looking at a watch), then back to rest. It is rendered through :mod:`cellctl.gestures.body`,
placed in the cell (operator position and orientation, table height), seen from the camera and
degraded as a landmark model degrades it (``reference/fusion.md`` §11):

- proportions and speed: person height 1.50-1.95 m; raise, hold and lower durations vary 2-3x;
- noise and jitter (R1): white and slowly wandering position noise (worse along depth), spikes;
- missing hands (R2): runs of frames without one or both hands, more during fast motion, and
  clips where a hand is never seen;
- left/right swaps (R4): runs of frames with the hand slots exchanged; left-handed gestures (R12);
- hallucinated, occluded points (R5): legs behind the table, hips, arm points and whole frames with
  low visibility and invented positions;
- frame rate (R7): 15-30 fps with jittered intervals and dropped frames.

Per-frame labels: the gesture's id while it is held; 0 (NO_GESTURE) at rest and during the first half
of the raise and the second half of the lowering (a moving arm is not a gesture yet); -1 in between
(windows ending there are not used for training or scoring).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cellctl.config import CellConfig
from cellctl.gestures import body
from cellctl.gestures.body import (
    STATE_SIZE,
    T_HEAD_PITCH,
    T_HEAD_YAW,
    T_LEAN,
    T_SWAY_X,
    T_SWAY_Y,
    T_YAW,
    Person,
    arm_slice,
    direction,
    perpendicular,
    sample_person,
    two_bone_ik,
    unit,
)
from cellctl.gestures.frames import LEFT, N_HAND, N_POSE, RIGHT, LandmarkSequence
from cellctl.gestures.geometry import SensorGeometry
from cellctl.messages import GestureId

GENERATOR_VERSION = 1
IDLE_VARIANTS = ("rest", "arms_crossed", "hands_on_hips", "touch_face", "reach", "gesticulate", "wave",
                 "hold_object", "look_watch")
_IDLE_WEIGHTS = np.array([0.13, 0.10, 0.08, 0.10, 0.20, 0.14, 0.09, 0.09, 0.07])
PURPOSES = {"train": 1, "val": 2, "test": 3, "demo": 4}


@dataclass(frozen=True)
class Augment:
    """How strongly a clip is degraded; :meth:`clean` gives exact landmarks at 30 fps."""

    noise: float = 1.0  # scale of the position noise
    hand_dropout: float = 1.0  # scale of the missing-hand rates
    swap_prob: float = 0.1  # chance of a run of swapped hand slots
    occlusion: float = 1.0  # scale of the occlusion / low-visibility rates
    fps_range: tuple[float, float] = (15.0, 30.0)
    timing_jitter: float = 0.08  # relative std of the frame intervals
    frame_drop_prob: float = 0.02
    left_handed_prob: float = 0.35
    placement_jitter: bool = True  # operator position and heading, table height, camera pose

    @classmethod
    def clean(cls) -> Augment:
        return cls(0.0, 0.0, 0.0, 0.0, (30.0, 30.0), 0.0, 0.0, 0.0, False)


@dataclass(frozen=True, eq=False)
class Scene:
    """The cell the clips are rendered in: nominal camera, named areas, table plane, operator spot."""

    geometry: SensorGeometry
    areas: dict[str, np.ndarray]
    table_z_m: float = 0.0
    operator_xy_in_base_m: tuple[float, float] = (1.35, 0.0)
    operator_yaw_rad: float = np.pi  # facing the robot (-x)
    table_height_m: float = 0.75  # table surface above the floor

    @classmethod
    def from_config(cls, config: CellConfig) -> Scene:
        hip = config.gestures.operator_hip_in_base_m
        return cls(
            SensorGeometry.from_config(config),
            {k: np.array(v, dtype=np.float64) for k, v in config.task.areas.items()},
            config.gestures.table_z_m,
            (hip[0], hip[1]),
        )


@dataclass(frozen=True, eq=False)
class Clip:
    """One synthetic clip: the sensor-frame landmark sequence and what it shows."""

    sequence: LandmarkSequence
    labels: np.ndarray  # (N,) int8 per frame: gesture id while held, 0 at rest, -1 in transitions
    gesture: GestureId
    variant: str
    geometry: SensorGeometry  # the camera pose used to render it (jittered around the scene's)
    person: Person
    left_handed: bool
    area: str | None = None
    target_in_base_m: np.ndarray | None = None
    operator_in_base_m: np.ndarray | None = None  # floor point between the feet


def rng_for(seed: int, purpose: str, index: int = 0) -> np.random.Generator:
    """Independent generator streams: the same seed never gives a training clip to a test set."""
    return np.random.default_rng([int(seed), PURPOSES[purpose], int(index)])


# ----------------------------------------------------------------------------------- key poses
class _Keys:
    """A timeline of key states, interpolated with a minimum-jerk profile between keys."""

    def __init__(self, state: np.ndarray) -> None:
        self.times = [0.0]
        self.states = [state]

    @property
    def end(self) -> float:
        return self.times[-1]

    @property
    def last(self) -> np.ndarray:
        return self.states[-1].copy()

    def to(self, duration_s: float, state: np.ndarray) -> float:
        self.times.append(self.end + max(duration_s, 1e-3))
        self.states.append(state)
        return self.end

    def hold(self, duration_s: float, rng: np.random.Generator, tremor_rad: float = 0.008) -> float:
        """Stay near the last pose for ``duration_s``, with slow small wander."""
        base = self.last
        n = max(1, int(duration_s / 0.4))
        for _ in range(n):
            s = base.copy()
            for side in (LEFT, RIGHT):
                for part in ("u", "f", "a"):
                    s[arm_slice(side, part)] += rng.normal(0.0, tremor_rad, 3)
            s[T_SWAY_X] += rng.normal(0.0, 0.006)
            s[T_SWAY_Y] += rng.normal(0.0, 0.006)
            self.to(duration_s / n, s)
        return self.end

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        times = np.array(self.times)
        states = np.stack(self.states)
        idx = np.clip(np.searchsorted(times, t_s, side="right") - 1, 0, len(times) - 1)
        nxt = np.minimum(idx + 1, len(times) - 1)
        span = np.maximum(times[nxt] - times[idx], 1e-9)
        tau = np.clip((t_s - times[idx]) / span, 0.0, 1.0)
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        return states[idx] + s[:, None] * (states[nxt] - states[idx])


def _set_arm(state: np.ndarray, side: int, u, f, a, n, curls) -> None:
    state[arm_slice(side, "u")] = unit(u)
    state[arm_slice(side, "f")] = unit(f)
    a = unit(a)
    state[arm_slice(side, "a")] = a
    state[arm_slice(side, "n")] = perpendicular(np.asarray(n, dtype=np.float64), a)
    state[arm_slice(side, "curls")] = np.clip(curls, 0.0, 1.0)


def _rest_arm(state: np.ndarray, side: int, rng: np.random.Generator) -> None:
    s = body.SIDE_SIGN[side]
    u = (rng.uniform(-0.06, 0.08), s * rng.uniform(0.03, 0.13), -1.0)
    phi = rng.uniform(0.08, 0.7)
    f = (np.sin(phi), s * rng.uniform(0.0, 0.1), -np.cos(phi))
    a = unit(np.array(f) + (rng.normal(0.0, 0.12), 0.0, 0.0))
    curls = np.r_[rng.uniform(0.15, 0.4), rng.uniform(0.2, 0.55, 4)]
    _set_arm(state, side, u, f, a, (0.0, -s, 0.0), curls)


def _ik_arm(state: np.ndarray, side: int, person: Person, wrist_target: np.ndarray, pole: np.ndarray,
            a: np.ndarray, n: np.ndarray, curls: np.ndarray) -> None:
    shoulder = body.shoulder_positions(person, state)[side]
    u, f = two_bone_ik(shoulder, wrist_target, person.upper_arm_m, person.forearm_m, pole)
    _set_arm(state, side, u, f, a, n, curls)


def _hip_arm(state: np.ndarray, side: int, person: Person, rng: np.random.Generator) -> None:
    s = body.SIDE_SIGN[side]
    target = np.array([rng.uniform(-0.02, 0.06), s * (person.hip_half_width_m + rng.uniform(0.04, 0.09)),
                       person.hip_height_m + rng.uniform(0.02, 0.1)])
    a = unit(np.array([0.2, -s * 0.6, -0.8]) + rng.normal(0, 0.1, 3))
    _ik_arm(state, side, person, target, np.array([-0.4, s, 0.0]), a, (-0.1, -s, 0.0),
            np.r_[rng.uniform(0.1, 0.3), rng.uniform(0.1, 0.4, 4)])


def _rest_state(person: Person, rng: np.random.Generator) -> np.ndarray:
    state = np.zeros(STATE_SIZE)
    state[T_LEAN] = rng.uniform(-0.03, 0.08)
    state[T_YAW] = rng.normal(0.0, 0.05)
    state[T_SWAY_X], state[T_SWAY_Y] = rng.normal(0.0, 0.01, 2)
    state[T_HEAD_YAW] = rng.normal(0.0, 0.15)
    state[T_HEAD_PITCH] = rng.uniform(-0.05, 0.35)
    for side in (LEFT, RIGHT):
        _rest_arm(state, side, rng)
    return state


def _varied(state: np.ndarray, rng: np.random.Generator, person: Person) -> np.ndarray:
    """The same rest posture with a fresh small variation (arms that were at rest re-sampled)."""
    s = state.copy()
    s[T_SWAY_X] += rng.normal(0.0, 0.01)
    s[T_SWAY_Y] += rng.normal(0.0, 0.01)
    s[T_HEAD_YAW] = rng.normal(0.0, 0.15)
    for side in (LEFT, RIGHT):
        for part in ("u", "f"):
            s[arm_slice(side, part)] += rng.normal(0.0, 0.04, 3)
    return s


# ----------------------------------------------------------------------------------- gestures
def _stop_pose(state: np.ndarray, side: int, person: Person, rng: np.random.Generator) -> str:
    s = body.SIDE_SIGN[side]
    fwd, up = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    curls = np.r_[rng.uniform(0.0, 0.25), rng.uniform(0.0, 0.12, 4)]
    if rng.random() < 0.75:  # arm held out towards the robot
        el, az = rng.uniform(-0.1, 0.45), s * rng.uniform(-0.15, 0.3)
        flex = rng.uniform(0.0, 0.5)
        u, f = direction(el, az), direction(el + flex, 0.8 * az)
        variant = "arm_out"
    else:  # hand raised in front of the shoulder (a wave, NO_GESTURE, is off to the side and moving)
        el, az = rng.uniform(-0.7, -0.3), s * rng.uniform(-0.1, 0.25)
        u, f = direction(el, az), direction(rng.uniform(0.9, 1.35), az)
        variant = "hand_up"
    tilt = rng.uniform(-0.1, 0.5)
    a = unit(up + np.tan(tilt) * fwd + rng.normal(0.0, 0.08, 3))
    _set_arm(state, side, u, f, a, fwd + rng.normal(0.0, 0.1, 3), curls)
    state[T_LEAN] = rng.uniform(-0.05, 0.1)
    return variant


def _point_pose(state: np.ndarray, side: int, person: Person, target_p: np.ndarray, rng: np.random.Generator
                ) -> None:
    s = body.SIDE_SIGN[side]
    el_t, az_t = body.angles(target_p - body.shoulder_centre(person, state))
    state[T_LEAN] = rng.uniform(0.0, 0.15)
    state[T_YAW] = 0.3 * az_t * rng.uniform(0.0, 1.0)
    state[T_HEAD_YAW] = az_t * rng.uniform(0.5, 0.9)
    state[T_HEAD_PITCH] = rng.uniform(0.2, 0.5)
    shoulder = body.shoulder_positions(person, state)[side]
    el_u, az_u = body.angles(target_p - shoulder)
    u = direction(el_u - rng.uniform(0.0, 0.15), az_u + s * rng.uniform(0.0, 0.12))
    elbow = shoulder + person.upper_arm_m * u
    # The forearm roughly towards the target (the wrist bends by a few degrees) ...
    el_f, az_f = body.angles(target_p - elbow)
    wrist_sigma = 0.06
    f = direction(el_f + rng.normal(0.0, wrist_sigma), az_f + rng.normal(0.0, wrist_sigma))
    wrist = elbow + person.forearm_m * f
    # ... and the index finger aimed at it: the MCP→tip line through the target, up to a small aim error.
    n = unit(np.array([0.0, -s * np.tan(rng.uniform(-0.3, 0.9)), -1.0]))
    a = unit(target_p - wrist)
    for _ in range(3):
        b = -s * np.cross(a, perpendicular(n, a))
        mcp = wrist + person.hand_length_m * (body.INDEX_MCP_A * a + body.INDEX_MCP_B * b)
        a = unit(target_p - mcp)
    aim_sigma = 0.025
    el_a, az_a = body.angles(a)
    a = direction(el_a + rng.normal(0.0, aim_sigma), az_a + rng.normal(0.0, aim_sigma))
    curls = np.r_[rng.uniform(0.4, 0.9), rng.uniform(0.0, 0.01), rng.uniform(0.75, 1.0, 3)]
    _set_arm(state, side, u, f, a, n, curls)


def _pause_pose(state: np.ndarray, person: Person, top: int, rng: np.random.Generator) -> None:
    bottom = RIGHT if top == LEFT else LEFT
    s_top, s_bot = body.SIDE_SIGN[top], body.SIDE_SIGN[bottom]
    state[T_LEAN] = rng.uniform(-0.03, 0.08)
    centre = body.shoulder_centre(person, state) + np.array(
        [rng.uniform(0.22, 0.34), rng.uniform(-0.04, 0.04), -rng.uniform(0.02, 0.2)]
    )
    hl = person.hand_length_m
    a_top = unit(np.array([rng.normal(0.0, 0.1), -s_top, rng.normal(0.0, 0.08)]))
    wrist_top = centre + np.array([0.0, 0.0, 0.015]) - 0.3 * hl * a_top
    _ik_arm(state, top, person, wrist_top, np.array([-0.2, s_top * 0.8, -0.6]), a_top, (0.0, 0.0, -1.0),
            np.r_[rng.uniform(0.0, 0.3), rng.uniform(0.0, 0.1, 4)])
    a_bot = unit(np.array([rng.normal(0.0, 0.1), rng.normal(0.0, 0.08), 1.0]))
    wrist_bot = centre - np.array([0.0, 0.0, 0.01]) - 0.95 * hl * a_bot
    _ik_arm(state, bottom, person, wrist_bot, np.array([-0.2, s_bot * 0.8, -0.6]), a_bot, (0.0, -s_bot, 0.0),
            np.r_[rng.uniform(0.0, 0.3), rng.uniform(0.0, 0.1, 4)])


# ----------------------------------------------------------------------------------- idle activities
def _idle_timeline(keys: _Keys, variant: str, side: int, person: Person, table_height_m: float,
                   rng: np.random.Generator) -> None:
    s = body.SIDE_SIGN[side]
    other = RIGHT if side == LEFT else LEFT
    rest = keys.last
    sc = body.shoulder_centre(person, rest)

    def transition() -> float:
        return rng.uniform(0.4, 1.0)

    if variant == "rest":
        for _ in range(int(rng.integers(2, 5))):
            keys.to(rng.uniform(0.6, 1.4), _varied(rest, rng, person))
    elif variant in ("arms_crossed", "hands_on_hips", "hold_object"):
        st = rest.copy()
        for sd in (LEFT, RIGHT):
            sgn = body.SIDE_SIGN[sd]
            if variant == "arms_crossed":
                w = sc + np.array([rng.uniform(0.13, 0.2), -sgn * rng.uniform(0.08, 0.15), -rng.uniform(0.18, 0.26)])
                _ik_arm(st, sd, person, w, np.array([-0.2, sgn * 0.6, -0.8]), np.array([0.1, -sgn, 0.3]),
                        (0.0, 0.0, 1.0), rng.uniform(0.3, 0.7, 5))
            elif variant == "hands_on_hips":
                _hip_arm(st, sd, person, rng)
            else:
                w = sc + np.array([rng.uniform(0.2, 0.35), sgn * rng.uniform(0.04, 0.12), -rng.uniform(0.35, 0.5)])
                _ik_arm(st, sd, person, w, np.array([-0.3, sgn * 0.7, -0.6]), np.array([0.7, -sgn * 0.5, -0.3]),
                        (0.0, -sgn, 0.3), rng.uniform(0.5, 0.9, 5))
        keys.to(transition(), st)
        keys.hold(rng.uniform(1.0, 2.5), rng)
        if rng.random() < 0.5:
            keys.to(transition(), _varied(rest, rng, person))
    elif variant == "touch_face":
        head = sc + np.array([0.0, 0.0, person.head_above_shoulder_m])
        spot = head + (np.array([0.1, s * 0.04, -0.06]) if rng.random() < 0.5 else np.array([-0.01, s * 0.06, 0.1]))
        n_rub = int(rng.integers(3, 10))
        keys.to(transition(), keys.last)
        for k in range(n_rub):
            st = rest.copy()
            w = spot + rng.normal(0.0, 0.015, 3) - np.array([0.02, 0.0, 0.12])
            _ik_arm(st, side, person, w, np.array([0.0, s, -1.0]), np.array([0.1, -s * 0.3, 1.0]),
                    (-0.3, -s, 0.0), rng.uniform(0.2, 0.6, 5))
            keys.to(rng.uniform(0.12, 0.3) if k else transition(), st)
        keys.to(transition(), _varied(rest, rng, person))
    elif variant == "reach":
        st = rest.copy()
        st[T_LEAN] = rng.uniform(0.2, 0.45)
        st[T_HEAD_PITCH] = rng.uniform(0.4, 0.8)
        target = np.array([rng.uniform(0.35, 0.65), s * rng.uniform(-0.05, 0.35), table_height_m + 0.05])
        a = np.array([0.6, 0.0, -0.8])
        _ik_arm(st, side, person, target, np.array([0.0, s, -0.5]), a, (0.0, 0.0, -1.0), rng.uniform(0.05, 0.25, 5))
        keys.to(rng.uniform(0.5, 0.9), st)
        grasp = st.copy()
        grasp[arm_slice(side, "curls")] = rng.uniform(0.5, 0.85, 5)
        keys.to(rng.uniform(0.15, 0.6), grasp)
        back = _varied(rest, rng, person)
        back[arm_slice(side, "curls")] = grasp[arm_slice(side, "curls")]
        keys.to(rng.uniform(0.5, 0.9), back)
        keys.hold(rng.uniform(0.3, 1.0), rng)
    elif variant == "gesticulate":
        sides = (side, other) if rng.random() < 0.5 else (side,)
        for k in range(int(rng.integers(4, 9))):
            st = keys.last
            for sd in sides:
                sgn = body.SIDE_SIGN[sd]
                w = sc + np.array([rng.uniform(0.15, 0.35), sgn * rng.uniform(-0.05, 0.25), -rng.uniform(0.15, 0.45)])
                a = unit(np.array([1.0, rng.normal(0.0, 0.5), rng.normal(0.0, 0.5)]))
                _ik_arm(st, sd, person, w, np.array([-0.2, sgn, -0.8]), a, (rng.normal(0, 0.3), -sgn, 1.0),
                        rng.uniform(0.1, 0.6, 5))
            keys.to(rng.uniform(0.25, 0.6) if k else transition(), st)
        keys.to(transition(), _varied(rest, rng, person))
    elif variant == "wave":
        el_u, az_u = rng.uniform(-0.1, 0.3), s * rng.uniform(0.7, 1.2)
        az_f0 = s * rng.uniform(0.4, 0.9)
        for k in range(int(rng.integers(4, 10))):
            st = rest.copy()
            f = direction(rng.uniform(1.1, 1.4), az_f0 + s * 0.3 * (1 if k % 2 else -1))
            _set_arm(st, side, direction(el_u, az_u), f, f, (1.0, 0.0, 0.0),
                     np.r_[rng.uniform(0.0, 0.2), rng.uniform(0.0, 0.2, 4)])
            keys.to(rng.uniform(0.15, 0.25) if k else transition(), st)
        keys.to(transition(), _varied(rest, rng, person))
    elif variant == "look_watch":
        st = rest.copy()
        st[T_HEAD_PITCH] = rng.uniform(0.5, 0.9)
        w = sc + np.array([rng.uniform(0.25, 0.35), -s * rng.uniform(0.0, 0.1), -rng.uniform(0.15, 0.3)])
        _ik_arm(st, side, person, w, np.array([-0.2, s, -0.6]), np.array([0.2, -s, 0.0]), (0.0, 0.0, -1.0),
                rng.uniform(0.3, 0.6, 5))
        keys.to(transition(), st)
        keys.hold(rng.uniform(0.8, 1.8), rng)
        keys.to(transition(), _varied(rest, rng, person))
    else:
        raise ValueError(f"unknown idle variant {variant!r} (known: {', '.join(IDLE_VARIANTS)})")


# ----------------------------------------------------------------------------------- rendering
def _stamps(duration_s: float, augment: Augment, rng: np.random.Generator) -> np.ndarray:
    fps = rng.uniform(*augment.fps_range)
    n_max = int(duration_s * fps * 2) + 4
    dt = (1.0 / fps) * (1.0 + rng.normal(0.0, augment.timing_jitter, n_max))
    dt = np.clip(dt, 0.3 / fps, 3.0 / fps)
    dt += np.where(rng.random(n_max) < augment.frame_drop_prob, dt, 0.0)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    return t[t <= duration_s + 1e-9]


def _smooth_noise(t: np.ndarray, shape: tuple[int, ...], amplitude: float, rng: np.random.Generator) -> np.ndarray:
    """Sum of two random slow sinusoids per component: drifting, not white."""
    out = np.zeros((len(t),) + shape)
    for _ in range(2):
        freq = rng.uniform(0.2, 1.5, shape)
        phase = rng.uniform(0.0, 2 * np.pi, shape)
        amp = amplitude * rng.uniform(0.3, 1.0, shape)
        out += amp * np.sin(2 * np.pi * freq * t.reshape((-1,) + (1,) * len(shape)) + phase)
    return out


def _runs(n: int, rate: float, mean_len: float, rng: np.random.Generator, boost: np.ndarray | None = None
          ) -> np.ndarray:
    """A boolean mask (n,) of runs starting with probability ``rate`` (times ``boost``) per frame."""
    mask = np.zeros(n, dtype=bool)
    p = rate * (np.ones(n) if boost is None else boost)
    for start in np.nonzero(rng.random(n) < p)[0]:
        mask[start: start + 1 + int(rng.geometric(1.0 / max(mean_len, 1.0)))] = True
    return mask


def _degrade(pose: np.ndarray, hands: np.ndarray, t: np.ndarray, augment: Augment, rng: np.random.Generator
             ) -> tuple[np.ndarray, ...]:
    """Noise, visibility, occlusion, hand dropouts and swaps, in the sensor frame (z = depth)."""
    n = len(t)
    pose, hands = pose.copy(), hands.copy()
    k = augment.noise
    sigma = np.array([rng.uniform(0.003, 0.012)] * 2 + [rng.uniform(0.008, 0.03)]) * k
    pose_noise = rng.normal(0.0, 1.0, pose.shape) * sigma
    pose_noise += _smooth_noise(t, (N_POSE, 3), rng.uniform(0.0, 0.008) * k, rng)
    spikes = rng.random((n, N_POSE)) < rng.uniform(0.0, 0.008) * min(k, 1.0)
    pose_noise += spikes[..., None] * rng.normal(0.0, 0.06, pose.shape)
    pose += pose_noise
    # Hands are anchored at the (noisy) pose wrist, with their own small noise and a scale error.
    for side in (LEFT, RIGHT):
        wrist = hands[:, side, :1]
        scale = 1.0 + rng.uniform(-0.15, 0.15) * min(k, 1.0)
        hands[:, side] = wrist + scale * (hands[:, side] - wrist) + pose_noise[:, 15 + side][:, None, :]
        hands[:, side] += rng.normal(0.0, rng.uniform(0.001, 0.004) * k, (n, N_HAND, 3))

    vis = rng.uniform(0.75, 1.0, (n, N_POSE))
    occluded = np.zeros((n, N_POSE), dtype=bool)
    occ = augment.occlusion
    if rng.random() < 0.8 * occ:
        occluded[:, 25:] = True  # legs behind the table
    if rng.random() < 0.3 * occ:
        occluded[:, 23:25] = True
    if rng.random() < 0.05 * occ:
        occluded[:, 0:11] = True
    if rng.random() < 0.25 * occ:
        side = int(rng.integers(0, 2))
        parts = rng.choice([13, 15, 17, 19, 21], size=int(rng.integers(1, 4)), replace=False) + side
        occluded[np.ix_(_runs(n, 0.03, 6.0, rng), parts)] = True
    lost = _runs(n, 0.004 * occ, 2.0, rng)
    occluded[lost] = True
    vis[occluded] = rng.uniform(0.0, 0.35, occluded.sum())
    pose[occluded] += rng.normal(0.0, 0.05, (int(occluded.sum()), 3))

    present = np.ones((n, 2), dtype=bool)
    d = augment.hand_dropout
    if d > 0.0:
        speed = np.zeros((n, 2))
        if n > 1:
            speed[1:] = np.linalg.norm(np.diff(hands[:, :, 0], axis=0), axis=-1) / np.maximum(np.diff(t), 1e-3)[:, None]
        for side in (LEFT, RIGHT):
            boost = 1.0 + 2.0 * (speed[:, side] > 0.5)
            present[_runs(n, rng.uniform(0.0, 0.05) * d, rng.uniform(2.0, 10.0), rng, boost), side] = False
            if rng.random() < 0.06 * d:
                present[:, side] = False
    present[lost] = False
    if rng.random() < augment.swap_prob:
        length = int(rng.uniform(0.1, 1.0) * n)
        start = int(rng.integers(0, max(1, n - length)))
        sl = slice(start, start + length)
        hands[sl] = hands[sl, ::-1].copy()
        present[sl] = present[sl, ::-1].copy()
    hands_vis = rng.uniform(0.0, 1.0, (n, 2, N_HAND))  # meaningless, like MediaPipe's
    return pose, np.clip(vis, 0.0, 1.0), hands, present, hands_vis


def _placement(scene: Scene, augment: Augment, rng: np.random.Generator) -> tuple[np.ndarray, float, float,
                                                                                  SensorGeometry]:
    x, y = scene.operator_xy_in_base_m
    yaw, table_h = scene.operator_yaw_rad, scene.table_height_m
    geometry = scene.geometry
    if augment.placement_jitter:
        x, y = x + rng.uniform(-0.2, 0.25), y + rng.uniform(-0.35, 0.35)
        yaw += rng.uniform(-0.45, 0.45)
        table_h = rng.uniform(0.72, 0.92)
        target = geometry.sensor_in_base_m + geometry.rotation_base_from_sensor[:, 2]
        geometry = SensorGeometry.look_at(geometry.sensor_in_base_m + rng.normal(0.0, 0.1, 3),
                                          target + rng.normal(0.0, 0.08, 3))
    floor = np.array([x, y, scene.table_z_m - table_h])
    return floor, yaw, table_h, geometry


def make_clip(
    gesture: GestureId | int,
    rng: np.random.Generator,
    scene: Scene,
    augment: Augment | None = None,
    *,
    area: str | None = None,
    left_handed: bool | None = None,
    person: Person | None = None,
    variant: str | None = None,
    t0_s: float = 0.0,
    end_in_hold: bool | None = None,
) -> Clip:
    """One clip of ``gesture``; ``area`` picks the point-at target (default: a random area or table spot)."""
    gesture = GestureId(gesture)
    augment = Augment() if augment is None else augment
    person = sample_person(rng) if person is None else person
    if left_handed is None:
        left_handed = bool(rng.random() < augment.left_handed_prob)
    side = LEFT if left_handed else RIGHT
    floor, yaw, table_h, geometry = _placement(scene, augment, rng)
    to_person = body.rot_z(np.array(-yaw))

    keys = _Keys(_rest_state(person, rng))
    other = RIGHT if side == LEFT else LEFT
    if gesture != GestureId.PAUSE and rng.random() < 0.25:
        _hip_arm(keys.states[0], other, person, rng)
    keys.hold(rng.uniform(0.9, 2.0), rng)
    target_base = None
    phases = None  # (raise starts, hold starts, hold ends, back at rest)
    if gesture == GestureId.NO_GESTURE:
        variant = variant or str(rng.choice(IDLE_VARIANTS, p=_IDLE_WEIGHTS / _IDLE_WEIGHTS.sum()))
        _idle_timeline(keys, variant, side, person, table_h, rng)
        keys.hold(rng.uniform(0.2, 0.8), rng)
    else:
        rest = keys.last
        t_raise = keys.end
        pose_state = rest.copy()
        if gesture == GestureId.STOP:
            variant = _stop_pose(pose_state, side, person, rng)
        elif gesture == GestureId.PAUSE:
            top = LEFT if rng.random() < 0.5 else RIGHT
            _pause_pose(pose_state, person, top, rng)
            variant = f"{'left' if top == LEFT else 'right'}_on_top"
        else:
            if area is None and rng.random() < 0.15:
                target_base = np.array([rng.uniform(0.3, 1.0), rng.uniform(-0.7, 0.7), scene.table_z_m])
                variant = "table_spot"
            else:
                area = area if area is not None else str(rng.choice(sorted(scene.areas)))
                if area not in scene.areas:
                    raise ValueError(f"unknown area {area!r} (known: {', '.join(sorted(scene.areas))})")
                target_base = scene.areas[area] + np.r_[rng.normal(0.0, 0.04, 2), 0.0]
                target_base[2] = scene.table_z_m
                variant = f"area_{area}"
            target_p = to_person @ (target_base - floor)
            _point_pose(pose_state, side, person, target_p, rng)
        t_hold = keys.to(rng.uniform(0.3, 0.9), pose_state)
        t_hold_end = keys.hold(rng.uniform(0.7, 2.2), rng)
        t_rest = np.inf
        if end_in_hold is None:
            end_in_hold = bool(rng.random() < 0.3)
        if not end_in_hold:
            t_rest = keys.to(rng.uniform(0.3, 0.8), _varied(rest, rng, person))
            keys.hold(rng.uniform(0.3, 1.0), rng)
        phases = (t_raise, t_hold, t_hold_end, t_rest)

    t = _stamps(keys.end, augment, rng)
    states = keys.sample(t)
    for sd in (LEFT, RIGHT):
        for part in ("u", "f", "a"):
            states[:, arm_slice(sd, part)] += _smooth_noise(t, (3,), 0.006, rng)
    states[:, [T_SWAY_X, T_SWAY_Y]] += _smooth_noise(t, (2,), 0.008, rng)
    pose_p, hands_p = body.landmarks(person, states)
    to_base = body.rot_z(np.array(yaw))
    pose_s = geometry.to_sensor(pose_p @ to_base.T + floor)
    hands_s = geometry.to_sensor(hands_p @ to_base.T + floor)
    pose_s, vis, hands_s, present, hands_vis = _degrade(pose_s, hands_s, t, augment, rng)

    labels = np.zeros(len(t), dtype=np.int8)
    if phases is not None:
        t_raise, t_hold, t_hold_end, t_rest = phases
        labels[(t >= t_raise) & (t < t_rest)] = -1
        # An arm on its way up or down is not a gesture yet (a STOP raise passes through a pointing pose):
        # the first half of the raise and the second half of the lowering count as rest.
        labels[(t >= t_raise) & (t < t_raise + 0.5 * (t_hold - t_raise))] = 0
        if np.isfinite(t_rest):
            labels[(t > t_hold_end + 0.5 * (t_rest - t_hold_end)) & (t < t_rest)] = 0
        labels[(t >= t_hold) & (t <= t_hold_end)] = int(gesture)
    seq = LandmarkSequence(t0_s + t, pose_s, vis, hands_s, present, hands_vis, metric=True)
    return Clip(seq, labels, gesture, str(variant), geometry, person, bool(left_handed), area, target_base, floor)


def make_session(
    items: list[tuple[GestureId | int, str | None]],
    rng: np.random.Generator,
    scene: Scene,
    augment: Augment | None = None,
    *,
    left_handed: bool | None = None,
    t0_s: float = 0.0,
) -> tuple[LandmarkSequence, np.ndarray, list[Clip]]:
    """Several clips of one person back to back: (sequence, per-frame labels, clips)."""
    augment = Augment() if augment is None else augment
    person = sample_person(rng)
    if left_handed is None:
        left_handed = bool(rng.random() < augment.left_handed_prob)
    fixed = replace(augment, placement_jitter=False)
    clips, t = [], t0_s
    for gesture, area in items:
        clip = make_clip(gesture, rng, scene, fixed, area=area, left_handed=left_handed, person=person, t0_s=t,
                         end_in_hold=False)
        clips.append(clip)
        t = float(clip.sequence.stamps_s[-1]) + 1.0 / 30.0
    seq = LandmarkSequence.concat([c.sequence for c in clips])
    return seq, np.concatenate([c.labels for c in clips]), clips


def parse_schedule(text: str) -> list[tuple[GestureId, str | None]]:
    """``"POINT_AT@left,STOP,NO_GESTURE"`` → [(POINT_AT, "left"), (STOP, None), (NO_GESTURE, None)]."""
    items = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, area = part.partition("@")
        try:
            gesture = GestureId[name.strip().upper()]
        except KeyError:
            raise ValueError(f"unknown gesture {name!r} (known: {', '.join(g.name for g in GestureId)})") from None
        if area and gesture != GestureId.POINT_AT:
            raise ValueError(f"{part!r}: only POINT_AT takes an @area")
        items.append((gesture, area.strip() or None))
    if not items:
        raise ValueError("empty gesture schedule")
    return items
