"""The one kinematic model of the UR10e, built in Pinocchio from the DH table.

``RobotModel`` is immutable and shared; every user creates its own ``Kinematics`` work
buffer with :meth:`RobotModel.workspace` (Pinocchio ``Data`` is not thread-safe).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from cellctl.kinematics import ur10e
from cellctl.kinematics.capsules import (
    DEFAULT_LINK_CAPSULES,
    CapsuleSpec,
    ToolCapsule,
    dh_point,
)

_WORLD_ALIGNED = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
DEFAULT_TOOL_CAPSULE = ToolCapsule()


def _dh_placement(a_m: float, d_m: float, alpha_rad: float) -> pin.SE3:
    """The fixed part ``Tz(d)·Tx(a)·Rx(alpha)`` of one standard DH transform."""
    ca, sa = np.cos(alpha_rad), np.sin(alpha_rad)
    rotation = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    return pin.SE3(rotation, np.array([a_m, 0.0, d_m]))


@dataclass(frozen=True)
class Limits:
    """Joint limits in SI units (rad, rad/s, rad/s², rad/s³)."""

    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    qd_max_rad_s: np.ndarray
    qdd_max_rad_s2: np.ndarray
    qddd_max_rad_s3: np.ndarray


def default_limits() -> Limits:
    """Published position and speed limits, the documented 5 rad/s² acceleration cap."""
    return Limits(
        q_min_rad=ur10e.Q_MIN_RAD.copy(),
        q_max_rad=ur10e.Q_MAX_RAD.copy(),
        qd_max_rad_s=ur10e.QD_MAX_RAD_S.copy(),
        qdd_max_rad_s2=np.full(6, ur10e.QDD_CAP_RAD_S2),
        qddd_max_rad_s3=np.full(6, 50.0),
    )


@dataclass(frozen=True)
class Capsule:
    """A capsule fixed on one body: ``body`` joint index, end points in that joint's frame."""

    name: str
    body: int
    a_local_m: np.ndarray
    b_local_m: np.ndarray
    radius_m: float


@dataclass(frozen=True)
class CapsuleState:
    """World end points and radii of all capsules, with what their point Jacobians need.

    ``jv`` and ``jw`` are the linear and angular parts of the spatial Jacobian at the world
    origin, per capsule, with the columns of joints that do not move its body zeroed. The
    velocity of a point p fixed on capsule k's body is ``(jv[k] − p × jw[k]) q̇``.
    """

    a_m: np.ndarray  # (n, 3)
    b_m: np.ndarray  # (n, 3)
    radius_m: np.ndarray  # (n,)
    jv: np.ndarray  # (n, 3, 6)
    jw: np.ndarray  # (n, 3, 6)

    def point_jacobian(self, index: np.ndarray, p_m: np.ndarray) -> np.ndarray:
        """3×6 linear Jacobians of points ``p_m`` (k, 3) fixed on capsules ``index`` (k,)."""
        return self.jv[index] - _cross_columns(p_m, self.jw[index])

    def directional_jacobian(
        self, index: np.ndarray, p_m: np.ndarray, n_unit: np.ndarray
    ) -> np.ndarray:
        """Rows ``nᵀ J_v(p)`` (k, 6): speed of point p along unit n per unit joint velocity.

        Uses ``n·(p × w) = (n × p)·w`` so no 3×6 point Jacobian is formed.
        """
        n_cross_p = np.cross(n_unit, p_m)
        jv, jw = self.jv[index], self.jw[index]
        return np.einsum("ki,kij->kj", n_unit, jv) - np.einsum("ki,kij->kj", n_cross_p, jw)

    @property
    def jac_a(self) -> np.ndarray:
        """(n, 3, 6) linear Jacobians of the end points a."""
        return self.jv - _cross_columns(self.a_m, self.jw)

    @property
    def jac_b(self) -> np.ndarray:
        """(n, 3, 6) linear Jacobians of the end points b."""
        return self.jv - _cross_columns(self.b_m, self.jw)


@dataclass(frozen=True, eq=False)
class RobotModel:
    """UR10e kinematics: Pinocchio model with DH frames, TCP, capsules and limits."""

    pin_model: pin.Model
    tool_offset: pin.SE3
    capsules: tuple[Capsule, ...]
    limits: Limits
    dh_frame_ids: tuple[int, ...] = field(default=())
    tcp_frame_id: int = -1

    @property
    def capsule_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.capsules)

    def workspace(self) -> Kinematics:
        """A fresh work buffer for this model (one per thread or process)."""
        return Kinematics(self)


