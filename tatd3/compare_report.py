"""``tatd3 compare``'s answer: each run's value, the table per arm against the control, the
verdict, and the files and lines it is shown in (:mod:`tatd3.compare_stats` for the
statistics)."""

from __future__ import annotations

import json
from pathlib import Path


def measure_values(plan: dict, dirs: list[Path], measure, runs) -> dict[str, dict[int, float]]:
    """Each arm's measure per seed, over the plan's runs ``runs``."""
    values: dict[str, dict[int, float]] = {}
    for i in runs:
        run = plan["runs"][i]
        value = run_value(measure, dirs[i], run.get("frame_budget", 0))
        values.setdefault(run["arm"], {})[run["seed"]] = value
    return values


def run_value(measure, run_dir: Path, frame_budget: int = 0) -> float:
    """The measure of one finished run, from its summary (or, for a published run whose
    summary kept no returns, its ``episodes.csv``)."""
    from tatd3.progress import Progress

    summary = json.loads((run_dir / "summary.json").read_text())
    if summary.get("episode_returns") is None and (run_dir / "episodes.csv").is_file():
        import pandas as pd

        summary["episode_returns"] = pd.read_csv(run_dir / "episodes.csv")["return"].tolist()
    return float(measure.final(Progress.of_summary(summary), frame_budget))


def compare_table(plan: dict, dirs: list[Path], stops: dict[str, dict] | None = None) -> list[dict]:
    """One row per arm (the control last): its values per seed, mean, IQM, median, success
    rate, and against the control the difference of means with its bootstrap interval, the
    paired t interval where pairing helps, the probability of improvement, Fisher's test.
    ``stops`` (a sequential compare): each arm over the seeds it got, against the control's
    same seeds, its interval at the rule's level, with its looks and why it stopped."""
    import numpy as np

    from tatd3 import compare_stats as cs
    from tatd3.sweep.measures import Measure

    measure = Measure(**plan["measure"])
    sign = -1.0 if measure.direction == "minimize" else 1.0
    got = {a: (stops[a]["seeds"] if stops else len(plan["seeds"])) for a in plan["arms"]}
    got["control"] = max(got.values())
    runs = [i for i, r in enumerate(plan["runs"]) if r["seed"] in plan["seeds"][: got[r["arm"]]]]
    values = measure_values(plan, dirs, measure, runs)
    level = plan["sequential"]["level"] if stops else 0.95
    threshold = plan["threshold"]
    rows = []
    for arm in [*plan["arms"], "control"]:
        seeds = plan["seeds"][: got[arm]]
        mine = [values[arm][s] for s in seeds]
        control = [values["control"][s] for s in seeds]
        row = {"arm": arm, "seeds": len(mine), "mean": float(np.mean(mine)),
               "iqm": cs.iqm(mine), "median": float(np.median(mine))}  # fmt: skip
        if stops and arm != "control":
            row["looks"], row["stopped"] = stops[arm]["look"], stops[arm]["stop"]
        if threshold is not None:
            wins = sum(sign * v >= sign * threshold for v in mine)
            row["success"] = f"{wins}/{len(mine)}"
            row["success_rate"] = wins / len(mine)
        if arm != "control":
            row["diff"] = row["mean"] - float(np.mean(control))
            row["diff_low"], row["diff_high"] = cs.bootstrap_diff(mine, control, level=level)
            paired = cs.paired_t(mine, control)
            row["r"], row["paired_low"], row["paired_high"], row["paired_p"] = (
                paired if paired is not None else (None, None, None, None)
            )
            better = mine if sign > 0 else [-v for v in mine]
            worse = control if sign > 0 else [-v for v in control]
            row["p_improvement"] = cs.probability_of_improvement(better, worse)
            if threshold is not None:
                wins_c = sum(sign * v >= sign * threshold for v in control)
                row["fisher_p"] = cs.fisher(wins, len(mine), wins_c, len(control))
        row["values"] = " ".join(f"{s}:{values[arm][s]:.1f}" for s in seeds)
        rows.append(row)
    return rows


