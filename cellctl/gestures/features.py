"""The landmark encoder: frames → fixed-size feature rows. The ONE encoder of training and live use.

Dataset creation and the live recogniser both call :func:`encode_sequence` / :func:`encode_frame`
(R3 of ``reference/fusion.md`` §11), so a missing landmark is encoded identically in both:

1. Hands are re-assigned to the anatomical side by the distance of each hand's wrist to the pose
   wrists 15/16 (R4), never by the source's handedness label.
2. A body frame is built from the shoulders and the vertical: origin = shoulder centre, axes =
   (person's left, forward, up), unit = shoulder width. Features are invariant to where the person
   stands, which way they face and where the camera is. Without both shoulders visible the frame
   has no body frame and every coordinate feature is zero.
3. A pose landmark below the visibility threshold (R5) is zeros with its flag 0. An absent hand is
   zeros with its presence flag 0 (R2); a hand not seen in this frame is never carried over.

Layout of one row (:data:`FEATURE_SIZE` = 188 values), see :data:`FEATURE_LAYOUT`.
"""

from __future__ import annotations

import numpy as np

from cellctl.gestures.frames import (
    H_MIDDLE_MCP,
    H_WRIST,
    L_SHOULDER,
    L_WRIST,
    N_HAND,
    R_SHOULDER,
    R_WRIST,
    LandmarkFrame,
    LandmarkSequence,
)

ENCODER_VERSION = 1
POSE_FEATURE_LANDMARKS = (0, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24)
_N_POSE_F = len(POSE_FEATURE_LANDMARKS)
_POSE_SEL = np.array(POSE_FEATURE_LANDMARKS)
_HAND_BLOCK = 1 + 3 + (N_HAND - 1) * 3
FEATURE_LAYOUT: tuple[tuple[str, int, int], ...] = (
    ("pose_xyz_body", 0, 3 * _N_POSE_F),
    ("pose_visible", 3 * _N_POSE_F, 4 * _N_POSE_F),
    ("left_present", 4 * _N_POSE_F, 4 * _N_POSE_F + 1),
    ("left_wrist_body", 4 * _N_POSE_F + 1, 4 * _N_POSE_F + 4),
    ("left_shape", 4 * _N_POSE_F + 4, 4 * _N_POSE_F + _HAND_BLOCK),
    ("right_present", 4 * _N_POSE_F + _HAND_BLOCK, 4 * _N_POSE_F + _HAND_BLOCK + 1),
    ("right_wrist_body", 4 * _N_POSE_F + _HAND_BLOCK + 1, 4 * _N_POSE_F + _HAND_BLOCK + 4),
    ("right_shape", 4 * _N_POSE_F + _HAND_BLOCK + 4, 4 * _N_POSE_F + 2 * _HAND_BLOCK),
)
FEATURE_SIZE = FEATURE_LAYOUT[-1][2]
FEATURE_CLIP = 6.0  # features are clipped to ±this (outliers, hallucinated points)


def layout_description() -> list[dict[str, object]]:
    """The feature layout as JSON-friendly records (stored in the model metadata)."""
    doc = {
        "pose_xyz_body": f"pose landmarks {list(POSE_FEATURE_LANDMARKS)} in the body frame (left, forward, up) "
        "/ shoulder width; zero if not visible",
        "pose_visible": "1 where the pose landmark's visibility >= threshold",
        "left_present": "1 if the left hand is detected in this frame",
        "left_wrist_body": "left hand wrist in the body frame / shoulder width",
        "left_shape": "left hand landmarks 1..20 minus its wrist, body axes / wrist-to-middle-MCP length",
        "right_present": "1 if the right hand is detected in this frame",
        "right_wrist_body": "right hand wrist in the body frame / shoulder width",
        "right_shape": "right hand landmarks 1..20 minus its wrist, body axes / wrist-to-middle-MCP length",
    }
    return [{"name": n, "start": a, "stop": b, "doc": doc[n]} for n, a, b in FEATURE_LAYOUT]


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product over the last axis, written out: bitwise the same for any batch size (R3)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _norm3(a: np.ndarray) -> np.ndarray:
    return np.sqrt(_dot3(a, a))


