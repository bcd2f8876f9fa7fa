"""Benchmark one full safety evaluation: FK, 8 robot capsules × 10 human capsules, the LP.

Prints median / p99 / p99.9 / max of ``SafetyScaler.scale`` for the closed form on the compiled
engine (numba kernels, the default), on the numpy reference engine, and for PIQP (numpy rows), plus
a breakdown and the agreement of the three. Scenes: configurations along a pick-and-place path with a person
(10 capsules) close enough that every pair matters (α mostly SSM-limited). The tracker delivers a new
human state every 17 control cycles (30 Hz vs 500 Hz), as in the loop; the "fresh human" rows give a
new state every call (worst case). GC is disabled while timing, as the control loop does.

Target (issue 2): closed form median ≤ 100 µs, p99 ≤ 250 µs on the 2-core development machine.
The first ``SafetyScaler`` of a process loads the compiled kernels from numba's on-disk cache (or
compiles them, once per source version); that start-up time is printed too.

    .venv/bin/python benchmarks/safety_step.py [--iterations 5000]
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import time

import numpy as np

from cellctl.kinematics import build_ur10e
from cellctl.planning import JointPath
from cellctl.safety import HumanRules, HumanState, SafetyScaler, SsmParams, solve_closed_form

WAYPOINTS = [
    [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
    [0.6, -1.2, 1.3, -1.7, -1.57, 0.0],
    [0.0, -1.0, 0.9, -1.5, -1.57, 0.0],
    [-0.6, -1.2, 1.3, -1.7, -1.57, 0.0],
    [0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
]
HUMAN_EVERY = 17  # 500 Hz loop, 30 Hz tracker


def person(rng: np.random.Generator, stamp: float) -> HumanState:
    """10 capsules: torso, head, pelvis, upper arms, forearms, hands (keypoints), one thigh."""
    x, y = -1.8 + rng.uniform(-0.1, 0.1), -0.2 + rng.uniform(-0.1, 0.1)
    j = lambda: rng.uniform(-0.03, 0.03, 3)  # noqa: E731 - tracker jitter
    sh_r, sh_l = np.array([x, y - 0.2, 0.55]), np.array([x, y + 0.2, 0.55])
    el_r, el_l = sh_r + [0.25, 0.0, -0.15], sh_l + [0.0, 0.0, -0.3]
    ha_r, ha_l = el_r + [0.28, 0.0, 0.0], el_l + [0.0, 0.0, -0.28]
    parts = {
        "torso": ((x, y, 0.05), (x, y, 0.5), 0.17),
        "head": ((x, y, 0.75) + j(), (x, y, 0.75), 0.12),
        "pelvis": ((x, y - 0.15, -0.05), (x, y + 0.15, -0.05), 0.12),
        "r_upper_arm": (sh_r + j(), el_r + j(), 0.06),
        "r_forearm": (el_r + j(), ha_r + j(), 0.05),
        "l_upper_arm": (sh_l + j(), el_l + j(), 0.06),
        "l_forearm": (el_l + j(), ha_l + j(), 0.05),
        "r_hand": (ha_r + j(), ha_r, 0.06),
        "l_hand": (ha_l + j(), ha_l, 0.06),
        "r_thigh": ((x, y - 0.1, -0.05), (x + 0.1, y - 0.1, -0.45), 0.08),
    }
    return HumanState.capsules(parts, stamp)


def scenes(n: int, seed: int = 0, tool: bool = False):
    model = build_ur10e() if tool else build_ur10e(tool_capsule=None)
    path = JointPath.from_waypoints(np.array(WAYPOINTS), model.limits, qd_scale=0.5, qdd_nominal=1.4)
    rng = np.random.default_rng(seed)
    s_grid = rng.uniform(0.0, path.duration_s, n)
    q, dq = path.sample(s_grid)
    qd = dq * rng.uniform(0.0, 1.0, (n, 1))
    humans = [person(rng, 0.0) for _ in range(n // HUMAN_EVERY + 1)]
    return model, q, dq, qd, humans


def timed(fn, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and thread-CPU time per call, µs (CPU time is what the call costs without preemption)."""
    wall = np.empty(n)
    cpu = np.empty(n)
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for i in range(n):
            c0 = time.thread_time_ns()
            t0 = time.perf_counter_ns()
            fn(i)
            wall[i] = time.perf_counter_ns() - t0
            cpu[i] = time.thread_time_ns() - c0
    finally:
        if gc_was:
            gc.enable()
    return wall / 1e3, cpu / 1e3


def row(name: str, times: tuple[np.ndarray, np.ndarray]) -> str:
    wall, cpu = times
    p50, p99, p999 = np.percentile(wall, [50, 99, 99.9])
    c50, c99 = np.percentile(cpu, [50, 99])
    return f"{name:<34} {p50:8.1f} {p99:8.1f} {p999:8.1f} {wall.max():8.1f} | {c50:8.1f} {c99:8.1f}"


