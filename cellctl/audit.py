"""``cellctl audit FILE.npz``: re-check a safety trace against the ISO/TS 15066 SSM bound.

Independent of the loop's code path: it does not import ``cellctl.safety`` or the kinematic
model. From the trace alone (``q``, ``qd_cmd``, ``t_robot``, the human capsules and ``meta``: DH
table, robot capsules, SSM parameters) it recomputes, per tick and per (robot capsule, human
capsule) pair, with its own numpy DH forward kinematics, its own segment–segment distance and its
own speed bound (written from the formulas of reference/safety.md §2):

- the separation ``d = |p − p_h| − r_robot − r_human`` (clamped at 0) of the closest points;
- the bound ``v_lim = sqrt(v_h² + (a·t_r)² + 2a·D') − a·t_r − v_h``, ``D' = d − C − Z_d − Z_r``,
  ``v_h = max(v_human, measured approach speed of the part)``; a negative radicand or a negative
  bound allows no approach at all (``v_allow = max(v_lim, 0)``);
- the robot's approach speed ``n·v(p)`` of the closest robot point towards the person, twice:
  *executed* — the same body-fixed point's displacement from tick i to tick i+1 divided by the
  robot-time step (forward difference of the measured positions: what the arm actually did in
  the cycle that followed the tick's decision, independent of the loop's velocity arithmetic and
  of the controller's velocity report) — and *commanded* — ``n·J_v(p)·qd_cmd`` with its own
  Jacobian (what the loop asked for, which catches a loop that asked for too much even where the
  arm's acceleration limit saved it).

A tick violates the bound when an approach speed exceeds ``v_allow + tolerance``. Exception
(reported, not a violation): *braking lag* — the commanded speed is within the bound and the
executed speed has been above it for less than ``t_react`` (the arm cannot shed speed in zero
time after a sudden drop of the bound, e.g. a new human sample). Ticks with invalid human data
must have α = 0 (the fail-safe rule); α > 0 there is a violation too. Exit status 1 on any
violation, 2 on an unreadable trace, 0 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

EPS = 1e-12


# ------------------------------------------------------------------------------ own kinematics
def _rz(q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) rotations about z."""
    c, s = np.cos(q), np.sin(q)
    out = np.zeros((len(q), 4, 4))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 2, 2] = out[:, 3, 3] = 1.0
    return out


def _dh_fixed(a_m: float, d_m: float, alpha_rad: float) -> np.ndarray:
    """Tz(d)·Tx(a)·Rx(alpha)."""
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    return np.array([[1.0, 0.0, 0.0, a_m], [0.0, ca, -sa, 0.0], [0.0, sa, ca, d_m], [0.0, 0.0, 0.0, 1.0]])


def dh_frames(q: np.ndarray, dh: dict[str, list[float]]) -> tuple[np.ndarray, np.ndarray]:
    """DH frames F_0..F_6 and joint (body) frames B_0..B_6, each (N, 7, 4, 4).

    ``F_j = F_{j-1}·Rz(q_j)·Tz(d_j)·Tx(a_j)·Rx(alpha_j)``; body j's frame is ``F_{j-1}·Rz(q_j)``
    (body 0 is the base). Joint j turns about the z axis of ``F_{j-1}`` through its origin.
    """
    n = len(q)
    frames = np.empty((n, 7, 4, 4))
    bodies = np.empty((n, 7, 4, 4))
    frames[:, 0] = bodies[:, 0] = np.eye(4)
    for j in range(1, 7):
        bodies[:, j] = frames[:, j - 1] @ _rz(q[:, j - 1])
        frames[:, j] = bodies[:, j] @ _dh_fixed(dh["a_m"][j - 1], dh["d_m"][j - 1], dh["alpha_rad"][j - 1])
    return frames, bodies