def build_ur10e(
    tool_offset_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    tool_offset_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0),
    tool_capsule: ToolCapsule | None = DEFAULT_TOOL_CAPSULE,
    link_capsules: tuple[CapsuleSpec, ...] = DEFAULT_LINK_CAPSULES,
    limits: Limits | None = None,
    dh_a_m: np.ndarray = ur10e.DH_A_M,
    dh_d_m: np.ndarray = ur10e.DH_D_M,
    dh_alpha_rad: np.ndarray = ur10e.DH_ALPHA_RAD,
) -> RobotModel:
    """Build the UR10e model from the DH table (optionally a per-robot calibration).

    Joint i of the Pinocchio model rotates about the z axis of DH frame i-1; the frame
    ``dh{i}`` is DH frame i, ``flange`` = ``dh6``, ``tcp`` = flange · tool offset.
    """
    limits = limits or default_limits()
    model = pin.Model()
    model.name = "ur10e"
    parent = 0
    placement = pin.SE3.Identity()
    dh_ids = [model.addFrame(pin.Frame("dh0", 0, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))]
    for i, name in enumerate(ur10e.JOINT_NAMES):
        joint_id = model.addJoint(
            parent,
            pin.JointModelRZ(),
            placement,
            name,
            max_effort=np.full(1, 1e3),
            max_velocity=np.full(1, limits.qd_max_rad_s[i]),
            min_config=np.full(1, limits.q_min_rad[i]),
            max_config=np.full(1, limits.q_max_rad[i]),
        )
        model.appendBodyToJoint(joint_id, pin.Inertia.Identity(), pin.SE3.Identity())
        placement = _dh_placement(dh_a_m[i], dh_d_m[i], dh_alpha_rad[i])
        frame = pin.Frame(f"dh{i + 1}", joint_id, 0, placement, pin.FrameType.OP_FRAME)
        dh_ids.append(model.addFrame(frame))
        parent = joint_id
    tool = pin.SE3(pin.rpy.rpyToMatrix(*tool_offset_rpy_rad), np.array(tool_offset_xyz_m))
    flange_placement = model.frames[dh_ids[-1]].placement
    tcp_id = model.addFrame(pin.Frame("tcp", 6, 0, flange_placement * tool, pin.FrameType.OP_FRAME))
    capsules = _place_capsules(model, dh_ids, link_capsules, tool_capsule)
    return RobotModel(model, tool, capsules, limits, tuple(dh_ids), tcp_id)


def _place_capsules(
    model: pin.Model,
    dh_ids: list[int],
    specs: tuple[CapsuleSpec, ...],
    tool_capsule: ToolCapsule | None,
) -> tuple[Capsule, ...]:
    """Express each capsule's end points in the local frame of its carrying joint at q = 0."""
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    frames = np.stack([data.oMf[i].homogeneous for i in dh_ids])
    capsules = []
    for spec in specs:
        joint_pose = data.oMi[spec.body]
        a_local = joint_pose.actInv(dh_point(frames, spec.end_a))
        b_local = joint_pose.actInv(dh_point(frames, spec.end_b))
        capsules.append(Capsule(spec.name, spec.body, a_local, b_local, spec.radius_m))
    if tool_capsule is not None and tool_capsule.length_m > 0:
        flange = model.frames[dh_ids[-1]].placement
        start = flange.act(np.array([0.0, 0.0, tool_capsule.start_m]))
        end = flange.act(np.array([0.0, 0.0, tool_capsule.start_m + tool_capsule.length_m]))
        capsules.append(Capsule("tool", 6, start, end, tool_capsule.radius_m))
    return tuple(capsules)