def compiled_rows(scaler: SafetyScaler, humans, n: int, params: SsmParams, rules: HumanRules) -> None:
    """The compiled engine with the tool capsule (what the loop runs), and its kernel call alone."""
    tool_model, tq, tdq, tqd, thumans = scenes(n, tool=True)
    tool_scaler = SafetyScaler(tool_model, params, rules)
    print(row(f"scale(), compiled, {len(tool_model.capsules)} capsules (+ tool)", timed(
        lambda i: tool_scaler.scale(tq[i], tqd[i], tdq[i], thumans[i // HUMAN_EVERY], 0.0), n)))
    table = scaler._human_table(humans[0])[1]
    k = scaler._kernels
    print(row("  of which the kernel call alone", timed(
        lambda i: k.evaluate(True, scaler._k_x, scaler._k_model, scaler._k_no_caps, table, False, False,
                             scaler._k_out), n)))


def numpy_rows(model, q: np.ndarray, n: int) -> None:
    """The parts of the numpy reference step."""
    kin = model.workspace()
    print(row("  of which FK + capsules (pinocchio)", timed(lambda i: kin.capsule_state(q[i]), n)))
    a_k = np.random.default_rng(1).normal(size=(n, 8 * 10 + 24))
    b_k = np.abs(a_k) + 0.1
    print(row("  of which the LP (104 rows, numpy)", timed(lambda i: solve_closed_form(a_k[i], b_k[i]), n)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=5000)
    args = parser.parse_args()
    n = args.iterations
    model, q, dq, qd, humans = scenes(n)
    params, rules = SsmParams(), HumanRules()
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    start = time.perf_counter()
    SafetyScaler(model, params, rules)  # the first one in this process: numba import + cache load (or compile)
    first_s = time.perf_counter() - start
    start = time.perf_counter()
    SafetyScaler(model, params, rules)
    next_s = time.perf_counter() - start
    print(f"safety step: {len(model.capsules)} robot capsules × {humans[0].n_parts} human capsules, "
          f"{n} calls each; {platform.python_version()}, {os.cpu_count()} CPUs, load average "
          f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min)")
    print(f"first SafetyScaler() of the process {first_s * 1e3:.0f} ms (numba import, kernels from the cache or "
          f"compiled, warm-up), the next {next_s * 1e3:.1f} ms")
    print(f"{'µs per call':<38} {'wall: median':>12} {'p99':>8} {'p99.9':>8} {'max':>8} | {'cpu: median':>11} "
          f"{'p99':>8}")
    results = {}
    fresh = [person(np.random.default_rng(i), 0.0) for i in range(n)]
    for label, solver, engine in (("numba", "closed_form", "numba"), ("numpy", "closed_form", "numpy"),
                                  ("piqp", "piqp", "numpy")):
        scaler = SafetyScaler(model, params, rules, solver, engine=engine)

        def step(i, scaler=scaler):
            scaler.reset()
            return scaler.scale(q[i], qd[i], dq[i], humans[i // HUMAN_EVERY], 0.0)

        timed(step, min(500, n))  # warm-up
        results[label] = [step(i) for i in range(n)]
        name = {"numba": "closed form, compiled (numba)", "numpy": "closed form, numpy reference",
                "piqp": "piqp (numpy rows)"}[label]
        print(row(f"scale(), {name}", timed(step, n)))
        if solver == "closed_form":
            print(row(f"scale(), {name}, fresh human", timed(
                lambda i, scaler=scaler: scaler.scale(q[i], qd[i], dq[i], fresh[i], 0.0), n)))
        if label == "numba":
            compiled_rows(scaler, humans, n, params, rules)
        if label == "numpy":
            numpy_rows(model, q, n)
    x6 = np.ones(6)
    print(row("reference: one small numpy op (a*b)", timed(lambda i: x6 * x6, n)))
    alphas = {k: np.array([r.alpha for r in v]) for k, v in results.items()}
    same = sum((a.limited_by, a.feasible, a.protective_stop) == (b.limited_by, b.feasible, b.protective_stop)
               for a, b in zip(results["numba"], results["numpy"], strict=True))
    kinds = {}
    for r in results["numba"]:
        kinds[r.limited_by] = kinds.get(r.limited_by, 0) + 1
    print(f"compiled vs numpy: max |Δα| = {np.abs(alphas['numba'] - alphas['numpy']).max():.2e}, same verdict in "
          f"{same}/{n}; closed form vs piqp: max |Δα| = {np.abs(alphas['numpy'] - alphas['piqp']).max():.2e}; "
          f"limited by {', '.join(f'{k} {v}' for k, v in sorted(kinds.items()))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
