"""``microneuro bench --robustness``: the four experiments on the plant's extremes.

Two rounds on the worker pool: the default plant and each effect at each end of its range
(servo/scenarios/robustness.toml), then, per scenario, all effects at the end that was worse
for it. The table gives, per case and controller, each experiment's figures on the worst seed
(the floors are on the worst seed) and the floors the MPC misses.
"""

from __future__ import annotations

import argparse
import json
import time

from robot.params import load
from robot.plant.config import deep_merge
from servo.scenarios.bench import ScenarioResult, over_seeds, run_scenario
from servo.scenarios.robustness import (
    ALL_WORST,
    FLOORS,
    Case,
    judge,
    load_ranges,
    single_cases,
    worst_case,
)
from servo.scenarios.schema import Scenario, load_scenario, scenario_from_dict

Task = tuple[str, str, dict, str, int, float | None, str | None, bool]


def _run(task: Task) -> ScenarioResult:
    _, _, scenario_data, ctrl, seed, short, params_path, wall_clock = task
    scenario = scenario_from_dict(scenario_data, "robustness case")
    return run_scenario(scenario, load(params_path), ctrl, seed, None, short, wall_clock=wall_clock)


def with_worst_path(metrics: dict[str, float]) -> dict[str, float]:
    """CAIR's figures per path (``rmse_<path>_px``), and the worst of them (what the floor is
    checked against)."""
    keys = [k for k in metrics if k.startswith("rmse_") and "after_capture" not in k]
    if not keys:
        return metrics
    return {**metrics, "rmse_worst_path_px": max(metrics[k] for k in keys)}


def _tasks(
    scenarios: dict[str, Scenario], cases: dict[str, list[Case]], controllers, args
) -> list[Task]:
    out: list[Task] = []
    for name, sc in scenarios.items():
        data = sc.model_dump()
        for case in cases[name]:
            plant = deep_merge(data["plant"], case.plant)
            for ctrl in controllers:
                for seed in args.seeds or sc.seeds:
                    d = {**data, "plant": plant}
                    out.append((name, case.label, d, ctrl, seed, args.short, args.params, False))
    return out


def _worst(tasks: list[Task], results: list[ScenarioResult]) -> dict[tuple, dict[str, float]]:
    """(scenario, case, controller) -> the worst seed's value of every metric."""
    groups: dict[tuple, list[ScenarioResult]] = {}
    for t, r in zip(tasks, results, strict=True):
        groups.setdefault((t[0], t[1], t[3]), []).append(r)
    return {k: with_worst_path(over_seeds(v).worst) for k, v in groups.items()}


def run_robustness(args: argparse.Namespace, names: list[str], controllers: list[str]) -> int:
    effects = load_ranges() if args.ranges is None else load_ranges(args.ranges)
    scenarios = {load_scenario(n).name: load_scenario(n) for n in names}
    t0 = time.perf_counter()
    from app.commands.bench import run_tasks

    singles = single_cases(effects)
    first = _tasks(scenarios, {n: singles for n in scenarios}, controllers, args)
    worst = _worst(first, run_tasks(_run, first, args.jobs))
    mpc_of = {n: {c.label: worst[(n, c.label, "mpc")] for c in singles} for n in scenarios}
    together = {n: [worst_case(effects, n, mpc_of[n])] for n in scenarios}
    second = _tasks(scenarios, together, controllers, args)
    results = run_tasks(_run, second, args.jobs)
    worst |= _worst(second, results)
    wall = time.perf_counter() - t0
    labels = [c.label for c in singles] + [ALL_WORST]
    report = []
    for name in scenarios:
        for label in labels:
            mpc, ibvs = worst.get((name, label, "mpc")), worst.get((name, label, "ibvs"))
            misses = [] if mpc is None else judge(name, label, mpc, ibvs)
            report.append(
                {
                    "scenario": name,
                    "case": label,
                    "worst_seed": {c: worst.get((name, label, c)) for c in controllers},
                    "plant": together[name][0].plant if label == ALL_WORST else None,
                    "misses": misses,
                }
            )
    runs = len(first) + len(second)
    if args.json:
        print(json.dumps({"wall_s": wall, "runs": runs, "cases": report}, indent=2))
    else:
        print_robustness(report, controllers)
        held = sum(not r["misses"] for r in report)
        print(f"{held} of {len(report)} cases hold every floor; {runs} runs in {wall:.0f} s")
    return 0


def print_robustness(report: list[dict], controllers: list[str]) -> None:
    for name in dict.fromkeys(r["scenario"] for r in report):
        columns = [(c, k) for c in controllers for k in FLOORS.get(name, {})]
        widths = [len(f"{c} {k}") + 2 for c, k in columns]
        head = "".join(f"{c + ' ' + k:>{w}s}" for (c, k), w in zip(columns, widths, strict=True))
        print(f"\n{name + ', worst seed':34s}{head}  MPC floors")
        for r in (r for r in report if r["scenario"] == name):
            values = [(r["worst_seed"].get(c) or {}).get(k, float("nan")) for c, k in columns]
            cells = "".join(f"{v:{w}.2f}" for v, w in zip(values, widths, strict=True))
            print(f"  {r['case']:32s}{cells}  {'; '.join(r['misses']) or 'hold'}")
