"""Collision capsules of the UR10e on its physical link axes (reference/ur10e.md §5).

Each capsule is a segment between two points fixed on one rigid body plus a radius. The
end points are built at q = 0 from the DH frame origins ``O_i`` and axes ``z_i``, then stored in
the local frame of the body that carries them, so that both ends move rigidly with that body.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellctl.kinematics.ur10e import ELBOW_OFFSET_M, SHOULDER_OFFSET_M


@dataclass(frozen=True)
class CapsuleSpec:
    """A capsule in terms of DH frames: ``O_i + k·z_i`` for each end, ``body`` its carrier.

    ``body`` is the index of the joint whose body carries the capsule (0 = fixed base).
    Ends are ``(dh_frame, offset_along_z_m)``; DH frame 0 is the base, 6 the flange.
    """

    name: str
    body: int
    end_a: tuple[int, float]
    end_b: tuple[int, float]
    radius_m: float


S, E = SHOULDER_OFFSET_M, ELBOW_OFFSET_M

# Radii: deliberately larger than the tubes so that one capsule covers housings and cables
# (ur10e.md §5 table, "suggested radius" column). Robot position uncertainty is added
# separately (z_robot in the SSM distance), not folded in here.
DEFAULT_LINK_CAPSULES: tuple[CapsuleSpec, ...] = (
    CapsuleSpec("base_column", 0, (0, 0.0), (1, 0.0), 0.09),
    CapsuleSpec("shoulder", 1, (1, 0.0), (1, S), 0.09),
    CapsuleSpec("upper_arm", 2, (1, S), (2, S), 0.085),
    CapsuleSpec("elbow", 3, (2, E), (2, S), 0.075),
    CapsuleSpec("forearm", 3, (2, E), (3, E), 0.08),
    CapsuleSpec("wrist1", 4, (3, E), (4, 0.0), 0.07),
    CapsuleSpec("wrist2", 5, (4, 0.0), (5, 0.0), 0.07),
    CapsuleSpec("wrist3", 6, (5, 0.0), (6, 0.0), 0.075),
)


@dataclass(frozen=True)
class ToolCapsule:
    """Tool + payload capsule from the flange along the tool z axis."""

    length_m: float = 0.15
    radius_m: float = 0.06
    start_m: float = 0.0


def dh_point(frames: np.ndarray, end: tuple[int, float]) -> np.ndarray:
    """World point ``O_i + k·z_i`` from stacked DH frames (7×4×4, frame 0 = base)."""
    index, offset_m = end
    frame = frames[index]
    return frame[:3, 3] + offset_m * frame[:3, 2]
