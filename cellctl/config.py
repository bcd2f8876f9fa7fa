"""``cellctl.toml``: the schema, its defaults (the simulated UR10e cell) and its validation.

Every section is a frozen dataclass; each field may carry ``meta(...)`` with a range, a set
of choices, a fixed length and a one-line doc. ``load_config`` rejects unknown keys and
out-of-range values with a :class:`ConfigError` that names the dotted key.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration value is unknown, of the wrong type or out of range."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key


def meta(
    doc: str = "",
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple[Any, ...] | None = None,
    length: int | None = None,
) -> dict[str, Any]:
    """Field metadata: documentation, inclusive range, allowed values, list length."""
    return {"doc": doc, "lo": lo, "hi": hi, "choices": choices, "length": length}


def _f(default: Any, doc: str = "", **limits: Any) -> Any:
    """A dataclass field with a default and validation metadata."""
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: json.loads(json.dumps(default)), metadata=meta(doc, **limits))
    return field(default=default, metadata=meta(doc, **limits))


# ---------------------------------------------------------------------------------- sections
@dataclass(frozen=True)
class RobotConfig:
    model: str = _f("ur10e", "robot model", choices=("ur10e",))
    host: str = _f("127.0.0.1", "controller address (a real UR10e or `cellctl sim`)")
    rtde_port: int = _f(30004, "RTDE port", lo=1, hi=65535)
    dashboard_port: int = _f(29999, "Dashboard server port", lo=1, hi=65535)
    script_port: int = _f(30002, "secondary interface port for the control program", lo=1, hi=65535)
    tool_offset_xyz_m: list[float] = _f([0.0, 0.0, 0.0], "TCP offset from the flange", length=3)
    tool_offset_rpy_rad: list[float] = _f([0.0, 0.0, 0.0], "TCP rotation (roll, pitch, yaw)", length=3)
    payload_kg: float = _f(1.0, "tool + payload mass", lo=0.0, hi=12.5)
    watchdog_min_frequency_hz: float = _f(
        62.5, "robot-side RTDE watchdog minimum input rate (16 ms + one 2 ms cycle < 20 ms)", lo=10.0, hi=500.0
    )
    connect_timeout_s: float = _f(5.0, "timeout of each connection step", lo=0.1, hi=120.0)
    program_start_timeout_s: float = _f(5.0, "wait for the uploaded control program to answer", lo=0.5, hi=60.0)
    speedj_time_s: float = _f(0.002, "speedj t passed to the robot (one e-Series cycle)", lo=0.002, hi=0.1)
    stop_decel_rad_s2: float = _f(4.0, "deceleration of a commanded stop (leading joint)", lo=0.1, hi=40.0)


@dataclass(frozen=True)
class LimitsConfig:
    qd_max_rad_s: list[float] = _f(
        [2.094, 2.094, 3.142, 3.142, 3.142, 3.142], "joint speed limits", length=6, lo=0.0, hi=3.2
    )
    qdd_max_rad_s2: list[float] = _f([5.0] * 6, "hard cap on commanded joint acceleration", length=6, lo=0.1, hi=40.0)
    qddd_max_rad_s3: list[float] = _f([50.0] * 6, "joint jerk limits of planned motion", length=6, lo=1.0, hi=5000.0)
    qd_nominal_rad_s: float = _f(1.05, "planned speed of the leading joint (movej default)", lo=0.01, hi=3.2)
    qdd_nominal_rad_s2: float = _f(1.4, "planned acceleration of the leading joint", lo=0.01, hi=40.0)


@dataclass(frozen=True)
class SsmConfig:
    v_human_m_s: float = _f(1.6, "assumed human approach speed (ISO/TS 15066 default)", lo=0.0, hi=5.0)
    t_react_s: float = _f(0.15, "reaction time of the chain, excluding the stop", lo=0.0, hi=2.0)
    t_ctrl_s: float = _f(0.002, "control period over which one command is applied", lo=0.0005, hi=0.1)
    a_brake_m_s2: float = _f(2.5, "deceleration towards the person the robot can achieve", lo=0.01, hi=20.0)
    c_intrusion_m: float = _f(0.10, "intrusion distance C", lo=0.0, hi=2.0)
    z_human_m: float = _f(0.05, "human position uncertainty Z_d", lo=0.0, hi=1.0)
    z_robot_m: float = _f(0.01, "robot position uncertainty Z_r", lo=0.0, hi=0.5)
    solver: str = _f("closed_form", "scaling LP solver", choices=("closed_form", "piqp"))
    engine: str = _f("auto", "safety computation: compiled kernels, the numpy reference, auto = numba if it imports",
                     choices=("auto", "numba", "numpy"))
    resume_margin_m_s: float = _f(0.05, "v_lim every pair must exceed to leave a protective stop", lo=0.0, hi=2.0)


@dataclass(frozen=True)
class CapsulesConfig:
    tool_length_m: float = _f(0.15, "tool + payload capsule length along the tool z axis", lo=0.0, hi=1.0)
    tool_radius_m: float = _f(0.06, "tool + payload capsule radius", lo=0.0, hi=0.5)
    radius_overrides_m: dict[str, float] = _f({}, "per-link capsule radius overrides by name")


@dataclass(frozen=True)
class HumanConfig:
    max_age_s: float = _f(0.1, "human data older than this counts as a human at the robot", lo=0.001, hi=5.0)
    workspace_min_m: list[float] = _f([-3.0, -3.0, -0.5], "tracked-space box, base frame", length=3)
    workspace_max_m: list[float] = _f([3.0, 3.0, 2.5], "tracked-space box, base frame", length=3)
    default_radius_m: float = _f(0.1, "radius of a keypoint given without one", lo=0.0, hi=1.0)
    source: str = _f("sim", "human tracking source: the simulated operator, or the UDP feed", choices=("sim", "udp"))
    feed_port: int = _f(30400, "port of the network human feed", lo=1, hi=65535)
    feed_bind_host: str = _f("127.0.0.1", "address the UDP human feed binds to (the tracker PC's route on a cell)")
    feed_clock: str = _f(
        "shared", "how feed timestamps map to this PC's clock (docs/tracking.md)",
        choices=("shared", "estimated", "receive"),
    )  # fmt: skip
    feed_latency_s: float = _f(0.0, "tracker latency assumed when feed_clock = 'receive'", lo=0.0, hi=1.0)
    sim_scene: str = _f("demo", "simulated operator's scene", choices=("demo", "random"))
    sim_seed: int = _f(0, "seed of the simulated operator's random scene", lo=0, hi=2**31 - 1)
    sim_rate_hz: float = _f(50.0, "sample rate of the simulated operator (like a tracker)", lo=1.0, hi=1000.0)


# Sections below are owned by the parts that use them; they grow with those parts.
@dataclass(frozen=True)
class LoopConfig:
    tracking_gain_per_s: float = _f(5.0, "K of the path-tracking correction", lo=0.0, hi=100.0)
    max_correction_rad_s: float = _f(0.2, "bound on the tracking correction", lo=0.0, hi=3.0)
    telemetry_slots: int = _f(4096, "ring-buffer length of the telemetry", lo=16, hi=1_000_000)
    realtime: bool = _f(True, "ask the OS for real-time priority and a pinned core")
    rt_priority: int = _f(50, "SCHED_FIFO priority of the loop process", lo=1, hi=99)
    cpu: int = _f(-1, "CPU core the loop is pinned to (-1: the last core it may use)", lo=-1, hi=1023)
    speedj_accel_rad_s2: float = _f(5.0, "speedj acceleration (leading joint) while tracking", lo=0.1, hi=40.0)
    brake_accel_rad_s2: float = _f(
        8.0, "speedj acceleration when braking (stop, pause, SSM override, fault)", lo=0.1, hi=40.0
    )
    path_end_tolerance_rad: float = _f(0.002, "largest joint error at which a finished path counts as done",
                                       lo=1e-5, hi=0.5)
    rest_speed_rad_s: float = _f(0.005, "joint speed below which the arm counts as at rest", lo=1e-5, hi=0.5)
    join_tolerance_rad: float = _f(0.01, "a path whose first waypoint is farther from q starts at q", lo=1e-5, hi=1.0)
    snapshot_rate_hz: float = _f(20.0, "rate of the predictor snapshots (0: none)", lo=0.0, hi=500.0)
    gc_interval_s: float = _f(5.0, "manual gen-0 garbage collection while idle, between ticks (0: never)",
                              lo=0.0, hi=3600.0)
    max_human_parts: int = _f(16, "human capsules kept per tick in telemetry and trace", lo=1, hi=128)
    mailbox_slots: int = _f(64, "mailbox length; a full mailbox drops the oldest command", lo=4, hi=4096)
    max_commands_per_tick: int = _f(8, "mailbox messages handled per tick", lo=1, hi=256)
    poses_rad: dict[str, list[float]] = _f(
        {"home": [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], "zero": [0.0] * 6},
        "named joint poses for goto commands",
    )


@dataclass(frozen=True)
class PredictorConfig:
    enabled: bool = _f(True, "run the predictive simulator")
    t_sim_s: float = _f(0.002, "virtual step of the forecast; the LP's acceleration rows use it too",
                        lo=0.0005, hi=0.05)
    relative_threshold: float = _f(0.2, "warn when T_virt / T_rem exceeds 1 + this ...", lo=0.0, hi=10.0)
    min_loss_s: float = _f(1.0, "... and T_virt - T_rem exceeds this many seconds", lo=0.0, hi=600.0)
    check: str = _f("projected", "when to test the threshold: as soon as the loss is certain, or on elapsed T_virt",
                    choices=("projected", "elapsed"))
    horizon_s: float = _f(30.0, "most virtual seconds one forecast pass looks ahead", lo=0.1, hi=3600.0)
    max_lead_s: float = _f(15.0, "a slowdown further ahead than this is not announced yet (a re-check will)",
                           lo=0.0, hi=3600.0)
    min_lead_s: float = _f(1.0, "a warning with less lead than this is sent but flagged late", lo=0.0, hi=60.0)
    slowdown_alpha: float = _f(0.9, "α below which the virtual robot counts as slowed (when/where)", lo=0.0, hi=1.0)
    human_model: str = _f("constant_velocity", "how the predicted person moves",
                          choices=("stationary", "constant_velocity"))
    cv_horizon_s: float = _f(1.0, "constant velocity: extrapolate this long, then hold", lo=0.0, hi=10.0)
    cv_max_speed_m_s: float = _f(1.6, "constant velocity: speed bound of each body part", lo=0.0, hi=5.0)
    human_rate_hz: float = _f(50.0, "predicted person re-sampled at this rate (held between, like a tracker)",
                              lo=1.0, hi=2000.0)
    recheck_rate_hz: float = _f(2.0, "re-forecasts per second from the current state until warned or done",
                                lo=0.01, hi=100.0)
    grid_step_s: float = _f(0.02, "tabulation step in s (nominal seconds) of the per-trajectory table",
                            lo=0.001, hi=0.5)
    cutoff: bool = _f(True, "exact skips (free cruise, fixed points); false evaluates every step")
    coarse_step_s: float = _f(0.02, "step while the SSM bound holds the virtual robot below coarse_alpha; 0: off",
                              lo=0.0, hi=0.2)
    coarse_alpha: float = _f(0.9, "α below which an SSM-limited virtual robot takes coarse steps", lo=0.0, hi=1.0)
    engine: str = _f("compiled", "compiled: every step exact in one numba loop (the scaler's kernel); python: the "
                     "Python pass with cutoff/coarse (also used to record a timeline)", choices=("compiled", "python"))
    wait_motion_m: float = _f(0.15, "predicted motion before the slowdown above which the advice is 'wait'",
                              lo=0.0, hi=5.0)
    area_radius_m: float = _f(0.45, "a conflict farther than this (xy) from every named area names none",
                              lo=0.0, hi=10.0)
    nice: int = _f(10, "niceness added to the predictor process (keeps it behind the loop)", lo=0, hi=19)
    avoid_loop_cpu: bool = _f(True, "keep the predictor process off the loop's pinned core")


@dataclass(frozen=True)
class VoiceConfig:
    mode: str = _f(
        "local", "webhook verification: Amazon signatures or a local bearer token", choices=("production", "local")
    )
    bind_host: str = _f("127.0.0.1", "address the web API binds to")
    port: int = _f(8080, "web API port", lo=1, hi=65535)
    skill_id: str = _f("", "Alexa skill id (amzn1.ask.skill....); required in production mode, checked in local if set")
    token_env: str = _f("CELLCTL_TOKENS", "environment variable with bearer tokens: 'TOKEN=scope,scope;TOKEN2=scope'")
    token_file_env: str = _f("CELLCTL_TOKEN_FILE", "environment variable naming a token file ('TOKEN scopes' lines)")
    allowed_hosts: list[str] = _f(["127.0.0.1", "localhost", "::1"], "Host header allow-list (add tunnel/LAN names)")
    cors_origins: list[str] = _f([], "browser origins allowed by CORS (explicit; '*' is refused)")
    max_body_bytes: int = _f(65536, "largest request body accepted", lo=1024, hi=1_048_576)
    rate_limit_per_s: float = _f(100.0, "sustained requests per second per client", lo=0.1, hi=100_000.0)
    rate_burst: int = _f(200, "requests a client may send in a burst", lo=1, hi=1_000_000)
    timestamp_tolerance_s: float = _f(150.0, "Alexa request timestamp window (Amazon: at most 150 s)", lo=1.0, hi=150.0)
    replay_window_s: float = _f(300.0, "how long request ids and idempotency keys are remembered", lo=150.0, hi=86400.0)
    prompt_expiry_s: float = _f(20.0, "default life of a robot prompt without an answer", lo=1.0, hi=600.0)
    poll_interval_s: float = _f(0.05, "period of the robot-event poller and expiry sweep", lo=0.005, hi=5.0)
    conversation_idle_s: float = _f(600.0, "an idle conversation is closed after this", lo=10.0, hi=86400.0)
    max_conversations: int = _f(64, "open conversations kept; the least recently active is closed", lo=1, hi=10_000)
    max_streams: int = _f(32, "concurrent SSE streams", lo=1, hi=1000)
    sse_heartbeat_s: float = _f(15.0, "SSE keep-alive comment period", lo=0.1, hi=300.0)
    notifier_url: str = _f("", "optional http(s) URL that receives robot prompts as JSON POSTs")
    notifier_token_env: str = _f("CELLCTL_NOTIFIER_TOKEN", "environment variable with a bearer token for the notifier")
    notifier_timeout_s: float = _f(2.0, "timeout of one notifier POST", lo=0.1, hi=30.0)
    notifier_queue: int = _f(64, "notifier backlog; the oldest is dropped when full", lo=1, hi=10_000)
    trust_store_path: str = _f("", "PEM bundle of roots for Alexa certificates ('' = certifi or the OS bundle)")
    cert_fetch_timeout_s: float = _f(5.0, "timeout of fetching an Alexa certificate chain", lo=0.1, hi=30.0)
    cert_cache_size: int = _f(16, "Alexa certificate chains kept in memory", lo=1, hi=1000)
    audit_log_path: str = _f("", "append-only JSON-lines audit log ('' = in memory only)")
    gesture_endpoint: bool = _f(True, "serve POST /v1/gestures (operator scope) for tests and integration")


@dataclass(frozen=True)
class GesturesConfig:
    confidence_threshold: float = _f(0.8, "below this a gesture counts as no gesture", lo=0.0, hi=1.0)
    model_path: str = _f("", "gesture model (.pt with its .json beside it); empty = the model shipped in the package")
    debounce_windows: int = _f(2, "consecutive confident windows that must agree before an event", lo=1, hi=30)
    repeat_s: float = _f(2.0, "a gesture held this long is reported again", lo=0.1, hi=60.0)
    max_frame_gap_s: float = _f(0.5, "a longer gap between frames restarts the sliding window", lo=0.05, hi=10.0)
    threads: int = _f(1, "torch threads of the gesture process", lo=1, hi=64)
    camera_index: int = _f(0, "OpenCV camera index of the camera source", lo=0, hi=64)
    camera_mirrored: bool = _f(False, "the camera delivers a mirrored (selfie) image; un-mirrored once, at the camera")
    camera_position_in_base_m: list[float] = _f([-0.3, 0.0, 0.9], "camera optical centre, base frame", length=3)
    camera_target_in_base_m: list[float] = _f([1.35, 0.0, 0.5], "a point on the camera's optical axis", length=3)
    operator_hip_in_base_m: list[float] = _f(
        [1.35, 0.0, 0.2], "hip centre of the operator (places hip-centred world landmarks)", length=3
    )
    operator_zone_min_in_base_m: list[float] = _f(
        [0.8, -1.5, -0.5], "gestures count only while the shoulder centre is in this box", length=3
    )
    operator_zone_max_in_base_m: list[float] = _f([3.0, 1.5, 1.5], "upper corner of the operator zone", length=3)
    table_z_m: float = _f(0.0, "height of the table plane (normal +z) in the base frame", lo=-3.0, hi=3.0)
    max_area_distance_m: float = _f(0.25, "a hit farther than this from every area gives no area", lo=0.01, hi=5.0)
    max_ray_length_m: float = _f(3.0, "hits farther than this along the pointing ray are misses", lo=0.1, hi=20.0)
    min_ray_table_angle_rad: float = _f(
        0.1, "rays flatter than this to the table plane count as parallel (a miss)", lo=0.0, hi=1.5
    )
    visibility_threshold: float = _f(0.5, "pose landmarks below this visibility are not used for rays", lo=0.0, hi=1.0)
    landmark_noise_m: float = _f(0.01, "1-sigma landmark position noise, for the pointing uncertainty", lo=0.0, hi=0.5)
    pointing_bias_rad: float = _f(0.05, "1-sigma aiming error of a pointing person (uncertainty floor)", lo=0.0, hi=1.0)
    pointing_filter_frames: int = _f(9, "median filter length of the pointing ray, frames", lo=1, hi=120)
    area_hysteresis_m: float = _f(0.05, "a new area must be this much nearer to switch the target", lo=0.0, hi=1.0)
    pointing_max_spread_rad: float = _f(
        0.1, "the area changes only while the ray's spread over the filter is below this", lo=0.0, hi=3.2
    )


@dataclass(frozen=True)
class FusionConfig:
    window_s: float = _f(2.0, "recognition window opened by the first input", lo=0.1, hi=30.0)
    grace_s: float = _f(0.1, "a window is decided this long after its end (inputs in flight)", lo=0.0, hi=2.0)
    confidence_threshold: float = _f(0.8, "below this classifier probability the operator is asked", lo=0.0, hi=1.0)
    model_path: str = _f("", "fusion model (.pt with its .json beside it); empty = the model shipped in the package")
    fast_stop: bool = _f(True, "STOP and PAUSE gestures are sent at once, before the window closes")
    clarify_expires_s: float = _f(20.0, "life of a 'Did you mean ...?' prompt and of its pending context",
                                  lo=1.0, hi=600.0)  # fmt: skip
    max_wait_s: float = _f(3600.0, "longest WAIT_TIME accepted; a longer one is asked back", lo=1.0, hi=86400.0)
    max_input_age_s: float = _f(10.0, "inputs stamped longer ago than this are dropped as stale", lo=0.1, hi=600.0)
    max_future_s: float = _f(1.0, "inputs stamped further ahead of the fusion clock are rejected", lo=0.0, hi=60.0)
    queue_slots: int = _f(1024, "input queue length; a full queue drops the oldest input", lo=4, hi=1_000_000)


@dataclass(frozen=True)
class TaskConfig:
    areas: dict[str, list[float]] = _f(
        {"left": [0.6, 0.45, 0.0], "center": [0.75, 0.0, 0.0], "right": [0.6, -0.45, 0.0]},
        "named hand-over areas on the table: centre (x, y, z) in the base frame",
    )
    bins: dict[str, list[float]] = _f(
        {"bin_a": [0.05, 0.8, 0.0], "bin_b": [0.05, -0.8, 0.0], "bin_c": [-0.55, 0.55, 0.0]},
        "part bins the robot picks from: centre (x, y, z) of the bin's opening, base frame",
    )
    parts: dict[str, str] = _f(
        {"base_plate": "bin_a", "red_brick": "bin_a", "blue_brick": "bin_b", "yellow_brick": "bin_b",
         "green_brick": "bin_c", "window": "bin_c", "door": "bin_b", "roof": "bin_a"},
        "part name -> the bin it is kept in",
    )  # fmt: skip
    sequence: list[str] = _f(
        ["base_plate", "red_brick", "blue_brick", "yellow_brick", "green_brick", "window", "door", "roof"],
        "assembly order: the parts the robot fetches, one after the other",
    )
    approach_height_m: float = _f(0.20, "tool tip above a bin or area at the approach pose", lo=0.02, hi=1.0)
    place_height_m: float = _f(0.04, "tool tip above the table (or bin opening) when it grasps or places", lo=0.0,
                               hi=0.5)
    tool_down: bool = _f(True, "grasp and place poses point the tool straight down (-z of the base)")
    poses_rad: dict[str, list[float]] = _f(
        {}, "joint poses that replace the computed ones: '<bin or area>.above' / '<bin or area>.at' -> 6 angles"
    )
    home_pose: str = _f("home", "loop.poses_rad entry the robot starts from and returns to")
    grasp_s: float = _f(1.0, "dwell at a bin to grasp the part", lo=0.0, hi=60.0)
    place_s: float = _f(1.0, "dwell at an area to put the part down", lo=0.0, hi=60.0)
    dialogue: bool = _f(True, "robot-initiated dialogue: predictor warnings, missing parts, hand-over timeouts")
    handover_timeout_s: float = _f(8.0, "holding a part without a target area this long -> 'Where shall I put it?'",
                                   lo=0.5, hi=600.0)
    blocked_prompt_s: float = _f(5.0, "held by safety this long inside a motion -> 'shall I re-plan?'", lo=0.5,
                                 hi=600.0)
    blocked_alpha: float = _f(0.1, "a motion counts as held by safety while alpha is below this", lo=0.0, hi=1.0)
    missing_expires_s: float = _f(120.0, "life of the 'part missing' prompt", lo=1.0, hi=600.0)
    prompt_expires_s: float = _f(20.0, "life of the task's other prompts", lo=1.0, hi=600.0)
    replan_clearance_m: float = _f(0.45, "re-planned paths keep robot and predicted person capsules this far apart",
                                   lo=0.0, hi=3.0)
    replan_step_rad: float = _f(0.02, "a re-planned path is checked at this joint step (largest joint)", lo=0.001,
                                hi=0.5)
    replan_samples: int = _f(96, "random via-point candidates per blocked leg (besides the fixed set)", lo=0,
                             hi=10_000)
    replan_horizon_s: float = _f(1.0, "predicted person: constant velocity for this long, then held", lo=0.0,
                                 hi=10.0)
    replan_max_speed_m_s: float = _f(1.6, "predicted person: speed bound of each body part", lo=0.0, hi=5.0)
    replan_seed: int = _f(0, "seed of the re-planner's random via-points (deterministic plans)", lo=0, hi=2**31 - 1)
    clear_check_s: float = _f(0.5, "while waiting for a blocked path to clear, re-check it this often", lo=0.01,
                              hi=60.0)


@dataclass(frozen=True)
class ExperimentConfig:
    participants: int = _f(12, "simulated participants; each does the task once per mode", lo=1, hi=1000)
    seed: int = _f(0, "seed of the participants' parameters, their choices and the mode order", lo=0, hi=2**31 - 1)
    control_period_s: float = _f(0.01, "control period of the virtual-time runs (also ssm.t_ctrl_s there)",
                                 lo=0.0005, hi=0.05)
    alpha_down: float = _f(0.1, "downtime: the robot has a motion to do but alpha is below this (or it is held)",
                           lo=0.0, hi=1.0)
    missing_probability: float = _f(0.1, "chance that a part is missing from its bin (same draws in both modes)",
                                    lo=0.0, hi=1.0)
    step_s: float = _f(0.05, "period of the non-loop work: operator, dialogue, fusion, task, predictor", lo=0.002,
                       hi=0.5)
    max_run_s: float = _f(900.0, "a run still unfinished after this much virtual time is aborted and marked",
                          lo=10.0, hi=36_000.0)
    jobs: int = _f(2, "worker processes (runs in parallel)", lo=1, hi=64)


@dataclass(frozen=True)
class CellConfig:
    robot: RobotConfig = field(default_factory=RobotConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    ssm: SsmConfig = field(default_factory=SsmConfig)
    capsules: CapsulesConfig = field(default_factory=CapsulesConfig)
    human: HumanConfig = field(default_factory=HumanConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    voice: VoiceConfig = field(default_factory=VoiceConfig)
    gestures: GesturesConfig = field(default_factory=GesturesConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)

    def digest(self) -> str:
        """SHA-256 of the effective configuration (for traces and logs)."""
        text = json.dumps(dataclasses.asdict(self), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()


# ---------------------------------------------------------------------------------- parsing
def load_config(path: str | Path | None = None) -> CellConfig:
    """Parse and validate a ``cellctl.toml``; ``None`` gives the defaults."""
    if path is None:
        return CellConfig()
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(str(path), "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None
    return parse_config(raw)


def parse_config(raw: dict[str, Any]) -> CellConfig:
    """Validate a parsed TOML document into a :class:`CellConfig`."""
    return _build(CellConfig, raw, "")


def _build(cls: type, raw: Any, prefix: str) -> Any:
    if not isinstance(raw, dict):
        raise ConfigError(prefix.rstrip(".") or "<root>", f"expected a table, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        key = f"{prefix}{unknown[0]}"
        raise ConfigError(key, f"unknown key (known: {', '.join(sorted(fields))})")
    values = {}
    for name, value in raw.items():
        key = f"{prefix}{name}"
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = _build(hint, value, key + ".")
        else:
            values[name] = _check(key, value, hint, fields[name].metadata)
    return cls(**values)


def _check(key: str, value: Any, hint: Any, info: typing.Mapping[str, Any]) -> Any:
    value = _coerce(key, value, hint)
    items = value if isinstance(value, list) else list(value.values()) if isinstance(value, dict) else [value]
    if info.get("length") is not None and len(value) != info["length"]:
        raise ConfigError(key, f"expected {info['length']} values, got {len(value)}")
    if info.get("choices") is not None and value not in info["choices"]:
        raise ConfigError(key, f"{value!r} is not one of {', '.join(map(repr, info['choices']))}")
    for item in items:
        if isinstance(item, float) and not math.isfinite(item):
            raise ConfigError(key, f"{item} is not a finite number")
        lo, hi = info.get("lo"), info.get("hi")
        if isinstance(item, (int, float)) and not isinstance(item, bool):
            if lo is not None and item < lo:
                raise ConfigError(key, f"{item} is below the minimum {lo}")
            if hi is not None and item > hi:
                raise ConfigError(key, f"{item} is above the maximum {hi}")
    return value


def _coerce(key: str, value: Any, hint: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(hint) if a is not type(None)]
        return None if value is None else _coerce(key, value, options[0])
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(key, f"expected a list, got {type(value).__name__}")
        (item_hint,) = typing.get_args(hint)
        return [_coerce(f"{key}[{i}]", v, item_hint) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(key, f"expected a table, got {type(value).__name__}")
        _key_hint, item_hint = typing.get_args(hint)
        return {k: _coerce(f"{key}.{k}", v, item_hint) for k, v in value.items()}
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    raise ConfigError(key, f"unsupported type {hint}")
