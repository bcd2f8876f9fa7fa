"""The experiment's outputs: per-run CSV, the paper's tables, plots, and a report next to the paper."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.experiment.cell import MODES, RunResult
from cellctl.experiment.stats import Anova, Paired, anova_markdown, anova_oneway, paired

#: reference/safety.md §7.7
PAPER = {
    "exec_time_s": {"baseline": 195.92, "proposed": 150.17, "f": 17.065, "p": 0.00044},
    "downtime_s": {"baseline": 69.92, "proposed": 34.5, "f": 10.164, "p": 0.00425},
}
MEASURES = {"exec_time_s": "Execution time", "downtime_s": "Robot downtime"}
FILES = ("runs.csv", "participants.csv", "plans.csv", "tables.md", "execution_time.png", "downtime.png",
         "report.md", "experiment.json")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Analysis:
    anova: dict[str, Anova]
    paired: dict[str, Paired]
    by_mode: dict[str, dict[str, list[float]]]  # measure -> mode -> values (participant order)
    complete: list[int]  # participants with both runs complete


def analyse(results: list[RunResult]) -> Analysis:
    runs = {(r.participant, r.mode): r for r in results}
    participants = sorted({r.participant for r in results})
    complete = [p for p in participants if all(runs.get((p, m)) and runs[(p, m)].completed for m in MODES)]
    by_mode = {k: {m: [getattr(runs[(p, m)], k) for p in complete] for m in MODES} for k in MEASURES}
    anovas, pairs = {}, {}
    if len(complete) >= 2:
        for key in MEASURES:
            anovas[key] = anova_oneway({m: by_mode[key][m] for m in MODES})
            pairs[key] = paired(by_mode[key]["baseline"], by_mode[key]["proposed"])
    return Analysis(anovas, pairs, by_mode, complete)


# ------------------------------------------------------------------------------ files
def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    if not rows:
        path.write_text("")
        return
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def write_outputs(out: Path, plan, results: list[RunResult], wall_s: float, jobs: int, command: str) -> Analysis:
    out.mkdir(parents=True, exist_ok=True)
    analysis = analyse(results)
    write_csv(out / "runs.csv", [r.as_row() for r in results])
    write_csv(out / "participants.csv", [p.as_row() for p in plan.params])
    write_csv(out / "plans.csv", [{"participant": pp.participant, **dataclasses.asdict(s)}
                                  for pp, steps in zip(plan.params, plan.plans, strict=True) for s in steps])
    tables = ["# The paper's tables, from this run", ""]
    for key, title in MEASURES.items():
        if key in analysis.anova:
            tables.append(anova_markdown(title, analysis.anova[key]))
    (out / "tables.md").write_text("\n".join(tables) + "\n")
    for key, name in (("exec_time_s", "execution_time.png"), ("downtime_s", "downtime.png")):
        plot(out / name, MEASURES[key], analysis.by_mode[key], PAPER[key])
    meta = experiment_meta(plan, results, wall_s, jobs, command)
    (out / "experiment.json").write_text(json.dumps(meta, indent=2, default=_json_default) + "\n")
    (out / "report.md").write_text(report_text(plan, results, analysis, meta))
    return analysis


def plot(path: Path, title: str, values: dict[str, list[float]], paper: dict[str, float]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.2, 4.2), dpi=110)
    data = [values[m] for m in MODES]
    if all(data):
        ax.boxplot(data, tick_labels=list(MODES), widths=0.45, showmeans=True)
        jitter = np.linspace(-0.06, 0.06, len(data[0])) if len(data[0]) > 1 else np.zeros(1)
        for k, (a, b) in enumerate(zip(*data, strict=True)):  # one line per participant
            ax.plot([1 + jitter[k], 2 + jitter[k]], [a, b], color="0.7", lw=0.8, zorder=1)
        for i, d in enumerate(data, start=1):
            ax.scatter(i + jitter, d, s=14, zorder=3)
    ax.scatter([1, 2], [paper["baseline"], paper["proposed"]], marker="D", color="crimson", zorder=4,
               label="paper (mean)")  # fmt: skip
    ax.set_xticks([1, 2], list(MODES))
    ax.set_ylabel(f"{title} (s)")
    ax.set_title(f"{title} per mode (simulation, n = {len(data[0])})", fontsize=10)
    ax.set_xlabel("box: quartiles, orange line: median, green triangle: mean", fontsize=7)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def experiment_meta(plan, results: list[RunResult], wall_s: float, jobs: int, command: str) -> dict[str, Any]:
    import cellctl
    from sim_backend.participant import Distributions

    versions = {"python": platform.python_version(), "numpy": np.__version__}
    try:
        import torch

        versions["torch"] = torch.__version__
    except ImportError:  # pragma: no cover
        pass
    cfg = plan.config
    return {
        "command": command,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cellctl": getattr(cellctl, "__version__", "dev"),
        "versions": versions,
        "machine": {"cpus": _cpus(), "platform": platform.platform()},
        "seed": plan.seed,
        "participants": plan.participants,
        "runs": [{"participant": s.participant, "mode": s.mode, "order": s.order} for s in plan.runs],
        "jobs": jobs,
        "wall_s": wall_s,
        "virtual_s": sum(r.virtual_s for r in results),
        "ticks": sum(r.ticks for r in results),
        "control_period_s": cfg.experiment.control_period_s,
        "alpha_down": cfg.experiment.alpha_down,
        "missing_probability": cfg.experiment.missing_probability,
        "config_digest": cfg.digest(),
        "config": dataclasses.asdict(cfg),
        "distributions": dataclasses.asdict(Distributions()),
        "failed_runs": [{"participant": r.participant, "mode": r.mode, "error": r.error} for r in results
                        if not r.completed],  # fmt: skip
        "predictor": {f"{r.participant}-{r.mode}": r.extra.get("predictor") for r in results if r.mode == "proposed"},
    }


def _cpus() -> int:
    import os

    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        return os.cpu_count() or 1


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


# ------------------------------------------------------------------------------ the report
def _pct(a: float, b: float) -> str:
    return f"{100.0 * (b - a) / a:+.0f} %" if a else "n/a"


def _fmt_p(p: float) -> str:
    return f"{p:.5f}" if p >= 1e-5 else f"{p:.1e}"


def report_text(plan, results: list[RunResult], a: Analysis, meta: dict[str, Any]) -> str:
    cfg = plan.config
    n_parts = len(cfg.task.sequence)
    lines = [
        "# cellctl experiment: safety-only baseline vs. predictor + dialogue (simulation)", "",
        f"{plan.participants} simulated participants, each doing the {n_parts}-part assembly once per mode in a "
        f"seeded random order; seed {plan.seed}; control period {1e3 * cfg.experiment.control_period_s:g} ms in "
        f"virtual time; {meta['ticks']:,} control ticks ({meta['virtual_s']:.0f} s of robot time) in "
        f"{meta['wall_s']:.0f} s of wall time with {meta['jobs']} worker(s) on {meta['machine']['cpus']} CPU(s). "
        f"Configuration digest `{meta['config_digest'][:16]}`.", "",
    ]  # fmt: skip
    failed = [r for r in results if not r.completed]
    if failed:
        lines += [f"**{len(failed)} run(s) did not finish** and are left out of the statistics: "
                  + "; ".join(f"participant {r.participant} {r.mode}: {r.error}" for r in failed), ""]
    if not a.anova:
        lines += ["Too few complete participants for the statistics.", ""]
        return "\n".join(lines)
    lines += ["## Results next to the paper", "",
              "| Measure | paper baseline | paper proposed | paper change | here baseline | here proposed "
              "| here change |",
              "|---|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for key, title in MEASURES.items():
        pb, pp = PAPER[key]["baseline"], PAPER[key]["proposed"]
        hb, hp = (float(np.mean(a.by_mode[key][m])) for m in MODES)
        lines.append(f"| {title} (mean, s) | {pb:.2f} | {pp:.2f} | {_pct(pb, pp)} | {hb:.1f} | {hp:.1f} | "
                     f"{_pct(hb, hp)} |")  # fmt: skip
    for key, title in MEASURES.items():
        r = a.anova[key]
        lines.append(f"| {title}: single-factor ANOVA | F = {PAPER[key]['f']}, p = {PAPER[key]['p']} | | | "
                     f"F = {r.f:.3f}, p = {_fmt_p(r.p_value)} (F crit {r.f_crit:.3f}) | | |")  # fmt: skip
    lines += ["", "The paper's tables, computed the same way, are in `tables.md`; `execution_time.png` and "
              "`downtime.png` show every participant (grey lines pair a participant's two runs, red diamonds "
              "are the paper's means).", ""]  # fmt: skip
    lines += ["## Paired view", "",
              "Each participant did both modes, so the per-participant difference (proposed − baseline) is the "
              "sharper comparison (the paper reports the one-way ANOVA; both are given here).", "",
              "| Measure | mean difference (s) | sd (s) | paired t | p | participants better / worse |",
              "|---|---:|---:|---:|---:|---:|"]  # fmt: skip
    for key, title in MEASURES.items():
        pr = a.paired[key]
        lines.append(f"| {title} | {pr.mean_diff:+.1f} | {pr.sd_diff:.1f} | {pr.t:.2f} | {_fmt_p(pr.p_value)} | "
                     f"{pr.improved} / {pr.worse} |")  # fmt: skip
    lines += ["", *_where_not(plan, results, a), "", *_mechanics(results), "", *_assumptions(cfg), "",
              *_definitions(cfg), "", *_limits(), ""]
    return "\n".join(lines)


def _where_not(plan, results: list[RunResult], a: Analysis) -> list[str]:
    runs = {(r.participant, r.mode): r for r in results}
    lines = ["## Where the proposed mode did not help", ""]
    worse = []
    for p in a.complete:
        b, q = runs[(p, "baseline")], runs[(p, "proposed")]
        d_exec, d_down = q.exec_time_s - b.exec_time_s, q.downtime_s - b.downtime_s
        if d_exec >= 0 or d_down >= 0:
            worse.append((p, d_exec, d_down))
    if not worse:
        lines.append("Every participant finished sooner and with less robot downtime in the proposed mode.")
    else:
        lines += ["| participant | Δ execution (s) | Δ downtime (s) | comply p | glance interval (s) | reaction (s) | "
                  "intrude p | warnings | made room (proposed) |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for p, d_exec, d_down in worse:
            pp, q = plan.params[p], runs[(p, "proposed")]
            lines.append(f"| {p} | {d_exec:+.1f} | {d_down:+.1f} | {pp.comply_probability:.2f} | "
                         f"{pp.glance_interval_s:.1f} | {pp.reaction_median_s:.2f} | {pp.intrude_probability:.2f} | "
                         f"{q.warnings} | {q.made_room} |")  # fmt: skip
    lines += ["", "How the benefit (baseline − proposed downtime) varies with each person's parameters "
              f"(Pearson r over {len(a.complete)} participants; exploratory, not a test):", ""]
    gains = np.array([runs[(p, "baseline")].downtime_s - runs[(p, "proposed")].downtime_s for p in a.complete])
    exec_gains = np.array([runs[(p, "baseline")].exec_time_s - runs[(p, "proposed")].exec_time_s for p in a.complete])
    lines += ["| parameter | r with downtime gain | r with execution-time gain |", "|---|---:|---:|"]
    strongest = ("", 0.0)
    for name in ("comply_probability", "glance_interval_s", "reaction_median_s", "intrude_probability",
                 "walk_speed_m_s", "assembly_median_s", "forget_probability", "point_probability"):  # fmt: skip
        x = np.array([getattr(plan.params[p], name) for p in a.complete])
        r = _r(x, gains)
        lines.append(f"| {name} | {r:+.2f} | {_r(x, exec_gains):+.2f} |")
        if math.isfinite(r) and abs(r) > abs(strongest[1]):
            strongest = (name, r)
    if strongest[0]:
        more = "more" if strongest[1] > 0 else "less"
        lines += ["", f"The downtime gain goes most with `{strongest[0]}` (r = {strongest[1]:+.2f}): the higher it is, "
                  f"the {more} the person gains from being told."]  # fmt: skip
    return lines


def _r(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 3 or np.std(x) == 0 or np.std(y) == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


def _mechanics(results: list[RunResult]) -> list[str]:
    lines = ["## What happened in the runs (means per run)", "",
             "| mode | warnings | robot prompts | made room | complied / declined | re-plans (found) | stops | "
             "protective stop (s) | held by safety (s) | held by operator (s) | waiting for input (s) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]  # fmt: skip
    for mode in MODES:
        rs = [r for r in results if r.mode == mode and r.completed]
        if not rs:
            continue

        def m(key: str) -> float:
            return float(np.mean([getattr(r, key) for r in rs]))  # noqa: B023 - used at once

        lines.append(f"| {mode} | {m('warnings'):.1f} | {m('prompts'):.1f} | {m('made_room'):.1f} | "
                     f"{m('complied'):.1f} / {m('declined'):.1f} | {m('replans'):.1f} ({m('replans_found'):.1f}) | "
                     f"{m('stops'):.1f} | {m('protective_stop_s'):.1f} | {m('downtime_safety_s'):.1f} | "
                     f"{m('downtime_held_s'):.1f} | {m('waiting_input_s'):.1f} |")  # fmt: skip
    done = [r for r in results if r.completed]
    if done:
        person_last = sum(r.operator_done_s > r.robot_done_s for r in done)
        gap = float(np.mean([r.operator_done_s - r.robot_done_s for r in done]))
        lines += ["", f"In {person_last} of {len(done)} runs the person finished after the robot (by {gap:.0f} s on "
                  "average): execution time then ends with the person's own work, which the robot's speed changes "
                  "only indirectly."]  # fmt: skip
        asked = [r for r in done if r.mode == "proposed" and r.move_questions]
        if asked:
            answered = sum(r.complied + r.declined for r in asked) / sum(r.move_questions for r in asked)
            lines += ["", f"Of the proposed mode's \"can you move?\" questions (predictor warnings and \"I'm getting "
                      f"too close\" prompts), {100 * answered:.0f} % were answered (\"yes\" and making room, or \"I "
                      "can't move\"); the others were withdrawn — the motion they were about had ended or been "
                      "replaced — before the person had heard the gist and reacted."]  # fmt: skip
    return lines


def _assumptions(cfg) -> list[str]:
    from sim_backend.participant import Distributions

    d = Distributions()
    return [
        "## The human model's assumptions", "",
        "Fixed before any result was looked at (docs/experiment.md gives the reasons); per person, uniform "
        "ranges unless stated:", "",
        f"- walking speed {d.walk_speed_m_s[0]}–{d.walk_speed_m_s[1]} m/s; reaction delay lognormal with a per-person "
        f"median of {d.reaction_median_s[0]}–{d.reaction_median_s[1]} s (σ = 0.35), after hearing the gist of a "
        "prompt (its first ten words at 2.5 words/s);",
        f"- attention: glances at the robot at exponential intervals with a per-person mean of "
        f"{d.glance_interval_s[0]}–{d.glance_interval_s[1]} s, and whenever an activity ends — this is how a "
        "person notices, in either mode, that the robot is held next to them or waits for them;",
        f"- compliance with a request: Beta{d.comply_beta} per person (mean 0.8); declining means \"I can't move\";",
        f"- making room: a step back of {d.step_back_m[0]}–{d.step_back_m[1]} m until the robot has passed "
        "(at most 15 s);",
        f"- work: assembly {d.assembly_median_s[0]}–{d.assembly_median_s[1]} s per part (lognormal, σ = 0.3), "
        f"leaning {d.work_lean_m[0]}–{d.work_lean_m[1]} m over the table with both hands on it; picking a part "
        f"{d.pick_s[0]}–{d.pick_s[1]} s;",
        f"- habits, per part: forgets to say where the next part goes ({d.forget_probability[0]}–"
        f"{d.forget_probability[1]}), points instead of naming the area ({d.point_probability[0]}–"
        f"{d.point_probability[1]}), reaches into the shared space or walks to a robot bin while working "
        f"({d.intrude_probability[0]}–{d.intrude_probability[1]}, 1.5–4 s), walks to a shelf "
        f"({d.shelf_probability[0]}–{d.shelf_probability[1]}), shows a STOP palm when the robot comes close "
        f"({d.stop_gesture_probability[0]}–{d.stop_gesture_probability[1]});",
        f"- the world: each part is missing from its bin with probability {cfg.experiment.missing_probability}; "
        "the person refills it from the shelf;",
        "- the same person meets the same parts, areas, habits and missing parts in both modes (common random "
        "numbers); reactions are drawn as they happen. The person does not learn: the mode order has no effect "
        "here, unlike with real participants.",
        "",
        "While the model was built, single runs of a few participants were run to find bugs (behaviour not as "
        "documented); the distributions above were not changed after any result was seen, and nothing was fitted "
        "to the paper's figures.",
    ]  # fmt: skip


def _definitions(cfg) -> list[str]:
    alpha = cfg.experiment.alpha_down
    return [
        "## Definitions", "",
        "- **Execution time**: from the operator's \"start the experiment\" (the task layer starting) until both "
        "the robot is home after the last part and the operator has assembled the last part.",
        f"- **Robot downtime**: robot time during which the task has a motion to execute (fetching, carrying, "
        f"moving back, going home — a motion the loop has taken, or one held or stopped) and the robot is stopped "
        f"or crawling: the loop is not moving it, or the speed factor α is below {alpha:g}. It is split into *held "
        f"by safety* (the loop moves, α < {alpha:g}) and *held by the operator* (stop, pause, wait). Waiting for the "
        "operator's input (no target area yet, an empty bin) and the grasp/place dwells are not downtime; they "
        "are reported as *waiting for input*.",
    ]  # fmt: skip


def _limits() -> list[str]:
    return [
        "## Limits of this simulation", "",
        "- The participants are a behaviour model, not people: the comparison shows what the architecture does "
        "*given* these assumptions. The benefit comes mostly from the difference between being told (reaction "
        "delay) and noticing by oneself (glances); a person who watches the robot constantly gains little.",
        "- The landmark sequences of gestures are rendered only while a gesture is made (no idle frames between "
        "gestures), and the tracked body does not reproduce the landmark clip's posture exactly.",
        "- Speech recognition is perfect: utterances enter as Alexa intents with their slots.",
        "- The paper's baseline (its ICRA 2022 architecture) also had operator commands; here the baseline keeps "
        "the operator's voice and gesture commands and fusion's clarification questions, and drops only the "
        "predictor and the robot's own questions.",
    ]  # fmt: skip
