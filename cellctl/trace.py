"""The safety trace: every tick of a run in one ``.npz`` file (format: docs/trace.md).

:class:`TraceWriter` runs in a thread of a process other than the loop's (``cellctl run``'s
supervisor): it drains the loop's telemetry ring with its own cursor every ``drain_s`` and
appends the rows to a temporary file, so the loop itself never does I/O for the trace and
memory stays bounded however long the run. :meth:`TraceWriter.close` converts the rows into
the documented arrays and writes ``FILE.npz`` atomically (``FILE.npz.tmp`` then rename).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import math
import os
import platform
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.telemetry import TelemetryHandle, TelemetryReader, TelemetryRows

log = logging.getLogger("cellctl.trace")

FORMAT = "cellctl-trace"
FORMAT_VERSION = 1


# ------------------------------------------------------------------------------- rotations
def rotation_vector(rotation: np.ndarray) -> np.ndarray:
    """Axis-angle vector (rx, ry, rz) of a rotation matrix (UR's TCP pose convention)."""
    r = np.asarray(rotation, dtype=float)
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    if math.pi - angle < 1e-6:  # near π: the axis from the diagonal
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        for j in range(3):
            if j != i:
                axis[j] = math.copysign(axis[j], r[i, j] + r[j, i])
        return axis / np.linalg.norm(axis) * angle
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * math.sin(angle))
    return axis * angle


def pose_matrix(pose_vector: np.ndarray) -> np.ndarray:
    """4×4 homogeneous matrix of a UR pose vector (x, y, z, rx, ry, rz)."""
    p = np.asarray(pose_vector, dtype=float)
    rv = p[3:6]
    angle = float(np.linalg.norm(rv))
    out = np.eye(4)
    if angle > 1e-12:
        k = rv / angle
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        out[:3, :3] = np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)
    out[:3, 3] = p[:3]
    return out


# ------------------------------------------------------------------------------- meta
def build_meta(config, model, **extra: Any) -> dict[str, Any]:
    """The trace's ``meta``: SSM parameters with units, robot geometry, config hash, versions."""
    import cellctl
    from cellctl.kinematics import ur10e

    ssm = config.ssm
    capsules = [
        {
            "name": c.name,
            "body": int(c.body),
            "a_local_m": [float(v) for v in c.a_local_m],
            "b_local_m": [float(v) for v in c.b_local_m],
            "radius_m": float(c.radius_m),
        }
        for c in model.capsules
    ]
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "software": {
            "cellctl": cellctl.__version__,
            "python": platform.python_version(),
            "numpy": np.__version__,
            "host": platform.node(),
        },
        "config_sha256": config.digest(),
        "ssm": {
            "v_human_m_s": ssm.v_human_m_s,
            "t_react_s": ssm.t_react_s,
            "t_ctrl_s": ssm.t_ctrl_s,
            "a_brake_m_s2": ssm.a_brake_m_s2,
            "c_intrusion_m": ssm.c_intrusion_m,
            "z_human_m": ssm.z_human_m,
            "z_robot_m": ssm.z_robot_m,
            "resume_margin_m_s": ssm.resume_margin_m_s,
            "units": {"v": "m/s", "t": "s", "a": "m/s^2", "c/z": "m"},
            "bound": "v_lim = sqrt(v_h^2 + (a t_r)^2 + 2 a D') - a t_r - v_h, D' = d_sep - C - Z_d - Z_r",
            "human_speed_rule": "per pair max(v_human_m_s, measured speed of the human part towards the robot)",
        },
        "human": {
            "max_age_s": config.human.max_age_s,
            "representation": "capsules: human_points = end a, human_points_b = end b (equal for keypoints), "
            "base frame, metres; NaN rows are absent parts",
        },
        "robot": {
            "model": config.robot.model,
            "dh": {
                "a_m": [float(v) for v in ur10e.DH_A_M],
                "d_m": [float(v) for v in ur10e.DH_D_M],
                "alpha_rad": [float(v) for v in ur10e.DH_ALPHA_RAD],
                "convention": "standard DH: T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)",
            },
            "tool_offset_xyz_m": [float(v) for v in config.robot.tool_offset_xyz_m],
            "tool_offset_rpy_rad": [float(v) for v in config.robot.tool_offset_rpy_rad],
            "capsules": capsules,
            "capsule_frame": "a_local_m/b_local_m are in the frame of the joint that carries the capsule: "
            "body 0 = base frame; body j = DH frame j-1 rotated by q_j about its z axis",
            "qd_max_rad_s": [float(v) for v in model.limits.qd_max_rad_s],
        },
        "loop": dataclasses.asdict(config.loop),
    }
    meta.update(extra)
    return meta


# ------------------------------------------------------------------------------- writer
@dataclass(frozen=True)
class TraceSummary:
    path: Path
    ticks: int
    lost_ticks: int  # rows overwritten in the telemetry ring before the writer copied them
    gaps: int  # places where consecutive tick numbers are not consecutive


