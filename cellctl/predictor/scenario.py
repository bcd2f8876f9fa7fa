"""Scenario files for ``cellctl predict``: a path and a person, in JSON or TOML.

    name = "operator steps into the sweep"
    [path]
    waypoints_rad = [[2.54, -1.2, 1.9, -2.27, -1.57, 0.0], [3.74, -1.2, 1.9, -2.27, -1.57, 0.0]]
    s = 0.0                      # optional: where the robot is on the path (nominal seconds)
    qd_rad_s = [0, 0, 0, 0, 0, 0]  # optional: its joint velocity (default: at rest at s = 0, else nominal)

    [person]                     # one of three kinds:
    parts = [                    # 1. scripted: capsules now, each with a velocity (default 0) ...
      {name = "torso", a_m = [1.3, 0.0, -0.4], b_m = [1.3, 0.0, 0.5], radius_m = 0.2, velocity_m_s = [-0.5, 0, 0]},
    ]
    move_s = 1.0                 # ... moving for this long, then standing (what --actual replays)
    # samples = [{t_s = 0.0, parts = [...]}, ...]   2. recorded: held samples; at_s = when the forecast starts
    # scene = "demo"  at_s = 8.0                    3. the simulated operator's scene at at_s

    [config.predictor]           # optional: any cellctl.toml sections, over the --config file
    human_model = "constant_velocity"

Units are SI, frames the robot base. A person's time ``t`` is relative to the forecast's start.
Malformed files raise :class:`ScenarioError` naming the key.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.safety import HumanState


class ScenarioError(ValueError):
    """A scenario file is missing, unreadable or malformed; the message names the key."""


# ---------------------------------------------------------------------------------- people
def _parts(raw: Any, key: str) -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if not isinstance(raw, list) or not raw:
        raise ScenarioError(f"{key}: expected a non-empty list of parts")
    names, a, b, r, v = [], [], [], [], []
    for i, part in enumerate(raw):
        k = f"{key}[{i}]"
        if not isinstance(part, dict):
            raise ScenarioError(f"{k}: expected a table with a_m, b_m, radius_m")
        unknown = set(part) - {"name", "a_m", "b_m", "radius_m", "velocity_m_s"}
        if unknown:
            raise ScenarioError(f"{k}.{sorted(unknown)[0]}: unknown key "
                                "(known: name, a_m, b_m, radius_m, velocity_m_s)")
        names.append(str(part.get("name", f"part{i}")))
        a.append(_vec(part.get("a_m"), f"{k}.a_m"))
        b.append(_vec(part.get("b_m", part.get("a_m")), f"{k}.b_m"))
        v.append(_vec(part.get("velocity_m_s", [0.0, 0.0, 0.0]), f"{k}.velocity_m_s"))
        radius = part.get("radius_m", 0.1)
        if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not 0.0 <= radius < 5.0:
            raise ScenarioError(f"{k}.radius_m: expected a radius in [0, 5) m, got {radius!r}")
        r.append(float(radius))
    return tuple(names), np.array(a), np.array(b), np.array(r), np.array(v)


def _vec(raw: Any, key: str, n: int = 3) -> np.ndarray:
    if not isinstance(raw, list) or len(raw) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                             for x in raw):
        raise ScenarioError(f"{key}: expected {n} numbers, got {raw!r}")
    arr = np.array(raw, dtype=float)
    if not np.isfinite(arr).all():
        raise ScenarioError(f"{key}: values must be finite")
    return arr


def _number(raw: Any, key: str, default: float, lo: float = -math.inf) -> float:
    if raw is None:
        return default
    if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw) or raw < lo:
        raise ScenarioError(f"{key}: expected a number >= {lo}, got {raw!r}")
    return float(raw)


@dataclass(frozen=True)
class ScriptedPerson:
    """Capsules at t = 0 translating with their velocities for ``move_s``, then standing."""

    names: tuple[str, ...]
    a_m: np.ndarray
    b_m: np.ndarray
    radius_m: np.ndarray
    velocity_m_s: np.ndarray
    move_s: float = 0.0
    kind: str = "scripted"

    def state_at(self, t_s: float, stamp_s: float = 0.0) -> HumanState:
        moving = 0.0 <= t_s < self.move_s
        shift = self.velocity_m_s * min(max(t_s, 0.0), self.move_s)
        v = self.velocity_m_s if moving else np.zeros_like(self.velocity_m_s)
        return HumanState(self.a_m + shift, self.b_m + shift, self.radius_m, stamp_s, v, self.names)


@dataclass(frozen=True)
class RecordedPerson:
    """Recorded samples, held (zero-order) between them; t = 0 is ``at_s`` of the recording."""

    times_s: np.ndarray
    names: tuple[str, ...]
    a_m: np.ndarray  # (N, K, 3)
    b_m: np.ndarray
    radius_m: np.ndarray  # (K,)
    velocity_m_s: np.ndarray  # (N, K, 3): given, or finite differences of the samples
    at_s: float = 0.0
    kind: str = "recorded"

    def state_at(self, t_s: float, stamp_s: float = 0.0) -> HumanState:
        i = max(0, int(np.searchsorted(self.times_s, self.at_s + t_s, side="right")) - 1)
        return HumanState(self.a_m[i], self.b_m[i], self.radius_m, stamp_s, self.velocity_m_s[i], self.names)


@dataclass(frozen=True)
class ScenePerson:
    """The simulated operator (``sim_backend.operator``) of a named scene, from ``at_s`` on."""

    scene: str
    at_s: float = 0.0
    kind: str = "scene"

    def state_at(self, t_s: float, stamp_s: float = 0.0) -> HumanState:
        sample = _operator(self.scene).sample(self.at_s + t_s)
        return HumanState(sample.a_m, sample.b_m, sample.radius_m, stamp_s, sample.velocity_m_s, sample.names)


_OPERATORS: dict[str, Any] = {}


def _operator(scene: str):
    if scene not in _OPERATORS:
        from sim_backend.operator import make_scene  # the user picked the simulated operator by name

        _OPERATORS[scene] = make_scene(scene)
    return _OPERATORS[scene]


def _person(raw: Any) -> ScriptedPerson | RecordedPerson | ScenePerson:
    if not isinstance(raw, dict):
        raise ScenarioError("person: expected a table with parts, samples or scene")
    kinds = [k for k in ("parts", "samples", "scene") if k in raw]
    if len(kinds) != 1:
        raise ScenarioError("person: give exactly one of parts (scripted), samples (recorded) or scene")
    known = {"parts": {"parts", "move_s"}, "samples": {"samples", "at_s"}, "scene": {"scene", "at_s"}}[kinds[0]]
    unknown = set(raw) - known
    if unknown:
        raise ScenarioError(f"person.{sorted(unknown)[0]}: unknown key (known: {', '.join(sorted(known))})")
    if kinds[0] == "parts":
        names, a, b, r, v = _parts(raw["parts"], "person.parts")
        return ScriptedPerson(names, a, b, r, v, _number(raw.get("move_s"), "person.move_s", 0.0, 0.0))
    if kinds[0] == "scene":
        if not isinstance(raw["scene"], str):
            raise ScenarioError(f"person.scene: expected a scene name, got {raw['scene']!r}")
        from sim_backend.operator import SCENES

        if raw["scene"] not in SCENES:
            raise ScenarioError(f"person.scene: unknown scene {raw['scene']!r} (known: {', '.join(sorted(SCENES))})")
        return ScenePerson(raw["scene"], _number(raw.get("at_s"), "person.at_s", 0.0, 0.0))
    samples = raw["samples"]
    if not isinstance(samples, list) or not samples:
        raise ScenarioError("person.samples: expected a non-empty list of {t_s, parts}")
    times, a_all, b_all, v_all, given = [], [], [], [], []
    names = radius = None
    for i, sample in enumerate(samples):
        if not isinstance(sample, dict) or "parts" not in sample:
            raise ScenarioError(f"person.samples[{i}]: expected a table with t_s and parts")
        n, a, b, r, v = _parts(sample["parts"], f"person.samples[{i}].parts")
        if names is not None and (n != names or r.shape != radius.shape):
            raise ScenarioError(f"person.samples[{i}]: the parts must be the same in every sample")
        names, radius = n, r
        times.append(_number(sample.get("t_s"), f"person.samples[{i}].t_s", math.nan))
        if times[-1] != times[-1] or (i and times[-1] <= times[-2]):
            raise ScenarioError(f"person.samples[{i}].t_s: times must be given and increase")
        a_all.append(a)
        b_all.append(b)
        v_all.append(v)
        given.append(all("velocity_m_s" in p for p in sample["parts"]))
    a_arr, b_arr, v_arr = np.array(a_all), np.array(b_all), np.array(v_all)
    t_arr = np.array(times)
    for i in range(len(times)):
        if not given[i] and len(times) > 1:
            j0, j1 = (i - 1, i) if i > 0 else (0, 1)
            dt = t_arr[j1] - t_arr[j0]
            v_arr[i] = 0.5 * ((a_arr[j1] - a_arr[j0]) + (b_arr[j1] - b_arr[j0])) / dt
    return RecordedPerson(t_arr, names, a_arr, b_arr, radius, v_arr, _number(raw.get("at_s"), "person.at_s", t_arr[0]))


# ---------------------------------------------------------------------------------- scenario
@dataclass(frozen=True)
class Scenario:
    name: str
    waypoints_rad: np.ndarray  # (M, 6)
    s: float
    qd_rad_s: np.ndarray | None
    person: ScriptedPerson | RecordedPerson | ScenePerson
    config: dict = field(default_factory=dict)  # partial cellctl.toml


def parse_scenario(raw: Any, name: str = "scenario") -> Scenario:
    if not isinstance(raw, dict):
        raise ScenarioError("<root>: expected a table")
    unknown = set(raw) - {"name", "description", "path", "person", "config"}
    if unknown:
        raise ScenarioError(f"{sorted(unknown)[0]}: unknown key (known: name, description, path, person, config)")
    path = raw.get("path")
    if not isinstance(path, dict) or "waypoints_rad" not in path:
        raise ScenarioError("path.waypoints_rad: missing (a list of 6-joint waypoints)")
    unknown = set(path) - {"waypoints_rad", "s", "qd_rad_s"}
    if unknown:
        raise ScenarioError(f"path.{sorted(unknown)[0]}: unknown key (known: waypoints_rad, s, qd_rad_s)")
    wps = path["waypoints_rad"]
    if not isinstance(wps, list) or len(wps) < 2:
        raise ScenarioError("path.waypoints_rad: expected at least two waypoints")
    waypoints = np.array([_vec(w, f"path.waypoints_rad[{i}]", 6) for i, w in enumerate(wps)])
    qd = _vec(path["qd_rad_s"], "path.qd_rad_s", 6) if "qd_rad_s" in path else None
    config = raw.get("config", {})
    if not isinstance(config, dict):
        raise ScenarioError("config: expected a table of cellctl.toml sections")
    if "person" not in raw:
        raise ScenarioError("person: missing (parts, samples or scene)")
    return Scenario(str(raw.get("name", name)), waypoints, _number(path.get("s"), "path.s", 0.0, 0.0), qd,
                    _person(raw["person"]), config)


def load_scenario(path: str | Path) -> Scenario:
    """Read a ``.json`` or ``.toml`` scenario file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read ({exc.strerror or exc})") from None
    try:
        raw = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        kind = "JSON" if path.suffix.lower() == ".json" else "TOML"
        raise ScenarioError(f"{path}: not valid {kind}: {exc}") from None
    return parse_scenario(raw, path.stem)


