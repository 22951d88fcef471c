"""A validation's table: each config's measures over its fresh seeds, and against a
control, its paired per-seed difference with a 95% t interval and a paired t-test's p-value
(``tatd3 best validate=true control=...``; how to read it: ``sweeps/README.md``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import optuna

from tatd3.checkpoint import atomic_write_text
from tatd3.progress import Progress
from tatd3.run import VALIDATION_TESTS as TESTS
from tatd3.sweep.measures import Measure


def control_row(best: dict, control: str) -> dict:
    """The control of a validation, as a row like a trial's: the study's protocol (the best
    trial's overrides without its sampled values) with ``control``'s hyperparameters.
    ``control`` is an experiment (``paper_normal_untuned``: it takes the place of the
    study's ``+experiment=``) or overrides separated by spaces (``agent.actor_lr=1e-3 ...``)."""
    sampled = set(best["params"])
    overrides = [o for o in best["overrides"] if o.partition("=")[0].lstrip("+~") not in sampled]
    if "=" in control:
        overrides += control.split()
    else:
        experiment = [i for i, o in enumerate(overrides) if o.lstrip("+").startswith("experiment=")]
        if experiment:
            overrides[experiment[0]] = f"+experiment={control}"
        else:
            overrides.insert(0, f"+experiment={control}")
    return {
        "trial": CONTROL, "value": None, "state": "CONTROL", "duration_s": None, "params": {},
        "overrides": overrides, "schedule": None, "final_params": None, "control": control,
    }  # fmt: skip


CONTROL = "control"


def test_run(run_dir: Path, episodes: int) -> dict:
    """``validation_test.json`` of a finished run: its best periodic policy (``best.pt``,
    picked by the training evals) and its final one, on the same test episodes (seeds
    0..n-1). Written once; a restored run brings its own."""
    import json

    from tatd3.checkpoint import write_json
    from tatd3.evaluation import evaluate_checkpoint
    from tatd3.run import RunPaths

    path = run_dir / TESTS
    if path.is_file():
        return json.loads(path.read_text())
    tests = {"episodes": episodes, "best": None, "final": None}
    if episodes:
        paths = RunPaths(run_dir)
        tests["final"] = evaluate_checkpoint(paths.final, episodes, 0)["mean"]
        tests["best"] = evaluate_checkpoint(paths.best, episodes, 0)["mean"]
    write_json(path, tests)
    return tests


def rank_validation(
    study: optuna.Study,
    rows: list[dict],
    dirs: list[Path],
    owners: list[int],
    summaries: list[dict],
    test_episodes: int,
    where: Path,
    budgets: list[int],
) -> list[dict]:
    """The ranked rows (the control, if any, last); ``owners[j]`` is the index in ``rows``
    of run ``dirs[j]``; ``budgets[j]`` its frame budget."""
    measure = Measure.of(study.user_attrs.get("spec", {}))
    runs = list(zip(summaries, dirs, owners, budgets, strict=True))
    results = [
        _validation_row(row, [(s, d, b) for s, d, o, b in runs if o == i], measure, test_episodes)
        for i, row in enumerate(rows)
    ]
    control = [r for r in results if r["trial"] == CONTROL]
    results = [r for r in results if r["trial"] != CONTROL]
    reverse = study.direction == optuna.study.StudyDirection.MAXIMIZE
    results.sort(key=lambda r: r["validate_mean"], reverse=reverse)
    if control:
        for r in results:
            r.update(_paired(r, control[0], reverse))
    results += control
    _write_validation(results, where / "validation.csv")
    sentences = validation_sentences(results, measure)
    atomic_write_text(where / "validation.md", "\n\n".join(sentences) + "\n")
    for r in results:
        r["sentences"] = sentences
    return results


def _validation_row(row: dict, mine: list[tuple], measure: Measure, test_episodes: int) -> dict:
    """One config's measures over its seeds (``mine``: summary, run dir, frame budget)."""
    from tatd3.analysis import bootstrap_mean_ci, first_reached, iqm, median_reached

    values = [measure.value(Progress.of_summary(s), b) for s, _, b in mine]
    values = [np.nan if v is None else v for v in values]
    finals = [s["final_eval_mean"] for s, _, _ in mine]
    _, lo, hi = bootstrap_mean_ci(values, n=10_000)
    tests, final_tests = [], []
    if test_episodes:
        for _, d, _ in mine:
            done = test_run(d, test_episodes)
            final_tests.append(done["final"])
            tests.append(done["best"])
    episodes = [s["episodes_to_300"] for s, _, _ in mine]
    first = [first_reached((e["env_step"], e["mean"]) for e in s["evals"]) for s, _, _ in mine]

    def middle(xs, how):
        return how(xs) if xs else None

    return {
        **row,
        "validate_mean": float(np.mean(values)),
        "ci_low": lo,
        "ci_high": hi,
        "validate_values": values,
        "final_median": float(np.median(finals)),
        "final_iqm": iqm(finals),
        "test_median": middle(tests, lambda x: float(np.median(x))),
        "test_iqm": middle(tests, iqm),
        "test_values": tests,
        "test_final_median": middle(final_tests, lambda x: float(np.median(x))),
        "test_final_iqm": middle(final_tests, iqm),
        "test_final_values": final_tests,
        "solved_seeds": sum(e is not None for e in episodes),
        "reached_eval_300_seeds": sum(f is not None for f in first),
        # Over all the seeds, one that never got there counting as never.
        "episodes_to_300_median": median_reached(episodes),
        "frames_to_eval_300_median": median_reached(first),
        "episodes_to_300": episodes,
        "frames_to_eval_300": first,
        "seeds": [s["seed"] for s, _, _ in mine],
    }


def _by_seed(a: dict, b: dict) -> tuple[dict, dict, dict, list]:
    """``a - b`` on the seeds both rows ran (:func:`tatd3.analysis.paired_difference`), and
    each row's value by seed and those seeds."""
    from tatd3.analysis import paired_difference

    mine = dict(zip(a["seeds"], a["validate_values"], strict=True))
    theirs = dict(zip(b["seeds"], b["validate_values"], strict=True))
    seeds = [s for s in a["seeds"] if s in theirs]
    d = paired_difference([mine[s] for s in seeds], [theirs[s] for s in seeds])
    return d, mine, theirs, seeds


def _paired(row: dict, control: dict, larger_is_better: bool) -> dict:
    """``row`` against the control on the same seeds: the difference (row - control) of the
    objective, its 95% t interval and the paired t-test's p-value; ``beats_control`` when
    the whole interval lies on the better side of 0."""
    d, mine, theirs, seeds = _by_seed(row, control)
    beats = d["low"] > 0 if larger_is_better else d["high"] < 0
    better = sum((mine[s] > theirs[s]) == larger_is_better and mine[s] != theirs[s] for s in seeds)
    return {
        "diff_mean": d["mean"], "diff_ci_low": d["low"], "diff_ci_high": d["high"],
        "p_value": d["p"], "paired_seeds": d["n"], "seeds_better": better,
        "beats_control": bool(beats),
    }  # fmt: skip


def validation_sentences(results: list[dict], measure: Measure) -> list[str]:
    """What the validation table says, in plain sentences: each config against the control,
    whether any beat it, and whether the top two can be told apart."""
    from tatd3.analysis import PAIRED_TEST

    what = measure.name()
    configs = [r for r in results if r["trial"] != CONTROL]
    control = next((r for r in results if r["trial"] == CONTROL), None)
    out = []
    if control is not None:
        for r in configs:
            verdict = "beats" if r["beats_control"] else "does not beat"
            out.append(
                f"Trial {r['trial']} {verdict} the control ({control['control']}) on {what}: "
                f"paired difference {r['diff_mean']:+.2f} over {r['paired_seeds']} seeds, 95% "
                f"interval [{r['diff_ci_low']:.2f}, {r['diff_ci_high']:.2f}], p = "
                f"{r['p_value']:.3g}; better on {r['seeds_better']} of {r['paired_seeds']} seeds."
            )
        if not any(r["beats_control"] for r in configs):
            out.append(
                f"No config beat the control ({control['control']}) on {what}: none has a "
                "paired 95% interval on the better side of 0."
            )
    if len(configs) >= 2:
        a, b = configs[0], configs[1]
        d = _by_seed(a, b)[0]
        apart = d["low"] > 0 or d["high"] < 0
        out.append(
            f"Trials {a['trial']} and {b['trial']} (ranks 1 and 2) "
            f"{'can' if apart else 'cannot'} be told apart on {what}: difference "
            f"{d['mean']:+.2f}, 95% interval [{d['low']:.2f}, {d['high']:.2f}], p = {d['p']:.3g}."
        )
    out.append(f"Test: {PAIRED_TEST}, over the fresh seeds each pair of configs shares.")
    return out


def _write_validation(results: list[dict], path: Path) -> None:
    import pandas as pd

    from tatd3.sweep.objective import format_value

    table = pd.DataFrame(
        [
            {
                "rank": None if r["trial"] == CONTROL else i,
                "trial": r["trial"],
                "sweep_value": r["value"],
                **{k: format_value(v) for k, v in r["params"].items()},
                **{
                    key: r.get(key)
                    for key in (
                        "validate_mean",
                        "ci_low",
                        "ci_high",
                        "final_median",
                        "final_iqm",
                        "test_median",
                        "test_iqm",
                        "test_final_median",
                        "test_final_iqm",
                        "solved_seeds",
                        "reached_eval_300_seeds",
                        "episodes_to_300_median",
                        "frames_to_eval_300_median",
                        # Against the control (where there is one), on the same seeds.
                        "diff_mean",
                        "diff_ci_low",
                        "diff_ci_high",
                        "p_value",
                        "seeds_better",
                        "beats_control",
                    )
                },  # fmt: skip
                "control": r.get("control"),
                "seeds": " ".join(map(str, r["seeds"])),
                "validate_values": " ".join(repr(float(v)) for v in r["validate_values"]),
                "episodes_to_300": " ".join(map(str, r["episodes_to_300"])),
                "frames_to_eval_300": " ".join(map(str, r["frames_to_eval_300"])),
                "test_values": " ".join(f"{v:.1f}" for v in r["test_values"]),
                "test_final_values": " ".join(f"{v:.1f}" for v in r["test_final_values"]),
            }
            for i, r in enumerate(results, 1)
        ]
    )
    atomic_write_text(path, table.to_csv(index=False))