class TraceWriter:
    """Records every telemetry row of a run into ``path`` (an ``.npz`` written on :meth:`close`)."""

    def __init__(self, telemetry: TelemetryHandle, path: str | Path, meta: dict[str, Any],
                 drain_s: float = 0.05, model=None) -> None:
        self.path = Path(path)
        self.meta = dict(meta)
        self._reader = TelemetryReader(telemetry)
        self._reader.cursor = self._reader.head  # record from now on
        self._drain_s = drain_s
        self._model = model
        self._rows_path = self.path.with_name(self.path.name + ".rows.tmp")
        self._rows_file = open(self._rows_path, "wb")  # noqa: SIM115 - closed in close()
        self._ticks = 0
        self._lost = 0
        self._max_parts = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def start(self) -> TraceWriter:
        self._thread = threading.Thread(target=self._run, name="cellctl-trace", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self._drain_s):
            self.drain()

    def drain(self) -> int:
        """Copy what the loop wrote since the last drain; returns the number of rows."""
        with self._lock:
            rows = self._reader.read_new()
            if len(rows):
                np.ascontiguousarray(rows.data, dtype=np.float64).tofile(self._rows_file)
                self._ticks += len(rows)
                counts = rows.col("human_count")
                finite = counts[np.isfinite(counts)]
                if finite.size:
                    self._max_parts = max(self._max_parts, int(finite.max()))
            self._lost += rows.lost
            return len(rows)

    def close(self) -> TraceSummary:
        """Final drain, then write the ``.npz`` (atomically) and remove the temporary rows."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        self.drain()
        self._rows_file.close()
        layout = self._reader.layout
        raw = np.fromfile(self._rows_path, dtype=np.float64).reshape(-1, layout.ncols)
        rows = TelemetryRows(raw, raw[:, layout.index["tick"]].astype(np.int64), layout, self._lost)
        arrays = trace_arrays(rows, self._reader, min(self._max_parts, layout.kmax), self._model)
        gaps = int((np.diff(arrays["tick"]) != 1).sum()) if len(arrays["tick"]) > 1 else 0
        meta = dict(self.meta, ticks=int(len(raw)), lost_ticks=int(self._lost), tick_gaps=gaps)
        arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        os.replace(tmp, self.path)
        self._rows_path.unlink(missing_ok=True)
        if self._lost:
            log.warning("trace %s: %d ticks lost (the writer fell behind the telemetry ring)", self.path, self._lost)
        return TraceSummary(self.path, int(len(raw)), int(self._lost), gaps)


def trace_arrays(rows: TelemetryRows, reader: TelemetryReader, n_parts: int, model=None) -> dict[str, np.ndarray]:
    """The documented arrays of a trace from telemetry rows (see docs/trace.md)."""
    n = len(rows)
    col = rows.col
    k = n_parts
    out: dict[str, np.ndarray] = {
        "tick": rows.ticks.astype(np.int64),
        "t_wall": col("t_wall").copy(),
        "t_robot": col("t_robot").copy(),
        "t_loop": col("t_loop").copy(),
        "q": col("q").copy(),
        "qd": col("qd").copy(),
        "qd_cmd": col("qd_cmd").copy(),
        "alpha": col("alpha").copy(),
        "alpha_safety": col("alpha_safety").copy(),
        "s": col("s").copy(),
        "trajectory_id": col("trajectory_id").copy(),
        "state": np.nan_to_num(col("state"), nan=-1).astype(np.int8),
        "period_s": col("period_s").copy(),
        "compute_s": col("compute_s").copy(),
        "dt_s": col("dt_s").copy(),
        "accel_cmd_rad_s2": col("accel_cmd_rad_s2").copy(),
        "min_separation_m": col("min_separation_m").copy(),
        "v_approach_m_s": col("v_approach_m_s").copy(),
        "v_lim_m_s": col("v_lim_m_s").copy(),
        "overruns": col("overruns").copy(),
        "missed_cycles": col("missed_cycles").copy(),
        "human_valid": col("human_valid") == 1.0,
        "human_age_s": col("human_age_s").copy(),
        "human_count": np.nan_to_num(col("human_count"), nan=0).astype(np.int32),
        "human_points": col("human_a")[:, :k].copy(),
        "human_points_b": col("human_b")[:, :k].copy(),
        "human_velocity": col("human_v")[:, :k].copy(),
        "human_radii_tick": col("human_r")[:, :k].copy(),
    }
    radii = out["human_radii_tick"]
    with np.errstate(all="ignore"):
        out["human_radii"] = np.nanmax(radii, axis=0) if n and k else np.zeros(k)
    out["human_radii"] = np.nan_to_num(out["human_radii"], nan=0.0)
    codes = col("limited_by")
    names = sorted({reader.string(c) for c in np.unique(codes[np.isfinite(codes)])} | {""})
    index = {name: i for i, name in enumerate(names)}
    out["limited_by"] = np.array([index[reader.string(c)] for c in codes], dtype=np.int16)
    out["limited_by_names"] = np.array(names)
    out["tcp_pose_in_base"], source = _tcp_poses(col("tcp_pose"), out["q"], model)
    out["tcp_pose_source"] = np.array(source)
    return out


def _tcp_poses(tcp_vectors: np.ndarray, q: np.ndarray, model) -> tuple[np.ndarray, str]:
    """(N, 4, 4) TCP poses: the robot's own report where it gave one, else forward kinematics of q."""
    n = len(q)
    poses = np.empty((n, 4, 4))
    reported = np.isfinite(tcp_vectors).all(axis=1) if n else np.zeros(0, dtype=bool)
    for i in np.flatnonzero(reported):
        poses[i] = pose_matrix(tcp_vectors[i])
    missing = np.flatnonzero(~reported)
    if missing.size:
        if model is None:
            from cellctl.kinematics import build_ur10e

            model = build_ur10e()
        kin = model.workspace()
        for i in missing:
            poses[i] = kin.tcp_pose(q[i]) if np.isfinite(q[i]).all() else np.full((4, 4), np.nan)
    source = "robot" if not missing.size else "fk" if not reported.any() else "mixed"
    return poses, source


def load_trace(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and the decoded ``meta`` of a trace file."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except FileNotFoundError:
        raise ValueError(f"{path}: no such trace file") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable .npz trace ({exc})") from None
    if "meta" not in arrays:
        raise ValueError(f"{path}: no 'meta' entry; not a cellctl trace")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: 'meta' is not JSON ({exc})") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: meta.format is {meta.get('format')!r}, expected {FORMAT!r}")
    return arrays, meta
