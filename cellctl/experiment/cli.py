"""``cellctl experiment``: the paper's experiment (safety-only baseline vs. predictor + dialogue) in simulation.

    cellctl experiment --participants 12 --seed 0 --out results/     # virtual time, parallel workers
    cellctl experiment --parts 2 --participants 2 --out /tmp/quick    # a short task (CI)
    cellctl experiment --realtime --participants 1 --mode proposed    # real time, against `cellctl sim` (RTDE)

Writes ``runs.csv``, ``participants.csv``, ``plans.csv``, ``tables.md`` (the paper's tables),
``execution_time.png``, ``downtime.png``, ``report.md`` and ``experiment.json`` into ``--out``.
See docs/experiment.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
import time
from pathlib import Path

from cellctl.config import ConfigError, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None, help="cellctl.toml (default: the built-in simulated cell)")
    parser.add_argument("--participants", type=int, default=None, help="simulated participants (default 12)")
    parser.add_argument("--seed", type=int, default=None, help="seed of participants, choices and mode order")
    parser.add_argument("--out", default="experiment-results", help="output folder (created)")
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (default: experiment.jobs, 2)")
    parser.add_argument("--control-period", type=float, default=None, dest="control_period",
                        help="control period of the virtual-time runs in s (default 0.01; the robot's is 0.002)")
    parser.add_argument("--parts", type=int, default=None, help="only the first N parts of the sequence (shorter)")
    parser.add_argument("--alpha-down", type=float, default=None, dest="alpha_down",
                        help="downtime threshold on the speed factor (default 0.1)")
    parser.add_argument("--missing", type=float, default=None, help="probability that a part is missing (0.1)")
    parser.add_argument("--realtime", action="store_true",
                        help="one run in real time against `cellctl sim` over RTDE (a demonstration)")
    parser.add_argument("--mode", choices=("baseline", "proposed"), default="proposed", help="--realtime: the mode")
    parser.add_argument("--host", default=None, help="--realtime: simulator or robot address (robot.host)")


def _overrides(args: argparse.Namespace) -> dict:
    out = {}
    for arg, key in (("participants", "participants"), ("seed", "seed"), ("jobs", "jobs"),
                     ("control_period", "control_period_s"), ("alpha_down", "alpha_down"),
                     ("missing", "missing_probability")):  # fmt: skip
        value = getattr(args, arg)
        if value is not None:
            out[key] = value
    return out


def main(args: argparse.Namespace) -> int:
    from cellctl.config import parse_config

    try:
        config = load_config(args.config)
        raw = dataclasses.asdict(config)
        raw["experiment"].update(_overrides(args))
        config = parse_config(raw)
    except ConfigError as exc:
        print(f"cellctl experiment: configuration error: {exc}", file=sys.stderr)
        return 2
    from cellctl.experiment.runner import Progress, make_plan, reduced, run_all

    try:
        config = reduced(config, args.parts)
    except ValueError as exc:
        print(f"cellctl experiment: {exc}", file=sys.stderr)
        return 2
    if args.realtime:
        from cellctl.experiment.realtime import run_realtime

        return run_realtime(config, args)
    exp = config.experiment
    out = Path(args.out)
    plan = make_plan(config, exp.participants, exp.seed)
    command = "cellctl experiment " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 1 else ""
    print(f"cellctl experiment: {exp.participants} participants x 2 modes = {len(plan.runs)} runs of a "
          f"{len(config.task.sequence)}-part task, seed {exp.seed}, control period {exp.control_period_s * 1e3:g} ms, "
          f"{exp.jobs} worker(s); output in {out}/", file=sys.stderr)  # fmt: skip
    start = time.monotonic()
    results = run_all(plan, exp.jobs, Progress(len(plan.runs)))
    wall = time.monotonic() - start
    from cellctl.experiment.report import MEASURES, write_outputs

    analysis = write_outputs(out, plan, results, wall, exp.jobs, command)
    print(f"done in {wall:.0f} s of wall time; {sum(r.completed for r in results)}/{len(results)} runs complete",
          file=sys.stderr)
    for key, title in MEASURES.items():
        if key in analysis.anova:
            r = analysis.anova[key]
            b, p = (g.average for g in r.groups)
            print(f"{title}: baseline {b:.1f} s, proposed {p:.1f} s ({100 * (p - b) / b:+.0f} %), "
                  f"ANOVA F = {r.f:.3f}, p = {r.p_value:.2g}", file=sys.stderr)  # fmt: skip
    print(f"report: {out / 'report.md'}", file=sys.stderr)
    return 0 if all(r.completed for r in results) else 1