def tool_matrix(xyz_m: list[float], rpy_rad: list[float]) -> np.ndarray:
    """Flange → TCP: translation and roll-pitch-yaw (R = Rz(yaw)·Ry(pitch)·Rx(roll))."""
    r, p, y = rpy_rad
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    out = np.eye(4)
    out[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    out[:3, 3] = xyz_m
    return out


# ------------------------------------------------------------------------------ own geometry
def closest_segment_points(p1, q1, p2, q2) -> tuple[np.ndarray, np.ndarray]:
    """Parameters (s, t) ∈ [0, 1]² of the closest points of segments p1–q1 and p2–q2 (broadcast).

    The clamped closed form for two segments: minimise over s with t expressed in s, clamp t,
    then recompute s; degenerate (point) segments and parallel segments get their own branch.
    """
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("...k,...k->...", d1, d1)
    e = np.einsum("...k,...k->...", d2, d2)
    f = np.einsum("...k,...k->...", d2, r)
    c = np.einsum("...k,...k->...", d1, r)
    b = np.einsum("...k,...k->...", d1, d2)
    denom = a * e - b * b
    safe_a = np.where(a > EPS, a, 1.0)
    safe_e = np.where(e > EPS, e, 1.0)
    parallel = denom <= EPS * np.maximum(a * e, EPS)
    s = np.where(parallel, 0.0, np.clip((b * f - c * e) / np.where(parallel, 1.0, denom), 0.0, 1.0))
    t = (b * s + f) / safe_e
    s = np.where(t < 0.0, np.clip(-c / safe_a, 0.0, 1.0), np.where(t > 1.0, np.clip((b - c) / safe_a, 0.0, 1.0), s))
    t = np.clip(t, 0.0, 1.0)
    # degenerate segments
    point1, point2 = a <= EPS, e <= EPS
    s = np.where(point1, 0.0, np.where(point2, np.clip(-c / safe_a, 0.0, 1.0), s))
    t = np.where(point2, 0.0, np.where(point1, np.clip(f / safe_e, 0.0, 1.0), t))
    return s, t


def iso_speed_bound(d_prime_m: np.ndarray, v_h: np.ndarray, a: float, t_r: float) -> np.ndarray:
    """ISO/TS 15066 SSM speed bound (paper eq. 2); −inf where the radicand is negative."""
    radicand = v_h * v_h + (a * t_r) ** 2 + 2.0 * a * d_prime_m
    with np.errstate(invalid="ignore"):
        root = np.sqrt(np.where(radicand >= 0.0, radicand, 0.0))
    return np.where(radicand >= 0.0, root - a * t_r - v_h, -np.inf)


# ------------------------------------------------------------------------------ the audit
@dataclass
class TickFinding:
    tick: int
    index: int
    kind: str  # "executed" | "commanded" | "invalid_human" | "braking_lag"
    approach_m_s: float
    allowed_m_s: float
    separation_m: float
    robot_part: str
    human_part: str

    def to_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in self.__dict__.items()}


@dataclass
class AuditReport:
    path: str
    ticks: int
    checked_ticks: int
    violations: list[TickFinding] = field(default_factory=list)
    lag: list[TickFinding] = field(default_factory=list)
    worst_margin_m_s: float = math.inf
    worst: dict[str, Any] = field(default_factory=dict)
    min_separation_m: float = math.inf
    max_human_age_s: float = math.nan
    tcp_check_m: float = math.nan
    timing: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.violations

    def to_dict(self) -> dict[str, Any]:
        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

        return {
            "path": self.path,
            "passed": self.passed,
            "ticks": self.ticks,
            "checked_ticks": self.checked_ticks,
            "violations": [v.to_dict() for v in self.violations],
            "braking_lag": [v.to_dict() for v in self.lag],
            "worst_margin_m_s": num(self.worst_margin_m_s),
            "worst": self.worst,
            "min_separation_m": num(self.min_separation_m),
            "max_human_age_s": num(self.max_human_age_s),
            "tcp_check_m": num(self.tcp_check_m),
            "timing": self.timing,
            "notes": self.notes,
        }


class TraceFormatError(ValueError):
    """The file is not a usable cellctl trace; the message says what is missing."""