def verdict(table: list[dict], plan: dict) -> str:
    """Which arms beat the control: those whose bootstrap interval of the difference lies
    wholly on the better side of 0."""
    minimize = plan["measure"]["direction"] == "minimize"
    arms = [r for r in table if r["arm"] != "control"]
    won = [r["arm"] for r in arms if (r["diff_high"] < 0 if minimize else r["diff_low"] > 0)]
    lost = [r["arm"] for r in arms if (r["diff_low"] > 0 if minimize else r["diff_high"] < 0)]
    rule = plan.get("sequential")
    if rule:
        on = (f" ({rule['level']:.2%} stratified bootstrap intervals of the difference of "
              f"means at each look: {rule['bound']}, blocks of {rule['block']} seeds up to "
              f"{rule['max_seeds']})")  # fmt: skip
    else:
        on = (f" on {len(plan['seeds'])} seeds (95% stratified bootstrap interval of the "
              "difference of means)")  # fmt: skip
    text = (f"{', '.join(won)} beat the control" if won else "No arm beat the control") + on
    if lost:
        text += f"; {', '.join(lost)} did worse"
    return text + "."


def write_table(where: Path, table: list[dict], plan: dict) -> None:
    import pandas as pd

    from tatd3.analysis import markdown_table
    from tatd3.checkpoint import atomic_write_text

    frame = pd.DataFrame(table)
    atomic_write_text(where / "compare.csv", frame.to_csv(index=False))
    rule = plan.get("sequential")
    how = (f" Sequential: blocks of {rule['block']} seeds, {len(plan.get('looks', []))} "
           f"looks made of {rule['looks']} planned ({rule['bound']}); an arm stops when its "
           "interval excludes 0, or for futility." if rule else "")  # fmt: skip
    text = [f"# compare {plan['name']}", "", f"Measure: {_measure_name(plan)}; seeds "
            f"{seed_text(plan['seeds'])}, planned before training.{how}", "",
            markdown_table(frame, digits=2), "", verdict(table, plan), ""]  # fmt: skip
    atomic_write_text(where / "compare.md", "\n".join(text))


def _measure_name(plan: dict) -> str:
    from tatd3.sweep.measures import Measure

    return Measure(**plan["measure"]).name()


def seed_text(seeds: list[int]) -> str:
    contiguous = seeds == list(range(seeds[0], seeds[0] + len(seeds)))
    return f"{seeds[0]}-{seeds[-1]}" if contiguous else ", ".join(map(str, seeds))


def print_table(table: list[dict], plan: dict, where: Path) -> None:
    def show(v, fmt="{:.1f}"):
        return fmt.format(v) if v is not None else "-"

    print(f"\n{_measure_name(plan)}, seeds {seed_text(plan['seeds'])}")
    print(f"{'arm':>12}  {'mean':>8}  {'IQM':>8}  {'median':>8}  {'success':>7}  "
          f"{'- control':>9}  {'bootstrap':<20}  {'P(better)':>9}")  # fmt: skip
    for r in table:
        interval = f"[{r['diff_low']:.1f}, {r['diff_high']:.1f}]" if "diff_low" in r else ""
        stopped = (f"  {r['seeds']} seeds, {r['stopped']} at look {r['looks']}"
                   if "stopped" in r else "")  # fmt: skip
        print(f"{r['arm']:>12}  {r['mean']:>8.1f}  {r['iqm']:>8.1f}  {r['median']:>8.1f}  "
              f"{r.get('success', '-'):>7}  {show(r.get('diff'), '{:+.1f}'):>9}  "
              f"{interval:<20}  {show(r.get('p_improvement'), '{:.2f}'):>9}{stopped}")  # fmt: skip
    print(f"\n{verdict(table, plan)}\n(compare.csv and compare.md in {where})")
