"""A kinematic human upper body for the synthetic generator: proportions, arms, hands → 33 + 2×21 landmarks.

Everything here is in the **person frame**: origin on the floor between the feet, x forward (the way
the person faces), y to the person's left, z up, metres. A body *state* is one flat vector
(:data:`STATE_SIZE`) -- torso lean/yaw/sway, head yaw/pitch and, per arm, the upper-arm and forearm
directions, the hand's finger axis and palm normal and five finger curls -- so that key poses can be
interpolated and perturbed as plain arrays. :func:`landmarks` turns states (T, STATE_SIZE) into
pose (T, 33, 3) and hands (T, 2, 21, 3), hand slot 0 = left.

Proportions follow the usual segment-length ratios of body height (Drillis & Contini), each with a
few per cent of individual variation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellctl.gestures.frames import LEFT, N_HAND, N_POSE, RIGHT

SIDE_SIGN = {LEFT: 1.0, RIGHT: -1.0}  # y direction of each side in the person frame

# State vector layout.
T_LEAN, T_YAW, T_SWAY_X, T_SWAY_Y, T_HEAD_YAW, T_HEAD_PITCH = range(6)
ARM_BASE = (6, 23)  # per side: u 0:3, f 3:6, a 6:9, n 9:12, curls 12:17 (thumb, index, middle, ring, pinky)
STATE_SIZE = 40


def arm_slice(side: int, part: str) -> slice:
    start = ARM_BASE[side] + {"u": 0, "f": 3, "a": 6, "n": 9, "curls": 12}[part]
    return slice(start, start + (5 if part == "curls" else 3))


@dataclass(frozen=True)
class Person:
    height_m: float
    shoulder_half_width_m: float
    shoulder_height_m: float
    hip_half_width_m: float
    hip_height_m: float
    upper_arm_m: float
    forearm_m: float
    hand_length_m: float
    head_above_shoulder_m: float
    knee_height_m: float
    ankle_height_m: float
    foot_half_width_m: float

    @property
    def head_scale(self) -> float:
        return self.height_m / 1.75


def sample_person(rng: np.random.Generator, height_m: float | None = None) -> Person:
    """A plausible adult: 1.50-1.95 m tall, segment ratios with ~4 % individual variation."""
    h = float(rng.uniform(1.50, 1.95)) if height_m is None else float(height_m)

    def r(ratio: float, spread: float = 0.04) -> float:
        return h * ratio * float(1.0 + rng.normal(0.0, spread))

    return Person(
        height_m=h,
        shoulder_half_width_m=r(0.129, 0.06),
        shoulder_height_m=r(0.818, 0.015),
        hip_half_width_m=r(0.095, 0.06),
        hip_height_m=r(0.530, 0.02),
        upper_arm_m=r(0.186),
        forearm_m=r(0.146),
        hand_length_m=r(0.108),
        head_above_shoulder_m=r(0.110, 0.05),
        knee_height_m=r(0.285, 0.03),
        ankle_height_m=r(0.039, 0.05),
        foot_half_width_m=r(0.07, 0.1),
    )


# ----------------------------------------------------------------------------------- helpers
def unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def direction(elevation_rad: float, azimuth_rad: float) -> np.ndarray:
    """Unit vector; elevation up from horizontal, azimuth from forward towards the person's left."""
    ce = np.cos(elevation_rad)
    return np.array([ce * np.cos(azimuth_rad), ce * np.sin(azimuth_rad), np.sin(elevation_rad)])


def angles(v: np.ndarray) -> tuple[float, float]:
    """(elevation, azimuth) of a vector, the inverse of :func:`direction`."""
    v = unit(v)
    return float(np.arcsin(np.clip(v[2], -1.0, 1.0))), float(np.arctan2(v[1], v[0]))