def load(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except FileNotFoundError:
        raise TraceFormatError(f"{path}: no such file") from None
    except (OSError, ValueError) as exc:
        raise TraceFormatError(f"{path}: not a readable .npz file ({exc})") from None
    required = ("t_wall", "t_robot", "q", "qd_cmd", "alpha", "human_points", "human_radii", "human_valid", "meta")
    missing = [name for name in required if name not in arrays]
    if missing:
        raise TraceFormatError(f"{path}: missing entries {', '.join(missing)}")
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as exc:
        raise TraceFormatError(f"{path}: meta is not JSON ({exc})") from None
    for key in ("ssm", "robot"):
        if key not in meta:
            raise TraceFormatError(f"{path}: meta has no {key!r} section")
    n = len(arrays["t_wall"])
    if arrays["q"].shape != (n, 6) or arrays["qd_cmd"].shape != (n, 6):
        shapes = f"{arrays['q'].shape} / {arrays['qd_cmd'].shape}"
        raise TraceFormatError(f"{path}: q / qd_cmd must be ({n}, 6), got {shapes}")
    return arrays, meta


def audit_trace(path: str | Path, tolerance_m_s: float = 0.01, chunk: int = 1024) -> AuditReport:
    """Recompute separations, bounds and approach speeds of every tick; collect the findings."""
    arrays, meta = load(path)
    ssm, robot = meta["ssm"], meta["robot"]
    n = len(arrays["t_wall"])
    report = AuditReport(str(path), n, 0)
    caps = robot["capsules"]
    names = [c["name"] for c in caps]
    body = np.array([c["body"] for c in caps])
    a_loc = np.array([c["a_local_m"] + [1.0] for c in caps])  # homogeneous
    b_loc = np.array([c["b_local_m"] + [1.0] for c in caps])
    r_rob = np.array([c["radius_m"] for c in caps])
    q, qd_cmd = arrays["q"], arrays["qd_cmd"]
    t_robot = arrays["t_robot"]
    ticks = arrays["tick"] if "tick" in arrays else np.arange(n)
    ha, hb = arrays["human_points"], arrays.get("human_points_b", arrays["human_points"])
    hr = arrays.get("human_radii_tick")
    if hr is None:
        hr = np.broadcast_to(arrays["human_radii"], ha.shape[:2])
    hv = arrays.get("human_velocity")
    valid = arrays["human_valid"].astype(bool)
    alpha = arrays["alpha"]
    human_names = [str(x) for x in arrays["human_names"]] if "human_names" in arrays else []
    margin = ssm["c_intrusion_m"] + ssm["z_human_m"] + ssm["z_robot_m"]
    v_h0, a_br, t_r = ssm["v_human_m_s"], ssm["a_brake_m_s2"], ssm["t_react_s"]

    # Fail-safe rule: invalid human data ⇒ α = 0.
    for i in np.flatnonzero(~valid & (alpha > 1e-12)):
        report.violations.append(TickFinding(int(ticks[i]), int(i), "invalid_human", math.nan, 0.0, math.nan, "", ""))

    consecutive = np.zeros(n, dtype=bool)
    if n > 1:
        consecutive[:-1] = (np.diff(ticks) == 1) & (np.diff(t_robot) > 0)
    if (~consecutive[:-1]).any():
        report.notes.append(f"{int((~consecutive[:-1]).sum())} ticks without a successor tick (gaps): "
                            "executed speed not checked there")
    # per tick worst (approach − allowed) for executed and commanded, and where
    excess = {"executed": np.full(n, -np.inf), "commanded": np.full(n, -np.inf)}
    where: dict[str, list] = {"executed": [None] * n, "commanded": [None] * n}
    k_parts = ha.shape[1] if ha.ndim == 3 else 0
    min_sep = np.full(n, np.inf)
    for start in range(0, n, chunk):
        sl = slice(start, min(n, start + chunk + 1))  # one extra tick for the forward difference
        _chunk(report, sl, start, min(n, start + chunk), q, qd_cmd, t_robot, ha, hb, hr, hv, valid, consecutive,
               body, a_loc, b_loc, r_rob, robot["dh"], margin, v_h0, a_br, t_r, k_parts, excess, where, min_sep)
    report.checked_ticks = int((valid & (np.arange(n) >= 0)).sum())
    _classify(report, ticks, excess, where, tolerance_m_s, t_robot, t_r, names, human_names, min_sep)
    report.min_separation_m = float(min_sep.min()) if n else math.inf
    if "human_age_s" in arrays and valid.any():
        report.max_human_age_s = float(np.nanmax(arrays["human_age_s"][valid]))
    report.tcp_check_m = _tcp_check(arrays, robot, q)
    report.timing = _timing(arrays, meta)
    return report


def _chunk(report, sl, start, stop, q, qd_cmd, t_robot, ha, hb, hr, hv, valid, consecutive, body, a_loc, b_loc,
           r_rob, dh, margin, v_h0, a_br, t_r, k_parts, excess, where, min_sep) -> None:
    idx = np.arange(sl.start, sl.stop)
    own = idx < stop  # ticks of this chunk (the last one may be the look-ahead)
    frames, bodies = dh_frames(q[idx], dh)
    pose = bodies[:, body]  # (m, R, 4, 4)
    a_w = np.einsum("mrij,rj->mri", pose, a_loc)[..., :3]
    b_w = np.einsum("mrij,rj->mri", pose, b_loc)[..., :3]
    if k_parts == 0:
        return
    h_a, h_b, h_r = ha[idx], hb[idx], hr[idx]
    present = np.isfinite(h_a).all(axis=2) & np.isfinite(h_b).all(axis=2) & np.isfinite(h_r)  # (m, H)
    use = present & valid[idx][:, None] & own[:, None]
    if not use.any():
        return
    h_a0, h_b0 = np.where(present[..., None], h_a, 0.0), np.where(present[..., None], h_b, 0.0)
    P1, Q1 = a_w[:, :, None, :], b_w[:, :, None, :]  # (m, R, 1, 3)
    P2, Q2 = h_a0[:, None, :, :], h_b0[:, None, :, :]  # (m, 1, H, 3)
    s, t = closest_segment_points(P1, Q1, P2, Q2)  # (m, R, H)
    p_rob = P1 + s[..., None] * (Q1 - P1)
    p_hum = P2 + t[..., None] * (Q2 - P2)
    gap = p_hum - p_rob
    dist = np.linalg.norm(gap, axis=-1)
    sep = np.maximum(dist - r_rob[None, :, None] - np.where(present, h_r, 0.0)[:, None, :], 0.0)
    normal = gap / np.where(dist > EPS, dist, 1.0)[..., None]
    contact = (sep <= 0.0) | (dist <= EPS)
    # human speed towards the robot raises v_h (never lowers it)
    v_h = np.full(sep.shape, v_h0)
    if hv is not None:
        vel = hv[idx]
        towards = -np.einsum("mrhk,mhk->mrh", normal, np.where(np.isfinite(vel), vel, 0.0))
        v_h = np.maximum(v_h, towards)
    v_lim = iso_speed_bound(sep - margin, v_h, a_br, t_r)
    allowed = np.where(contact, 0.0, np.maximum(v_lim, 0.0))
    # commanded: n · J_v(p) · qd_cmd with own Jacobian (joint j about z of F_{j-1} through its origin)
    axes, origins = frames[:, :6, :3, 2], frames[:, :6, :3, 3]  # (m, 6, 3)
    v_cmd = np.zeros(p_rob.shape)
    for j in range(6):
        moves = (body >= j + 1)[None, :, None, None]
        col = np.cross(axes[:, j][:, None, None, :], p_rob - origins[:, j][:, None, None, :])
        v_cmd += np.where(moves, col, 0.0) * qd_cmd[idx][:, j][:, None, None, None]
    approach_cmd = np.einsum("mrhk,mrhk->mrh", normal, v_cmd)
    # executed: the same body-fixed point one tick later
    approach_exe = np.full(sep.shape, -np.inf)
    nxt = np.arange(len(idx) - 1)
    if len(nxt):
        p_next = a_w[1:, :, None, :] + s[:-1, ..., None] * (b_w[1:, :, None, :] - a_w[1:, :, None, :])
        dt = (t_robot[idx][1:] - t_robot[idx][:-1])[:, None, None, None]
        vel_exe = (p_next - p_rob[:-1]) / np.where(dt > 0, dt, 1.0)
        approach_exe[:-1] = np.einsum("mrhk,mrhk->mrh", normal[:-1], vel_exe)
        approach_exe[:-1] = np.where(consecutive[idx][:-1, None, None], approach_exe[:-1], -np.inf)
    mask = use[:, None, :]
    sep_masked = np.where(mask, sep, np.inf)
    min_sep[idx[own]] = sep_masked[own].reshape(own.sum(), -1).min(axis=1)
    for kind, approach in (("executed", approach_exe), ("commanded", approach_cmd)):
        over = np.where(mask, approach - allowed, -np.inf)
        flat = over.reshape(len(idx), -1)
        flat_approach, flat_allowed = approach.reshape(len(idx), -1), allowed.reshape(len(idx), -1)
        flat_sep = sep.reshape(len(idx), -1)
        best = flat.argmax(axis=1)
        for m in np.flatnonzero(own):
            i = idx[m]
            value = flat[m, best[m]]
            if value > excess[kind][i]:
                r, h = divmod(int(best[m]), over.shape[2])
                excess[kind][i] = value
                j = best[m]
                where[kind][i] = (r, h, float(flat_approach[m, j]), float(flat_allowed[m, j]), float(flat_sep[m, j]))


def _classify(report, ticks, excess, where, tol, t_robot, t_react, names, human_names, min_sep) -> None:
    def part(h: int) -> str:
        return human_names[h] if h < len(human_names) else f"part{h}"

    def finding(i: int, kind: str, source: str) -> TickFinding:
        r, h, approach, allowed, sep = where[source][i]
        return TickFinding(int(ticks[i]), int(i), kind, approach, allowed, sep, names[r], part(h))

    episode_start: float | None = None
    for i in range(len(ticks)):
        exe, cmd = excess["executed"][i], excess["commanded"][i]
        for source, value in (("executed", exe), ("commanded", cmd)):
            if where[source][i] is not None and -value < report.worst_margin_m_s:
                report.worst_margin_m_s = float(-value)
                r, h, approach, allowed, sep = where[source][i]
                report.worst = {"tick": int(ticks[i]), "velocity": source, "approach_m_s": approach,
                                "allowed_m_s": allowed, "separation_m": sep, "robot_part": names[r],
                                "human_part": part(h)}
        if cmd > tol:
            report.violations.append(finding(i, "commanded", "commanded"))
        if exe > tol:
            if episode_start is None:
                episode_start = t_robot[i]
            if cmd <= tol and t_robot[i] - episode_start < t_react:
                report.lag.append(finding(i, "braking_lag", "executed"))
            else:
                report.violations.append(finding(i, "executed", "executed"))
        else:
            episode_start = None
    report.violations.sort(key=lambda f: (f.index, f.kind))


def _tcp_check(arrays, robot, q) -> float:
    """Largest distance between the recorded TCP position and this audit's own FK (a model check)."""
    if "tcp_pose_in_base" not in arrays or not len(q):
        return math.nan
    step = max(1, len(q) // 200)
    sample = np.arange(0, len(q), step)
    frames, _ = dh_frames(q[sample], robot["dh"])
    tool = tool_matrix(robot.get("tool_offset_xyz_m", [0, 0, 0]), robot.get("tool_offset_rpy_rad", [0, 0, 0]))
    tcp = (frames[:, 6] @ tool)[:, :3, 3]
    recorded = arrays["tcp_pose_in_base"][sample][:, :3, 3]
    err = np.linalg.norm(tcp - recorded, axis=1)
    return float(np.nanmax(err)) if np.isfinite(err).any() else math.nan


def _timing(arrays, meta) -> dict[str, Any]:
    t_wall = arrays["t_wall"]
    nominal = float(meta.get("ssm", {}).get("t_ctrl_s", 0.002))
    if "dt_s" in arrays and np.isfinite(arrays["dt_s"]).any():
        nominal = float(np.nanmin(arrays["dt_s"]))
    out: dict[str, Any] = {"nominal_period_us": nominal * 1e6}
    if len(t_wall) > 1:
        period = np.diff(t_wall)
        p50, p99, p999 = np.percentile(period, [50, 99, 99.9])
        out.update(period_p50_us=p50 * 1e6, period_p99_us=p99 * 1e6, period_p999_us=p999 * 1e6,
                   period_max_us=float(period.max()) * 1e6,
                   late_periods=int((period > 1.5 * nominal).sum()))
    if "compute_s" in arrays:
        compute = arrays["compute_s"][np.isfinite(arrays["compute_s"])]
        if compute.size:
            c50, c99 = np.percentile(compute, [50, 99])
            out.update(compute_p50_us=c50 * 1e6, compute_p99_us=c99 * 1e6, compute_max_us=float(compute.max()) * 1e6,
                       overruns=int((compute > nominal).sum()))
    if "missed_cycles" in arrays and len(arrays["missed_cycles"]):
        out["missed_cycles"] = int(np.nan_to_num(arrays["missed_cycles"][-1]))
    if len(t_wall) > 1 and len(arrays["t_robot"]) > 1:
        wall = float(t_wall[-1] - t_wall[0])
        out["robot_time_s"] = float(arrays["t_robot"][-1] - arrays["t_robot"][0])
        out["wall_time_s"] = wall
    return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in out.items()}


# ------------------------------------------------------------------------------ command line
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("trace", help="a trace written by `cellctl run --trace FILE.npz`")
    parser.add_argument("--tolerance-m-s", type=float, default=0.01,
                        help="approach speed above the bound that still passes (numerical slack), m/s")
    parser.add_argument("--json", action="store_true", help="print the full report as JSON")
    parser.add_argument("--max-lines", type=int, default=200, help="violation lines printed (all are in --json)")


def main(args: argparse.Namespace) -> int:
    if not (args.tolerance_m_s >= 0 and math.isfinite(args.tolerance_m_s)):
        print(f"cellctl audit: --tolerance-m-s must be a finite number >= 0, got {args.tolerance_m_s}", file=sys.stderr)
        return 2
    try:
        report = audit_trace(args.trace, tolerance_m_s=args.tolerance_m_s)
    except TraceFormatError as exc:
        print(f"cellctl audit: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(format_report(report, args.max_lines))
    return 0 if report.passed else 1


def format_report(report: AuditReport, max_lines: int = 200) -> str:
    lines = [f"audit of {report.path}: {report.ticks} ticks, {report.checked_ticks} with valid human data"]
    verdict = "PASS" if report.passed else f"FAIL: {len(report.violations)} violating tick records"
    lines.append(f"verdict: {verdict}")
    if math.isfinite(report.worst_margin_m_s):
        w = report.worst
        lines.append(
            f"worst margin: {report.worst_margin_m_s:+.4f} m/s at tick {w['tick']} ({w['velocity']}: approach "
            f"{w['approach_m_s']:.4f} m/s, allowed {w['allowed_m_s']:.4f} m/s, separation {w['separation_m']:.4f} m, "
            f"{w['robot_part']}↔{w['human_part']})"
        )
    if math.isfinite(report.min_separation_m):
        lines.append(f"minimum separation: {report.min_separation_m:.4f} m")
    if math.isfinite(report.max_human_age_s):
        lines.append(f"oldest human data used: {report.max_human_age_s * 1e3:.1f} ms")
    if math.isfinite(report.tcp_check_m):
        lines.append(f"TCP check (recorded vs this audit's FK): {report.tcp_check_m * 1e3:.3f} mm")
    if report.lag:
        lines.append(f"braking lag (commanded within the bound, arm still slowing, < t_react): {len(report.lag)} ticks")
    t = report.timing
    if "period_p50_us" in t:
        lines.append(
            f"timing: period p50 {t['period_p50_us']:.0f} µs, p99 {t['period_p99_us']:.0f} µs, p99.9 "
            f"{t['period_p999_us']:.0f} µs, max {t['period_max_us']:.0f} µs; late periods (>1.5×) {t['late_periods']}"
        )
    if "compute_p50_us" in t:
        lines.append(
            f"        compute p50 {t['compute_p50_us']:.0f} µs, p99 {t['compute_p99_us']:.0f} µs, max "
            f"{t['compute_max_us']:.0f} µs; overruns {t['overruns']}; missed cycles {t.get('missed_cycles', 0)}"
        )
    lines.extend(f"note: {note}" for note in report.notes)
    for f in report.violations[:max_lines]:
        if f.kind == "invalid_human":
            lines.append(f"  tick {f.tick}: α > 0 with invalid human data")
        else:
            lines.append(
                f"  tick {f.tick}: {f.kind} approach {f.approach_m_s:.4f} m/s > allowed {f.allowed_m_s:.4f} m/s "
                f"(separation {f.separation_m:.4f} m, {f.robot_part}↔{f.human_part})"
            )
    if len(report.violations) > max_lines:
        lines.append(f"  ... {len(report.violations) - max_lines} more (use --json for all)")
    return "\n".join(lines)
