"""``microneuro bench --robustness``: the four experiments on the plant's extremes.

A sweep in two rounds (``bench --sweep``'s engine: the local process pool or Ray with
``--ray``, a result file per run in ``--out``, so an interrupted run resumes): the default
plant and each effect at each end of its range (servo/scenarios/robustness.toml), then, per
scenario, all effects at the end that was worse for it (chosen from the first round's results,
which is why it is not a sweep file). The table gives, per case and controller, each
experiment's figures on the worst seed (the floors are on the worst seed) and the floors the
MPC misses; ``DIR/runs.csv`` has every run, ``DIR/plots`` each scenario's headline figure per
case.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from app.commands.bench_sweep import execute, ray_connected, write_csv
from servo.scenarios.bench import ScenarioResult, over_seeds
from servo.scenarios.robustness import (
    ALL_WORST,
    FLOORS,
    HEADLINE,
    Case,
    judge,
    load_ranges,
    single_cases,
    worst_case,
)
from servo.scenarios.schema import Scenario, load_scenario
from servo.scenarios.sweep import Run, check_runs, with_params

OUT = Path("sweep-robustness")
Labelled = list[tuple[str, Run]]  # (case label, run)


def _runs(
    scenarios: dict[str, Scenario], cases: dict[str, list[Case]], controllers, args
) -> Labelled:
    # --identify-play: every run identifies its plant's play first (a scenario key, so the
    # runs' ids, and the result files, are their own)
    extra = {"calibration.play": "identified"} if args.identify_play else {}
    out = [
        (case.label, Run(name, {**case.point, **extra}, ctrl, seed, args.short))
        for name, sc in scenarios.items()
        for case in cases[name]
        for ctrl in controllers
        for seed in args.seeds or sc.seeds
    ]
    runs = with_params([r for _, r in out], args.params)
    return [(label, r) for (label, _), r in zip(out, runs, strict=True)]


def _round(
    labelled: Labelled, args, out: Path, desc: str
) -> tuple[int, dict[str, dict], dict[tuple, dict]]:
    """Run a round; (how many ran now, run id -> metrics, (scenario, case, controller) -> the
    worst seed's value of every metric)."""
    runs = [r for _, r in labelled]
    check_runs(runs, "robustness")
    ran, metrics_of, _ = execute(runs, out, args.jobs, args.ray, args.params, desc)
    groups: dict[tuple, list[ScenarioResult]] = {}
    for label, r in labelled:
        result = ScenarioResult(r.scenario, r.controller, "", r.seed, metrics_of[r.run_id])
        groups.setdefault((r.scenario, label, r.controller), []).append(result)
    return ran, metrics_of, {k: over_seeds(v).worst for k, v in groups.items()}


def run_robustness(args: argparse.Namespace, names: list[str], controllers: list[str]) -> int:
    effects = load_ranges() if args.ranges is None else load_ranges(args.ranges)
    scenarios = {load_scenario(n).name: load_scenario(n) for n in names}
    out = args.out or OUT
    t0 = time.perf_counter()
    singles = single_cases(effects)
    first = _runs(scenarios, {n: singles for n in scenarios}, controllers, args)
    with ray_connected(args.ray):  # one connection for both rounds
        ran1, metrics_of, worst = _round(first, args, out, "robustness: each effect at each end")
        mpc_of = {n: {c.label: worst[(n, c.label, "mpc")] for c in singles} for n in scenarios}
        together = {n: [worst_case(effects, n, mpc_of[n])] for n in scenarios}
        second = _runs(scenarios, together, controllers, args)
        ran2, metrics2, worst2 = _round(second, args, out, "robustness: all at their worst")
    worst, metrics_of = worst | worst2, metrics_of | metrics2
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
    runs = [r for _, r in first + second]
    write_csv(out / "runs.csv", runs, metrics_of)
    _plots(out / "plots", report, controllers)
    summary = {"wall_s": wall, "runs": len(runs), "ran": ran1 + ran2, "out": str(out)}
    if args.json:
        print(json.dumps({**summary, "cases": report}, indent=2))
    else:
        print_robustness(report, controllers)
        held = sum(not r["misses"] for r in report)
        print(
            f"{held} of {len(report)} cases hold every floor; {len(runs)} runs "
            f"({ran1 + ran2} run now, the rest read from {out}) in {wall:.0f} s"
        )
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


def _plots(where: Path, report: list[dict], controllers: list[str]) -> None:
    """Per scenario: its headline figure on the worst seed, a bar per case and controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    where.mkdir(parents=True, exist_ok=True)
    for name in dict.fromkeys(r["scenario"] for r in report):
        rows = [r for r in report if r["scenario"] == name]
        key, y = HEADLINE[name], np.arange(len(rows))
        fig, ax = plt.subplots(figsize=(7, 0.35 * len(rows) + 1.2))
        height = 0.8 / len(controllers)
        for i, c in enumerate(controllers):
            values = [(r["worst_seed"].get(c) or {}).get(key, np.nan) for r in rows]
            ax.barh(y + i * height, values, height, label=c)
        ax.set_yticks(y + 0.4 - height / 2, [r["case"] for r in rows], fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel(f"{key}, worst seed")
        ax.set_title(f"robustness: {name}")
        ax.legend()
        fig.tight_layout()
        fig.savefig(where / f"{name}.png", dpi=100)
        plt.close(fig)