def merge_config(base: dict, override: dict) -> dict:
    """``base`` with ``override``'s tables merged in, recursively (values of ``override`` win)."""
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_config(out[key], value)
        else:
            out[key] = value
    return out


# ---------------------------------------------------------------------------------- replay
class PersonSource:
    """A scenario's person as a human-tracking source in the loop's clock (like ``OperatorSource``).

    The script starts at the first poll and is sampled at ``rate_hz``, each sample stamped with
    the time it was taken and held until the next.
    """

    name = "scenario"

    def __init__(self, person, rate_hz: float = 50.0) -> None:
        self.person = person
        self.period_s = 1.0 / rate_hz
        self._t0: float | None = None
        self._next_s = -math.inf
        self._latest: HumanState | None = None
        self.updates = 0

    def poll(self, now_s: float) -> HumanState:
        if self._t0 is None:
            self._t0 = now_s
        if now_s >= self._next_s - 1e-12:
            self._latest = self.person.state_at(now_s - self._t0, stamp_s=now_s)
            self.updates += 1
            following = self._next_s + self.period_s
            self._next_s = following if following > now_s else now_s + self.period_s
        return self._latest

    def stats(self) -> dict:
        return {"updates": self.updates}

    def close(self) -> None:
        return None


__all__ = ["PersonSource", "RecordedPerson", "Scenario", "ScenarioError", "ScenePerson", "ScriptedPerson",
           "load_scenario", "merge_config", "parse_scenario"]
