"""One pass of Algorithm 2: roll a virtual robot along the rest of the path (safety.md §7.3).

From the real state (s_real, q̇_real) the virtual robot integrates in s with the loop's own
safety function (:meth:`cellctl.safety.SafetyScaler.scale`, the same call the loop's tick makes;
its fallback policy included, so an infeasible LP gives the loop's α), advancing virtual time by
``t_sim`` per step::

    α = scale(q(s), q̇_v, q'(s)·ṡ_nom, H(T_virt))
    q̇_v = q'(s)·ṡ_nom·α;   s = min(s + ṡ_nom·α·t_sim, s_end);   T_virt += t_sim

until the path is done, the trigger rule fires (:mod:`cellctl.predictor.trigger`), or the
horizon is reached. The virtual robot sits exactly on the path (no tracking correction) and
follows its command exactly; the acceleration rows are evaluated for ``t_sim``.

Exact skips (``cutoff = true``), each giving the α the scaler would return:

- **free cruise**: at α = 1 (so q̇_v is the nominal velocity, which the planner built within the
  same joint limits), with the latch clear, through cells where :class:`PathTable` proves no
  robot–human pair can bind, every step is α = 1: the LP's rows are all slack at α = 1 and its
  optimum is the cap. Steps are counted, not evaluated. (At the plan's own acceleration limit
  the acceleration rows round to α = 1 − 1e-16 or so; α ≥ 1 − ``CRUISE_TOL`` counts as 1.)
- **free step**: in such a cell off the cruise (recovering from a slowdown) the scaler is called
  with no human parts — the joint rows alone give the same α.
- **certified cruise** (when it pays: with the numpy scaler, not with a compiled one — timed once
  at construction): at α = 1 through cells the table cannot free, a batch of the next K steps
  (K adaptive, up to ``CERT_MAX_STEPS``) is checked in *one* scaler call: the K configurations'
  capsules (exact forward kinematics at each s_k) stacked into one :class:`CapsuleState` whose
  Jacobians are pre-multiplied by each step's q'(s_k) — by the CapsuleState contract the scaler
  then computes exactly each step's SSM rows — with slack joint rows. α = 1 from that call means
  every pair row of every step is slack at α = 1 and none triggers a stop, so each step alone
  gives α = 1; otherwise the steps are evaluated one by one.
- **fixed point**: α = 0 with q̇_v = 0 and an unchanged latch means the next step has exactly the
  same inputs, hence the same output, until the predicted person changes; those steps are
  counted in one go.

One documented approximation, **coarse steps** (``coarse_step_s`` > ``t_sim``; 0 turns it off):
while the SSM row holds the virtual robot below ``coarse_alpha`` (a person in the way: the robot
slows, then creeps up to the protective distance, often for the whole horizon), the pass takes
steps of ``coarse_step_s`` with a second scaler whose acceleration rows use that step (the
reference's recommendation of 10–20 ms for t_sim, applied only there). It returns to ``t_sim``
(same state) as soon as α rises above ``coarse_alpha``, another row limits, the latch sets, or
the predicted person changes within the step. Where the slowdown starts is found at ``t_sim``
(coarse steps begin only below ``coarse_alpha``); the effect on when the rule fires and on T_virt
is measured in the tests and ``benchmarks/predictor.py``.

``cutoff = false`` evaluates every step (the straightforward forecast, kept for validation and
for the benchmark's comparison).

Engines (``predictor.engine``): ``"compiled"`` (the default) runs the straightforward forecast — every
``t_sim`` step, no skips, no coarse steps, so nothing approximated — as one numba loop
(:mod:`cellctl.predictor.compiled`) on the scaler's own compiled kernels, latch and fallback policy;
it gives this module's straightforward numbers (tested) about 15× faster, and faster than the Python
pass with every skip. A pass that records a timeline, a numpy scaler, or a case the loop cannot
reproduce runs the Python pass below, the reference.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from cellctl.kinematics import CapsuleState
from cellctl.predictor.humans import STAMP_S, HumanForecast
from cellctl.predictor.table import PathTable
from cellctl.predictor.trigger import TriggerRule
from cellctl.safety import HumanRules, HumanState, SafetyScaler, SsmParams

STATUSES = ("warn", "deferred", "completed", "horizon")
ENGINES = ("python", "compiled")
_END_EPS_S = 1e-9
CRUISE_TOL = 1e-9  # α within this of 1 counts as 1 (the acceleration rows at the plan's own limit round)
DIP_TOL = 1e-6  # α below 1 − this counts as slowed at all
COARSE_REENTRY_STEPS = 10
ENVELOPE_S = 0.25  # the cutoff covers a moving prediction this long at once
CERT_MAX_STEPS = 32
_NOBODY = HumanState(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), STAMP_S)


@dataclass(frozen=True)
class TimelinePoint:
    """One evaluated step, or a run of ``steps`` identical skipped ones starting at ``t_virt_s``."""

    t_virt_s: float
    s: float
    alpha: float
    limited_by: str
    robot_part: str = ""
    human_part: str = ""
    min_separation_m: float = math.inf
    steps: int = 1
    kind: str = "step"  # "step", "free" (no pair can bind), "cruise" (skipped), "hold" (fixed point), "coarse"


@dataclass(frozen=True)
class Slowdown:
    """Where the virtual robot first slowed below ``slowdown_alpha``, and what limited it."""

    t_virt_s: float
    s: float
    alpha: float
    robot_part: str
    human_part: str
    human: HumanState | None  # the predicted person at that step


@dataclass(frozen=True)
class ForecastResult:
    """The outcome of one pass (times in virtual seconds from the forecast's start)."""

    status: str  # one of STATUSES
    t_rem_s: float  # nominal remaining duration from s0
    t_virt_s: float  # virtual time when the pass ended
    delay_s: float  # T_virt − (s − s0): the loss so far (a lower bound on the final loss)
    threshold_s: float  # the loss the rule needs
    s0: float
    s_final: float
    min_alpha: float
    min_separation_m: float
    slowdown: Slowdown | None
    human_model: str
    steps_evaluated: int
    steps_free: int
    steps_skipped: int
    wall_s: float
    steps_coarse: int = 0  # coarse steps taken (each lasting coarse_step_s)
    steps_certified: int = 0  # steps proven α = 1 by batch certificates
    certificates: int = 0  # batch certificate calls (each one scaler call)
    fired_at_s: float | None = None  # virtual time at which the rule fired
    timeline: tuple[TimelinePoint, ...] = ()
    extra: dict = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """The number of ``t_sim`` steps the pass stands for."""
        return int(round(self.t_virt_s / self.extra.get("t_sim_s", 1.0)))

    @property
    def scaler_calls(self) -> int:
        return self.steps_evaluated + self.steps_free + self.steps_coarse + self.certificates

    @property
    def completed(self) -> bool:
        """The virtual robot reached the end of the path (possibly after the rule fired)."""
        return self.s_final >= self.s0 + self.t_rem_s - _END_EPS_S

    @property
    def slowdown_in_s(self) -> float:
        return self.slowdown.t_virt_s if self.slowdown is not None else math.nan


class Forecaster:
    """The virtual robot: a scaler of its own (latch included) with ``t_sim`` in the acceleration rows."""

    def __init__(self, model, config, solver: str | None = None) -> None:
        p = config.predictor
        params = SsmParams.from_config(config.ssm)
        if p.t_sim_s != params.t_ctrl_s:
            params = dataclasses.replace(params, t_ctrl_s=p.t_sim_s)
        self.model = model
        self.params = params
        self.scaler = SafetyScaler(model, params, HumanRules.from_config(config.human), solver or config.ssm.solver)
        self.rule = TriggerRule.from_config(config)
        self.dt = float(p.t_sim_s)
        self.horizon_s = float(p.horizon_s)
        self.slowdown_alpha = float(p.slowdown_alpha)
        self.grid_step_s = float(p.grid_step_s)
        self.cutoff = bool(p.cutoff)
        self.coarse_alpha = float(p.coarse_alpha)
        self.coarse_dt = float(p.coarse_step_s) if p.coarse_step_s > self.dt else 0.0
        self.cert_scaler = SafetyScaler(model, params, HumanRules.from_config(config.human), "closed_form")
        # The scaler names the reported pair by capsule index; a stacked batch has CERT_MAX_STEPS× the capsules.
        # (Asked of the safety module: accept any capsule count in scale_capsules' report.)
        self.cert_scaler._robot_names = tuple(model.capsule_names) * CERT_MAX_STEPS
        self._cert_kin = model.workspace()
        self.certify = _certificates_pay(model, self.scaler, self._cert_kin)
        self.engine = str(p.engine)
        if self.engine == "compiled":
            _warm_compiled(self.scaler)
        self.coarse_scaler = None
        if self.coarse_dt:
            coarse_params = dataclasses.replace(params, t_ctrl_s=self.coarse_dt)
            self.coarse_scaler = SafetyScaler(model, coarse_params, HumanRules.from_config(config.human),
                                             solver or config.ssm.solver)

    def _run_compiled(self, table: PathTable, s0, qd0_rad_s, human: HumanForecast, run_to_end: bool):
        """The compiled straightforward pass, or ``None`` where it cannot reproduce the Python one."""
        try:
            from cellctl.predictor import compiled as C
        except ImportError:  # numba missing: the Python pass
            return None
        if not C.CompiledPass.available(self.scaler):
            return None
        cp = table.__dict__.get("_compiled_pass")
        if cp is None:
            cp = C.CompiledPass(self.scaler, table)
            table.__dict__["_compiled_pass"] = cp
        s_end = table.s_end
        s0 = min(max(float(s0), 0.0), s_end)
        qd0 = np.asarray(qd0_rad_s, dtype=float).reshape(6)
        t_start = time.perf_counter()
        got = cp.run(s0, qd0, human, self.dt, self.horizon_s, s_end, self.rule, self.slowdown_alpha, DIP_TOL,
                     _END_EPS_S, STAMP_S, run_to_end)
        if got is None:
            return None
        r, _ = got
        self.scaler.reset()  # as the Python pass leaves it: the next pass starts unlatched either way
        t_rem = s_end - s0
        status = ("completed", "horizon", "warn")[int(r[C.R_STATUS])]
        fired_at = float(r[C.R_FIRED]) if status == "warn" else None
        slowdown = self._slowdown(r, C.R_SLOW_T, human) or self._slowdown(r, C.R_DIP_T, human)
        if status == "warn":
            lead = slowdown.t_virt_s if slowdown is not None else fired_at
            status = "warn" if self.rule.lead_ok(lead) else "deferred"
        steps = int(r[C.R_STEPS])
        return ForecastResult(
            status=status, t_rem_s=t_rem, t_virt_s=float(r[C.R_T]), delay_s=float(r[C.R_DELAY]),
            threshold_s=self.rule.loss_threshold_s(t_rem), s0=s0, s_final=float(r[C.R_S]),
            min_alpha=float(r[C.R_MIN_ALPHA]), min_separation_m=float(r[C.R_MIN_SEP]), slowdown=slowdown,
            human_model=human.name, steps_evaluated=steps, steps_free=0, steps_skipped=0,
            wall_s=time.perf_counter() - t_start, fired_at_s=fired_at,
            extra={"table_points": table.points_evaluated, "cutoff": False, "t_sim_s": self.dt, "coarse_step_s": 0.0,
                   "engine": "compiled"},
        )  # fmt: skip

    def _slowdown(self, r: np.ndarray, base: int, human: HumanForecast) -> Slowdown | None:
        """The slowdown (or first dip) the compiled pass recorded at ``r[base:base + 4]`` (t, s, α, pair)."""
        pair = int(r[base + 3])
        if pair == -2:
            return None
        t = float(r[base])
        state = human.at(t)[0]
        robot_part = human_part = ""
        if pair >= 0:
            r_idx, h_idx = divmod(pair, max(state.n_parts, 1))
            robot_part, human_part = self.scaler._robot_part(r_idx), state.part_name(h_idx)
        return Slowdown(t, float(r[base + 1]), float(r[base + 2]), robot_part, human_part, state)

    def table(self, path) -> PathTable:
        """The per-trajectory table (filled lazily as forecasts need it)."""
        return PathTable(path, self.model, self.model.limits, self.params, self.grid_step_s)

    def run(self, table: PathTable, s0: float, qd0_rad_s, human: HumanForecast, *, record: bool = False,
            run_to_end: bool = False, cutoff: bool | None = None, coarse: bool = True,
            engine: str | None = None) -> ForecastResult:
        """One pass from ``(s0, q̇0)``; ``run_to_end`` keeps rolling after the rule fired (for the timeline).

        ``cutoff`` overrides ``predictor.cutoff``; ``coarse = False`` turns the coarse steps off.
        ``engine`` overrides ``predictor.engine``: ``"compiled"`` runs the straightforward forecast (every
        step, no skips, no coarse steps: exact) as one compiled loop (:mod:`cellctl.predictor.compiled`)
        where the scaler's compiled engine allows it and no timeline is recorded, else the Python pass;
        ``"python"`` always the Python pass (with ``cutoff``/``coarse``).
        """
        engine = self.engine if engine is None else engine
        if engine not in ENGINES:
            raise ValueError(f"predictor.engine: unknown engine {engine!r} (one of {', '.join(ENGINES)})")
        if engine == "compiled" and not record:
            result = self._run_compiled(table, s0, qd0_rad_s, human, run_to_end)
            if result is not None:
                return result
        return _Pass(self, table, s0, qd0_rad_s, human, record, run_to_end,
                     self.cutoff if cutoff is None else cutoff, coarse and self.coarse_scaler is not None).run()


class _Pass:
    """The state of one pass (kept out of :class:`Forecaster` so that a pass is re-entrant)."""

    def __init__(self, fc: Forecaster, table: PathTable, s0, qd0, human: HumanForecast, record, run_to_end, cutoff,
                 coarse):
        self.fc, self.table, self.human = fc, table, human
        self.s_end = table.s_end
        self.s0 = min(max(float(s0), 0.0), self.s_end)
        self.qd0 = np.asarray(qd0, dtype=float).reshape(6)
        self.record, self.run_to_end = record, run_to_end
        self.cutoff = cutoff and table.bounded
        self.coarse = coarse
        self.timeline: list[TimelinePoint] = []
        self.t_rem = self.s_end - self.s0
        self.min_alpha = 1.0
        self.min_sep = math.inf
        self.slowdown: Slowdown | None = None
        self.first_dip: Slowdown | None = None
        self.fired_at: float | None = None
        self.n_eval = self.n_free = self.n_skip = self.n_coarse = self.n_cert = self.n_cert_calls = 0
        self.cert_k = 8
        self._env: tuple | None = None
        self.cert_speed = 0.5 * float(fc.model.limits.qd_max_rad_s[0])

    def run(self) -> ForecastResult:
        fc, table, path, rule = self.fc, self.table, self.table.path, self.fc.rule
        dt, s_end, horizon, s0 = fc.dt, self.s_end, fc.horizon_s, self.s0
        scaler = fc.scaler
        scaler.reset()
        t_start = time.perf_counter()
        s, qd, t, delay = s0, self.qd0, 0.0, 0.0
        cruising = qd_stale = coarse_mode = False
        coarse_dt, coarse_scaler = fc.coarse_dt, fc.coarse_scaler
        coarse_after = -math.inf
        status = None
        while True:
            if s >= s_end - _END_EPS_S:
                status = status or "completed"
                break
            if t >= horizon - 1e-12:
                status = status or "horizon"
                break
            human, valid_until = self.human.at(t)
            if coarse_mode:
                step = self._coarse_step(s, qd, t, human, valid_until)
                if step is None:
                    coarse_mode = False
                    coarse_after = t + COARSE_REENTRY_STEPS * dt  # hysteresis: some fine steps before trying again
                else:
                    alpha, qd, s = step
                    t += coarse_dt
                    delay = t - (s - s0)
                    if status is None and rule.fires(t, delay, self.t_rem):
                        status = self._fire(t)
                        if not self.run_to_end:
                            break
                    continue
            if cruising:
                n = self._cruise_steps(s, t, human, valid_until, delay)
                if n > 0:
                    if self.record:
                        self.timeline.append(TimelinePoint(t, s, 1.0, "none", steps=n, kind="cruise"))
                    s, t = min(s + n * dt, s_end), t + n * dt
                    delay = t - (s - s0)
                    self.n_skip += n
                    qd_stale = True
                    if status is None and rule.fires(t, delay, self.t_rem):
                        status = self._fire(t)
                        if not self.run_to_end:
                            break
                    continue
                n = self._certified_steps(s, t, human, valid_until, delay) if self.cutoff and fc.certify else 0
                if n > 0:
                    if self.record:
                        self.timeline.append(TimelinePoint(t, s, 1.0, "none", steps=n, kind="certified"))
                    s, t = min(s + n * dt, s_end), t + n * dt
                    delay = t - (s - s0)
                    self.n_cert += n
                    qd_stale = True
                    if status is None and rule.fires(t, delay, self.t_rem):
                        status = self._fire(t)
                        if not self.run_to_end:
                            break
                    continue
            if qd_stale:  # the cruise ended: q̇_v is the nominal velocity of the previous step
                prev = path.at(max(s - dt, 0.0))
                qd, qd_stale = prev.dq_ds * prev.s_dot_nom, False
            point = path.at(s)
            d = point.dq_ds * point.s_dot_nom
            if self.cutoff:
                env_state, inflate = self._envelope(t, human)
                free = table.is_free(env_state, table.cell_of(s), inflate)
            else:
                free = False
            latched_before = scaler.latched
            res = scaler.scale(point.q_rad, qd, d, _NOBODY if free else human, STAMP_S)
            if free:
                self.n_free += 1
                if scaler.latched:  # every pair has v_lim ≥ resume margin: the full call releases the latch
                    scaler.reset()
            else:
                self.n_eval += 1
            alpha = res.alpha
            self._note(t, s, alpha, res, human, free)
            at_rest = not qd.any()
            qd = alpha * d
            s_next = min(s + point.s_dot_nom * alpha * dt, s_end)
            fixed = self.cutoff and alpha == 0.0 and at_rest and scaler.latched == latched_before
            s, t = s_next, t + dt
            delay = t - (s - s0)
            cruising = self.cutoff and alpha >= 1.0 - CRUISE_TOL and not scaler.latched
            if (self.coarse and not free and alpha < fc.coarse_alpha and res.limited_by == "ssm" and not scaler.latched
                    and t + coarse_dt <= valid_until and t >= coarse_after):
                coarse_mode = True
                coarse_scaler.reset()
            if status is None and rule.fires(t, delay, self.t_rem):
                status = self._fire(t)
                if not self.run_to_end:
                    break
            if fixed:  # identical inputs next step: count the held steps until something changes
                n = self._held_steps(t, valid_until, delay, status is None)
                if n > 0:
                    if self.record:
                        self.timeline.append(TimelinePoint(t, s, 0.0, res.limited_by, res.robot_part, res.human_part,
                                                           res.min_separation_m, steps=n, kind="hold"))
                    t += n * dt
                    delay = t - (s - s0)
                    self.n_skip += n
                    if status is None and rule.fires(t, delay, self.t_rem):
                        status = self._fire(t)
                        if not self.run_to_end:
                            break
        wall = time.perf_counter() - t_start
        return ForecastResult(
            status=status, t_rem_s=self.t_rem, t_virt_s=t, delay_s=delay,
            threshold_s=rule.loss_threshold_s(self.t_rem), s0=s0, s_final=s, min_alpha=self.min_alpha,
            min_separation_m=self.min_sep, slowdown=self.slowdown or self.first_dip, human_model=self.human.name,
            steps_evaluated=self.n_eval, steps_free=self.n_free, steps_skipped=self.n_skip, wall_s=wall,
            steps_coarse=self.n_coarse, steps_certified=self.n_cert, certificates=self.n_cert_calls,
            fired_at_s=self.fired_at, timeline=tuple(self.timeline),
            extra={"table_points": table.points_evaluated, "cutoff": self.cutoff, "t_sim_s": dt,
                   "coarse_step_s": fc.coarse_dt if self.coarse else 0.0},
        )  # fmt: skip

    # ------------------------------------------------------------------------------ helpers
    def _coarse_step(self, s: float, qd: np.ndarray, t: float, human: HumanState, valid_until: float):
        """One coarse step ``(α, q̇, s)``, or None to return to t_sim (nothing applied)."""
        fc = self.fc
        if t + fc.coarse_dt > valid_until:
            return None
        point = self.table.path.at(s)
        d = point.dq_ds * point.s_dot_nom
        res = fc.coarse_scaler.scale(point.q_rad, qd, d, human, STAMP_S)
        alpha = res.alpha
        if res.limited_by != "ssm" or alpha >= fc.coarse_alpha or fc.coarse_scaler.latched or alpha <= 0.0:
            return None
        self.n_coarse += 1
        self._note(t, s, alpha, res, human, False, kind="coarse")
        return alpha, alpha * d, min(s + point.s_dot_nom * alpha * fc.coarse_dt, self.s_end)

    def _cruise_steps(self, s: float, t: float, human: HumanState, valid_until: float, delay: float) -> int:
        """Steps k = 0.. at α = 1 whose s_k = s + k·dt lie in cells free for the person's envelope."""
        table, dt = self.table, self.fc.dt
        envelope, valid_until, inflate = self.human.envelope(t, ENVELOPE_S)
        c = table.cell_of(s)
        if not table.is_free(envelope, c, inflate):
            return 0
        reach_s = (valid_until - t) + dt if math.isfinite(valid_until) else self.s_end - s
        c_stop = table.free_run_end(c, envelope, int(reach_s / table.h) + 2, inflate)
        s_stop = math.inf if c_stop >= table.n_cells else c_stop * table.h
        n = _count_below(s, s_stop, dt)
        n = min(n, _count_below(t, valid_until, dt), _count_below(t, self.fc.horizon_s, dt),
                _count_below(s, self.s_end - _END_EPS_S, dt))
        if self.fired_at is None:  # stop the run where the rule would fire (elapsed check)
            n = min(n, self.fc.rule.steps_to_fire(t, delay, self.t_rem, dt, 1.0))
        return max(n, 0)

    def _certified_steps(self, s: float, t: float, human: HumanState, valid_until: float, delay: float) -> int:
        """Steps k = 0..K−1 at α = 1 proven by one batch call of the scaler (0 if not proven)."""
        if human.n_parts == 0:
            return 0
        fc, dt = self.fc, self.fc.dt
        k = min(self.cert_k, _count_below(t, valid_until, dt), _count_below(t, fc.horizon_s, dt),
                _count_below(s, self.s_end - _END_EPS_S, dt))
        if self.fired_at is None:
            k = min(k, fc.rule.steps_to_fire(t, delay, self.t_rem, dt, 1.0))
        if k < 2:
            return 0
        path, kin = self.table.path, fc._cert_kin
        a, b, jv, jw = [], [], [], []
        for i in range(k):
            point = path.at(s + i * dt)
            caps = kin.capsule_state(point.q_rad)
            d = point.dq_ds * point.s_dot_nom
            a.append(caps.a_m)
            b.append(caps.b_m)
            jv.append(caps.jv @ (d / self.cert_speed))
            jw.append(caps.jw @ (d / self.cert_speed))
        stacked = CapsuleState(np.concatenate(a), np.concatenate(b), np.tile(self.table.radius_m, k),
                               _first_column(np.concatenate(jv)), _first_column(np.concatenate(jw)))
        unit = np.zeros(6)
        unit[0] = self.cert_speed  # slack joint rows: half the joint's speed limit, no acceleration
        fc.cert_scaler.reset()
        res = fc.cert_scaler.scale_capsules(stacked, unit, unit, human, STAMP_S)
        self.n_cert_calls += 1
        if res.alpha >= 1.0 - CRUISE_TOL and not res.protective_stop:
            self.cert_k = min(2 * self.cert_k, CERT_MAX_STEPS)
            return k
        self.cert_k = max(1, self.cert_k // 4)
        return 0

    def _envelope(self, t: float, human: HumanState) -> tuple[HumanState, float]:
        """The envelope state and inflation for the free test of one step (cached over the window)."""
        cached = self._env
        if cached is not None and cached[0] <= t < cached[1]:
            return cached[2], cached[3]
        state, until, inflate = self.human.envelope(t, ENVELOPE_S)
        self._env = (t, until, state, inflate)
        return state, inflate

    def _held_steps(self, t: float, valid_until: float, delay: float, armed: bool) -> int:
        dt = self.fc.dt
        n = min(_count_below(t, valid_until, dt), _count_below(t, self.fc.horizon_s, dt))
        if armed:
            n = min(n, self.fc.rule.steps_to_fire(t, delay, self.t_rem, dt, 0.0))
        return max(n, 0)

    def _note(self, t: float, s: float, alpha: float, res, human: HumanState, free: bool, kind: str = "") -> None:
        if alpha < self.min_alpha:
            self.min_alpha = alpha
        sep = res.min_separation_m
        if sep < self.min_sep:
            self.min_sep = sep
        if self.record:
            self.timeline.append(TimelinePoint(t, s, alpha, res.limited_by, res.robot_part, res.human_part, sep,
                                               kind=kind or ("free" if free else "step")))
        if self.slowdown is None and alpha < 1.0 - DIP_TOL:
            dip = Slowdown(t, s, alpha, res.robot_part, res.human_part, human)
            if self.first_dip is None:
                self.first_dip = dip
            if alpha < self.fc.slowdown_alpha and res.limited_by in ("ssm", "protective_stop"):
                self.slowdown = dip

    def _fire(self, t: float) -> str:
        self.fired_at = t
        slowdown = self.slowdown or self.first_dip
        lead = slowdown.t_virt_s if slowdown is not None else t
        return "warn" if self.fc.rule.lead_ok(lead) else "deferred"


def _warm_compiled(scaler: SafetyScaler) -> None:
    """Load the compiled forecast loop now (not in the first forecast); nothing if it cannot run."""
    try:
        from cellctl.predictor import compiled
    except ImportError:
        return
    if compiled.CompiledPass.available(scaler):
        compiled.warm_up(scaler._k_model)


def _certificates_pay(model, scaler: SafetyScaler, kin) -> bool:
    """Whether a batch certificate (forward kinematics per step, one scaler call per batch) is cheaper
    than one scaler call per step: it is with the numpy scaler, not with a compiled one whose call
    costs about one forward-kinematics evaluation. Timed once (a few ms); both choices are exact."""
    q = np.array([0.3, -1.2, 1.5, -1.6, -1.57, 0.0])
    d = np.full(6, 0.1)
    far = HumanState.capsules({"torso": ([2.5, 2.5, 0.0], [2.5, 2.5, 1.0], 0.2)}, STAMP_S)
    scaler.scale(q, d, d, far, STAMP_S)  # warm (a compiled engine compiles or loads here)
    kin.capsule_state(q)

    def best(fn) -> float:
        out = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for _ in range(10):
                fn()
            out = min(out, time.perf_counter() - t0)
        return out

    fk = best(lambda: kin.capsule_state(q))
    call = best(lambda: scaler.scale(q, d, d, far, STAMP_S))
    scaler.reset()
    return 2.0 * fk < call


def _first_column(v: np.ndarray) -> np.ndarray:
    """(n, 3) velocities as (n, 3, 6) Jacobians whose product with e_0 gives them back."""
    out = np.zeros((v.shape[0], 3, 6))
    out[:, :, 0] = v
    return out


def _count_below(x0: float, limit: float, dt: float) -> int:
    """How many of x0, x0 + dt, x0 + 2·dt, ... are below ``limit``."""
    if not limit > x0:
        return 0
    if math.isinf(limit):
        return 1 << 62
    n = math.ceil((limit - x0) / dt)
    while n > 0 and x0 + (n - 1) * dt >= limit:  # rounding
        n -= 1
    while x0 + n * dt < limit:
        n += 1
    return n


__all__ = ["STATUSES", "ForecastResult", "Forecaster", "Slowdown", "TimelinePoint"]