class Kinematics:
    """Per-user work buffer: FK of frames and TCP, frame Jacobians, capsule states."""

    def __init__(self, model: RobotModel) -> None:
        self.model = model
        self._pm = model.pin_model
        self._data = self._pm.createData()
        caps = model.capsules
        self._n_caps = len(caps)
        self._bodies = [int(c.body) for c in caps]
        self._a_local = np.stack([c.a_local_m for c in caps])
        self._b_local = np.stack([c.b_local_m for c in caps])
        self._radius = np.array([c.radius_m for c in caps])
        self._radius.flags.writeable = False
        # End points a then b, homogeneous, as the columns of one (4, 2n) matrix: one product with all seven
        # stacked (3, 4) poses gives every end point in every body's frame; a fixed gather picks the right ones.
        ends = np.concatenate((self._a_local, self._b_local))
        self._ends_local_h = np.ascontiguousarray(np.concatenate((ends, np.ones((len(ends), 1))), axis=1).T)
        end_bodies = np.array(self._bodies * 2)
        n_ends = len(end_bodies)
        # element (3·body + axis, end) of the (21, 2n) product, flattened, for end-major (2n, 3) output
        self._end_gather = ((3 * end_bodies[:, None] + np.arange(3)[None, :]) * n_ends
                            + np.arange(n_ends)[:, None]).ravel()
        self._poses = np.zeros((7, 4, 4))  # joint placements; [0] is the fixed base
        self._poses[0] = np.eye(4)
        # Pinocchio hands out references into its Data: fetch them once (indexing costs more than
        # the read). They stay valid and current for the life of self._data.
        self._joint_poses = [self._data.oMi[i] for i in range(1, 7)]
        self._world_jac = self._data.J
        # Joint j moves a capsule on body b iff j <= b: mask the Jacobian columns (both halves in one product).
        self._mask = (np.arange(1, 7)[None, :] <= np.array(self._bodies)[:, None])[:, None, :].astype(float)

    # -- single configuration ----------------------------------------------------------
    def frames(self, q: np.ndarray) -> np.ndarray:
        """DH frames 0..6 as a 7×4×4 stack (base frame), for configuration ``q``."""
        pin.framesForwardKinematics(self._pm, self._data, np.asarray(q, dtype=float))
        return np.stack([self._data.oMf[i].homogeneous for i in self.model.dh_frame_ids])

    def tcp_pose(self, q: np.ndarray) -> np.ndarray:
        """4×4 TCP pose in the base frame."""
        pin.framesForwardKinematics(self._pm, self._data, np.asarray(q, dtype=float))
        return self._data.oMf[self.model.tcp_frame_id].homogeneous.copy()

    def frame_jacobian(self, q: np.ndarray, frame: str) -> np.ndarray:
        """6×6 Jacobian (linear; angular) of a named frame's origin, world-aligned axes."""
        fid = self._pm.getFrameId(frame)
        return pin.computeFrameJacobian(
            self._pm, self._data, np.asarray(q, dtype=float), fid, _WORLD_ALIGNED
        ).copy()

    def capsule_state(self, q: np.ndarray) -> CapsuleState:
        """World end points of every capsule and the masked spatial Jacobians of their bodies.

        Kept to a handful of numpy calls (it runs every control cycle): one Pinocchio pass, one
        batched product for all end points, one masked product per Jacobian half.
        """
        pin.computeJointJacobians(self._pm, self._data, np.asarray(q, dtype=float))  # runs FK too
        poses = self._poses
        poses[1:] = [pose.homogeneous for pose in self._joint_poses]
        in_all = poses[:, :3].reshape(21, 4) @ self._ends_local_h  # (21, 2n): every end in every body frame
        ends = in_all.take(self._end_gather).reshape(-1, 3)  # (2n, 3), fresh, contiguous
        n = self._n_caps
        jac = self._world_jac * self._mask  # (n, 6, 6) masked spatial Jacobians at the world origin, WORLD frame
        return CapsuleState(a_m=ends[:n], b_m=ends[n:], radius_m=self._radius, jv=jac[:, :3], jw=jac[:, 3:])

    # -- batches ---------------------------------------------------------------------
    def frames_batch(self, qs: np.ndarray) -> np.ndarray:
        """DH frames for a batch of configurations: (N, 7, 4, 4)."""
        return np.stack([self.frames(q) for q in np.atleast_2d(qs)])

    def tcp_pose_batch(self, qs: np.ndarray) -> np.ndarray:
        """TCP poses for a batch of configurations: (N, 4, 4)."""
        return np.stack([self.tcp_pose(q) for q in np.atleast_2d(qs)])

    def frame_jacobian_batch(self, qs: np.ndarray, frame: str) -> np.ndarray:
        """Frame Jacobians for a batch of configurations: (N, 6, 6)."""
        return np.stack([self.frame_jacobian(q, frame) for q in np.atleast_2d(qs)])


def _cross_columns(p_m: np.ndarray, jw: np.ndarray) -> np.ndarray:
    """``p × jw[:, :, k]`` for every column k: (n, 3) × (n, 3, 6) → (n, 3, 6).

    Written out by components because ``np.cross`` costs ~60 µs at this size.
    """
    px, py, pz = (p_m[:, i, None] for i in range(3))
    wx, wy, wz = jw[:, 0], jw[:, 1], jw[:, 2]
    return np.stack((py * wz - pz * wy, pz * wx - px * wz, px * wy - py * wx), axis=1)