def perpendicular(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The part of ``v`` perpendicular to ``axis``, normalised (rows broadcast)."""
    axis = unit(axis)
    return unit(v - np.sum(v * axis, axis=-1, keepdims=True) * axis)


def rot_z(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def rot_y(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def two_bone_ik(
    shoulder: np.ndarray, wrist_target: np.ndarray, upper_m: float, fore_m: float, pole: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Upper-arm and forearm directions that put the wrist at the target (clamped to reach), elbow towards pole."""
    d = np.asarray(wrist_target, dtype=np.float64) - shoulder
    dist = float(np.clip(np.linalg.norm(d), abs(upper_m - fore_m) + 1e-3, 0.999 * (upper_m + fore_m)))
    d_hat = unit(d)
    cos_a = (upper_m**2 + dist**2 - fore_m**2) / (2.0 * upper_m * dist)
    alpha = float(np.arccos(np.clip(cos_a, -1.0, 1.0)))
    u = np.cos(alpha) * d_hat + np.sin(alpha) * perpendicular(pole, d_hat)
    elbow = shoulder + upper_m * u
    return u, unit(shoulder + dist * d_hat - elbow)


def normalise_states(states: np.ndarray) -> np.ndarray:
    """Re-normalise the direction parts of (T, STATE_SIZE) states (after interpolation or noise)."""
    out = np.array(states, dtype=np.float64, copy=True)
    for side in (LEFT, RIGHT):
        for part in ("u", "f", "a"):
            out[:, arm_slice(side, part)] = unit(out[:, arm_slice(side, part)])
        a = out[:, arm_slice(side, "a")]
        out[:, arm_slice(side, "n")] = perpendicular(out[:, arm_slice(side, "n")], a)
        out[:, arm_slice(side, "curls")] = np.clip(out[:, arm_slice(side, "curls")], 0.0, 1.0)
    return out


# ----------------------------------------------------------------------------------- torso and head
def torso(person: Person, states: np.ndarray) -> dict[str, np.ndarray]:
    """Hip centre, torso rotation, shoulder centre and both shoulders for (T, STATE_SIZE) states."""
    t = np.asarray(states)
    rot = rot_z(t[:, T_YAW]) @ rot_y(t[:, T_LEAN])
    n = len(t)
    hip_c = np.stack([t[:, T_SWAY_X], t[:, T_SWAY_Y], np.full(n, person.hip_height_m)], axis=1)
    spine = np.array([0.0, 0.0, person.shoulder_height_m - person.hip_height_m])
    shoulder_c = hip_c + rot @ spine
    half = rot @ np.array([0.0, person.shoulder_half_width_m, 0.0])
    return {"rot": rot, "hip_c": hip_c, "shoulder_c": shoulder_c, "shoulders": np.stack([shoulder_c + half,
                                                                                         shoulder_c - half], 1)}


def shoulder_positions(person: Person, state: np.ndarray) -> np.ndarray:
    """(2, 3) left and right shoulder of one state."""
    return torso(person, np.asarray(state)[None])["shoulders"][0]


def shoulder_centre(person: Person, state: np.ndarray) -> np.ndarray:
    return torso(person, np.asarray(state)[None])["shoulder_c"][0]


# Head landmarks in the head frame (x forward, y left, z up) for a 1.75 m person.
_HEAD_POINTS = {
    0: (0.10, 0.0, 0.0),
    1: (0.085, 0.015, 0.035), 2: (0.08, 0.032, 0.035), 3: (0.075, 0.047, 0.035),
    4: (0.085, -0.015, 0.035), 5: (0.08, -0.032, 0.035), 6: (0.075, -0.047, 0.035),
    7: (0.0, 0.075, 0.02), 8: (0.0, -0.075, 0.02),
    9: (0.085, 0.025, -0.04), 10: (0.085, -0.025, -0.04),
}

# Hand model, in hand lengths: finger MCP positions (along the finger axis a, towards the thumb side b),
# phalanx lengths and splay (rad, towards b).
INDEX_MCP_A, INDEX_MCP_B = 0.42, 0.10
_FINGERS = (  # (first landmark, mcp_a, mcp_b, lengths, splay)
    (5, INDEX_MCP_A, INDEX_MCP_B, (0.22, 0.13, 0.10), 0.0),
    (9, 0.44, 0.02, (0.25, 0.15, 0.11), 0.0),
    (13, 0.42, -0.06, (0.23, 0.14, 0.10), -0.06),
    (17, 0.38, -0.13, (0.18, 0.11, 0.09), -0.14),
)
_FLEX_MAX = (1.5, 1.7, 1.1)  # MCP, PIP, DIP flexion at curl 1 (rad)
_THUMB_LENGTHS = (0.18, 0.15, 0.12)
_THUMB_FLEX = (0.5, 0.6, 0.6)


def hand_points(wrist: np.ndarray, a: np.ndarray, n: np.ndarray, curls: np.ndarray, side: int, length_m: float
                ) -> np.ndarray:
    """21 hand landmarks (T, 21, 3): wrist, finger axis ``a``, palm normal ``n`` (out of the palm), curls (T, 5)."""
    a, n = unit(a), perpendicular(n, a)
    b = -SIDE_SIGN[side] * np.cross(a, n)  # towards the thumb
    pts = np.zeros((len(wrist), N_HAND, 3))
    pts[:, 0] = wrist
    for col, (first, mcp_a, mcp_b, lengths, splay) in enumerate(_FINGERS, start=1):
        base = np.cos(splay) * a + np.sin(splay) * b
        p = wrist + length_m * (mcp_a * a + mcp_b * b)
        pts[:, first] = p
        phi = np.zeros(len(wrist))
        for k in range(3):
            phi = phi + curls[:, col] * _FLEX_MAX[k]
            seg = np.cos(phi)[:, None] * base + np.sin(phi)[:, None] * n
            p = p + length_m * lengths[k] * seg
            pts[:, first + k + 1] = p
    t0 = unit(0.55 * a + 0.75 * b + 0.3 * n)
    across = perpendicular(0.3 * a - 0.6 * b + 0.7 * n, t0)
    p = wrist + length_m * (0.12 * a + 0.10 * b)
    pts[:, 1] = p
    psi = np.zeros(len(wrist))
    for k in range(3):
        psi = psi + curls[:, 0] * _THUMB_FLEX[k]
        seg = np.cos(psi)[:, None] * t0 + np.sin(psi)[:, None] * across
        p = p + length_m * _THUMB_LENGTHS[k] * seg
        pts[:, 2 + k] = p
    return pts


def landmarks(person: Person, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose (T, 33, 3) and hands (T, 2, 21, 3) in the person frame for (T, STATE_SIZE) states."""
    states = normalise_states(states)
    n_t = len(states)
    tor = torso(person, states)
    pose = np.zeros((n_t, N_POSE, 3))
    head_rot = tor["rot"] @ rot_z(states[:, T_HEAD_YAW]) @ rot_y(states[:, T_HEAD_PITCH])
    head_c = tor["shoulder_c"] + tor["rot"] @ np.array([0.01, 0.0, person.head_above_shoulder_m])
    for idx, offset in _HEAD_POINTS.items():
        pose[:, idx] = head_c + head_rot @ (np.array(offset) * person.head_scale)
    hands = np.zeros((n_t, 2, N_HAND, 3))
    yaw_only = rot_z(states[:, T_YAW])
    for side in (LEFT, RIGHT):
        sign = SIDE_SIGN[side]
        shoulder = tor["shoulders"][:, side]
        elbow = shoulder + person.upper_arm_m * states[:, arm_slice(side, "u")]
        wrist = elbow + person.forearm_m * states[:, arm_slice(side, "f")]
        hand = hand_points(wrist, states[:, arm_slice(side, "a")], states[:, arm_slice(side, "n")],
                           states[:, arm_slice(side, "curls")], side, person.hand_length_m)
        hands[:, side] = hand
        pose[:, 11 + side] = shoulder
        pose[:, 13 + side] = elbow
        pose[:, 15 + side] = wrist
        pose[:, 17 + side] = hand[:, 17]
        pose[:, 19 + side] = 0.5 * (hand[:, 5] + hand[:, 6])
        pose[:, 21 + side] = hand[:, 3]
        hip = tor["hip_c"] + yaw_only @ np.array([0.0, sign * person.hip_half_width_m, 0.0])
        pose[:, 23 + side] = hip
        feet_y = sign * person.foot_half_width_m
        pose[:, 25 + side] = np.array([0.02, sign * 0.9 * person.hip_half_width_m, person.knee_height_m])
        pose[:, 27 + side] = np.array([0.0, feet_y, person.ankle_height_m])
        pose[:, 29 + side] = np.array([-0.06, feet_y, 0.02])
        pose[:, 31 + side] = np.array([0.14, feet_y + sign * 0.02, 0.01])
    return pose, hands