def _cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _in_axes(axes: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectors v (T, K, 3) in the per-frame axes (T, 3, 3) (rows are the axes)."""
    return np.stack([_dot3(v, axes[:, None, k, :]) for k in range(3)], axis=-1)


def assign_hands(
    pose_xyz: np.ndarray, pose_visible: np.ndarray, hands_xyz: np.ndarray, hands_present: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Put each detected hand in the slot of the pose wrist it is nearest to (R4). Shapes (T, ...)."""
    wrists = pose_xyz[:, [L_WRIST, R_WRIST]]  # (T, 2, 3)
    wrist_ok = pose_visible[:, [L_WRIST, R_WRIST]]  # (T, 2)
    hand_wrists = hands_xyz[:, :, H_WRIST]  # (T, 2, 3)
    d = _norm3(hand_wrists[:, :, None, :] - wrists[:, None, :, :])  # (T, hand, wrist)
    both_hands = hands_present[:, 0] & hands_present[:, 1]
    one_hand = hands_present[:, 0] ^ hands_present[:, 1]
    both_wrists = wrist_ok[:, 0] & wrist_ok[:, 1]
    one_wrist = wrist_ok[:, 0] ^ wrist_ok[:, 1]
    swap = np.zeros(len(pose_xyz), dtype=bool)
    # Two hands, two wrists: the cheaper pairing.
    case = both_hands & both_wrists
    swap[case] = (d[case, 0, 0] + d[case, 1, 1]) > (d[case, 0, 1] + d[case, 1, 0])
    # Two hands, one wrist j: the nearer hand goes to slot j.
    case = both_hands & one_wrist
    j = np.argmax(wrist_ok, axis=1)
    rows = np.nonzero(case)[0]
    nearer = np.argmin(d[rows, :, j[rows]], axis=1)
    swap[rows] = nearer != j[rows]
    # One hand in slot i, at least one wrist: the slot of its nearest visible wrist.
    case = one_hand & (wrist_ok[:, 0] | wrist_ok[:, 1])
    rows = np.nonzero(case)[0]
    i = np.argmax(hands_present[rows], axis=1)
    d_i = np.where(wrist_ok[rows], d[rows, i, :], np.inf)
    swap[rows] = np.argmin(d_i, axis=1) != i
    hands = np.where(swap[:, None, None, None], hands_xyz[:, ::-1], hands_xyz)
    present = np.where(swap[:, None], hands_present[:, ::-1], hands_present)
    return hands, present


def body_frames(
    pose_xyz: np.ndarray, pose_visible: np.ndarray, up: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Origin (T,3), axes (T,3,3) with rows (left, forward, up), scale (T,) and validity (T,) per frame."""
    left_sh, right_sh = pose_xyz[:, L_SHOULDER], pose_xyz[:, R_SHOULDER]
    origin = 0.5 * (left_sh + right_sh)
    across = left_sh - right_sh
    scale = _norm3(across)
    up = np.asarray(up, dtype=np.float64)
    up = up / float(np.sqrt(up[0] ** 2 + up[1] ** 2 + up[2] ** 2))
    lateral = across - _dot3(across, up)[:, None] * up
    lat_norm = _norm3(lateral)
    valid = pose_visible[:, L_SHOULDER] & pose_visible[:, R_SHOULDER] & (scale > 1e-6) & (lat_norm > 0.3 * scale)
    lateral = np.where(valid[:, None], lateral / np.maximum(lat_norm, 1e-12)[:, None], 0.0)
    ups = np.where(valid[:, None], up, 0.0)
    axes = np.stack([lateral, _cross3(lateral, ups), ups], axis=1)
    return origin, axes, np.where(valid, scale, 1.0), valid


def encode_arrays(
    pose_xyz: np.ndarray,
    pose_visibility: np.ndarray,
    hands_xyz: np.ndarray,
    hands_present: np.ndarray,
    up: np.ndarray,
    visibility_threshold: float,
) -> np.ndarray:
    """Feature rows (T, FEATURE_SIZE) float32 from stacked landmark arrays (T, ...).

    Every operation is element-wise per frame (no BLAS reductions), so one frame encodes bitwise
    the same alone as inside a sequence.
    """
    pose_visible = pose_visibility >= visibility_threshold
    hands, present = assign_hands(pose_xyz, pose_visible, hands_xyz, hands_present)
    origin, axes, scale, valid = body_frames(pose_xyz, pose_visible, up)
    n = len(pose_xyz)
    wrists = hands[:, :, H_WRIST]  # (T, 2, 3)
    # Every vector to express in the body axes, rotated at once: 15 pose landmarks and 2 hand wrists
    # relative to the shoulder centre, 2 x 20 hand landmarks relative to their wrist.
    vectors = np.concatenate([pose_xyz[:, _POSE_SEL] - origin[:, None, :], wrists - origin[:, None, :],
                              (hands[:, :, 1:] - wrists[:, :, None, :]).reshape(n, -1, 3)], axis=1)
    body = _in_axes(axes, vectors)
    hand_scale = _norm3(hands[:, :, H_MIDDLE_MCP] - wrists)  # (T, 2)
    hand_ok = present & valid[:, None] & (hand_scale > 1e-6)  # (T, 2)
    pose_ok = pose_visible[:, _POSE_SEL] & valid[:, None]  # (T, 15)

    out = np.empty((n, FEATURE_SIZE), dtype=np.float64)
    k = _N_POSE_F
    out[:, : 3 * k] = (body[:, :k] * (pose_ok / scale[:, None])[..., None]).reshape(n, -1)
    out[:, 3 * k: 4 * k] = pose_ok
    shapes = body[:, k + 2:].reshape(n, 2, N_HAND - 1, 3)
    for side in (0, 1):
        base = 4 * k + side * _HAND_BLOCK
        ok = hand_ok[:, side]
        out[:, base] = ok
        out[:, base + 1: base + 4] = body[:, k + side] * (ok / scale)[:, None]
        factor = ok / np.maximum(hand_scale[:, side], 1e-6)
        out[:, base + 4: base + _HAND_BLOCK] = (shapes[:, side] * factor[:, None, None]).reshape(n, -1)
    return np.clip(out, -FEATURE_CLIP, FEATURE_CLIP).astype(np.float32)


def encode_sequence(seq: LandmarkSequence, up: np.ndarray, visibility_threshold: float) -> np.ndarray:
    """Feature rows (N, FEATURE_SIZE) of a whole sequence."""
    return encode_arrays(seq.pose_xyz, seq.pose_visibility, seq.hands_xyz, seq.hands_present, up,
                         visibility_threshold)


def encode_frame(frame: LandmarkFrame, up: np.ndarray, visibility_threshold: float) -> np.ndarray:
    """One feature row (FEATURE_SIZE,) of one frame -- the same computation as :func:`encode_sequence`."""
    return encode_arrays(frame.pose_xyz[None], frame.pose_visibility[None], frame.hands_xyz[None],
                         frame.hands_present[None], up, visibility_threshold)[0]
