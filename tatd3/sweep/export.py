"""``tatd3 best``: export the best trial as an experiment file, validate the top ones."""

from __future__ import annotations

import json
from pathlib import Path

import optuna
import yaml

from tatd3 import notices
from tatd3.checkpoint import atomic_write_text
from tatd3.command import CONFIG_GROUPS
from tatd3.errors import UserError
from tatd3.masking import mask_uri
from tatd3.run import VALIDATION_PLAN as PLAN
from tatd3.run import VALIDATION_TESTS as TESTS
from tatd3.sweep.measures import frame_budget
from tatd3.sweep.objective import MakeConfig, format_value
from tatd3.sweep.spec_checks import trial_overrides
from tatd3.sweep.study import best_table, fresh_seeds
from tatd3.sweep.validation import CONTROL, control_row, rank_validation


def parse_value(text: str):
    """An override's value as Hydra reads it: PyYAML alone reads ``1e-05`` as a string."""
    if text == "":
        return None
    value = yaml.safe_load(text)
    if isinstance(value, str):
        for kind in (int, float):
            try:
                return kind(text)
            except ValueError:
                pass
    return value


def overrides_to_yaml_tree(overrides: list[str]) -> dict:
    """``["env=pendulum", "agent.tau=0.01"]`` -> a Hydra experiment file's contents.

    Group choices become ``defaults: [override /env: pendulum]``, an experiment the study ran
    on (``+experiment=paper_normal``) becomes ``defaults: [/experiment/paper_normal]``; values
    become a nested dict, composed after them (``_self_`` last).
    """
    tree: dict = {}
    groups: dict[str, str] = {}
    included: list[str] = []
    for item in overrides:
        key, _, value = item.partition("=")
        key = key.lstrip("+")
        if key.startswith("tracking."):
            continue  # where this machine tracks runs is not part of the experiment
        if key == "experiment":
            # A study run on top of an experiment (``+experiment=paper_normal``): this file
            # includes that one, and its own values come after it.
            included.append(f"/experiment/{value}")
            continue
        if key in CONFIG_GROUPS:
            groups[key] = value
            continue
        _set(tree, key, parse_value(value))
    if groups or included:
        defaults = [*included, *({f"override /{g}": v} for g, v in groups.items())]
        tree = {"defaults": [*defaults, *(["_self_"] if included else [])], **tree}
    return tree


def replay_overrides(row: dict) -> list[str]:
    """The overrides that train ``row``'s trial again. A PBT member's lineage started from
    its first ancestor's values and changed them at each copy: those become the agent
    values and ``train.schedule``."""
    overrides = [o for o in row["overrides"] if not o.lstrip("+").startswith("tracking.")]
    schedule = row.get("schedule")
    if not schedule:
        return overrides
    start, changes = schedule[0], schedule[1:]
    overrides = [o for o in overrides if o.partition("=")[0] not in start]
    overrides += [f"{k}={format_value(v)}" for k, v in start.items() if k != "step"]
    if changes:
        overrides.append(f"train.schedule={schedule_override(changes)}")
    return overrides


def schedule_override(changes: list[dict]) -> str:
    """``[{step: 400, agent.tau: 0.01}]`` as Hydra's override grammar writes it."""
    items = (",".join(f"{k}:{format_value(v)}" for k, v in entry.items()) for entry in changes)
    return "[" + ",".join("{" + item + "}" for item in items) + "]"


def export_best(study: optuna.Study, out: Path, storage_url: str) -> dict:
    """Write the best trial as a Hydra experiment file holding only overrides (for a PBT
    member: its lineage's start values and their schedule, and its final values as tags)."""
    rows = best_table(study, 1)
    if not rows or rows[0]["value"] is None:
        raise UserError(f"study={study.study_name!r} has no completed trial to export yet")
    best = rows[0]
    schedule = best.get("schedule")
    start = schedule[0] if schedule else {}
    # How the study ran here (threads, progress, checkpoint interval, device) is not part of
    # the experiment: a user's machine decides those.
    tree = overrides_to_yaml_tree(
        trial_overrides([o for o in best["overrides"] if o.partition("=")[0] not in start])
    )
    tree.setdefault("tags", {})
    tree["tags"].update({"best_of_study": study.study_name, "best_trial": str(best["trial"])})
    how = ""
    if schedule:
        for key, value in schedule[0].items():
            if key != "step":
                _set(tree, key, value)
        if len(schedule) > 1:
            tree.setdefault("train", {})["schedule"] = schedule[1:]
        final = best.get("final_params") or {}
        tree["tags"]["pbt_final"] = ", ".join(f"{k}={format_value(v)}" for k, v in final.items())
        how = (
            f"# PBT member: its lineage's start values, then train.schedule ({len(schedule) - 1}"
            " change(s)) replays its hyperparameters on a fresh run.\n"
            f"# Final values: {tree['tags']['pbt_final']}\n"
        )
    header = (
        "# @package _global_\n"
        f"# Best trial {best['trial']} of study '{study.study_name}' "
        f"({mask_uri(storage_url)}): value {best['value']:.4g}.\n"
        f"{how}"
        f"# Reproduce: tatd3 train +experiment=best/{out.stem}\n"
    )
    body = yaml.safe_dump(tree, sort_keys=False)
    if out.is_file() and _body(out.read_text()) == body:
        return best  # the same experiment (from another spelling of the storage, say): as is
    atomic_write_text(out, header + body)
    return best


def _body(text: str) -> str:
    """An exported experiment's YAML without its header comments."""
    lines = text.splitlines(keepends=True)
    while lines and lines[0].startswith("#"):
        lines.pop(0)
    return "".join(lines)


def _set(tree: dict, key: str, value) -> None:
    node = tree
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value


def validate_top(
    study: optuna.Study,
    top: int,
    seeds: int,
    make_config: MakeConfig,
    out_dir: Path,
    first_seed: int = 1000,
    extra_overrides: list[str] | None = None,
    test_episodes: int = 0,
    resume: Path | None = None,
    chunk: int = 0,
    command_line: str = "tatd3 best",
    control: str | None = None,
    cluster: tuple[str, int] | None = None,
) -> tuple[list[dict] | None, Path, int]:
    """Retrain the top trials on fresh seeds (:func:`tatd3.sweep.study.fresh_seeds` from
    ``first_seed``), as one population where their configs can share one, and rank them
    (:func:`tatd3.sweep.validation.rank_validation`). ``validation_plan.json`` says what it
    trains: ``resume=<dir>`` continues a killed validation. ``chunk`` > 0 trains at most that
    many runs now, cheapest first (:func:`train_plan`). ``control`` (:func:`control_row`)
    trains on the same seeds: each row then holds its paired difference from it. With
    ``cluster`` (a Ray head's address and CPUs) the population is a task there. Returns the
    ranked rows (None while runs are left), the validation dir and how many runs are left."""
    if resume is not None:
        where = Path(resume)
        plan = _read_plan(where, study.study_name)
        run_overrides = [[*ov, *(extra_overrides or [])] for ov in plan["overrides"]]
    else:
        where, plan, run_overrides = _new_plan(
            study, top, seeds, make_config, out_dir, first_seed, extra_overrides, test_episodes,
            control,
        )  # fmt: skip
    # A run another compare or validation finished serves this one (the plan says which).
    reused = plan.get("reused") or [None] * len(plan["dirs"])
    dirs = [Path(r) if r else where / d for r, d in zip(reused, plan["dirs"], strict=True)]
    try:
        extra, resumed = extra_overrides or [], resume is not None
        if cluster is None:
            from tatd3.sweep.plan_train import train_plan as trainer
        else:
            from tatd3.compare_ray import train_plan_on_ray as trainer
        summaries = trainer(
            where, plan, dirs, make_config, run_overrides, extra, chunk, resumed, command_line
        )
    except KeyboardInterrupt:
        notices.status(_resume_hint(study.study_name, where))
        raise
    left = sum(s is None for s in summaries)
    if left:
        return None, where, left
    budgets = plan.get("frame_budgets") or [0] * len(dirs)
    ranked = rank_validation(study, plan["rows"], dirs, plan["owners"], summaries,
                             plan["test_episodes"], where, budgets)  # fmt: skip
    if plan["control"]:
        compare_table_of(study, plan, dirs, where)
    return ranked, where, 0


def compare_table_of(study: optuna.Study, plan: dict, dirs: list[Path], where: Path) -> str:
    """A validation against a control, in ``tatd3 compare``'s form too: its top trials are
    the arms (``t<trial>``), on the validation's seeds; ``compare.csv`` and ``compare.md``
    beside ``validation.csv``. Returns the verdict."""
    import dataclasses

    from tatd3.compare_report import compare_table, verdict, write_table
    from tatd3.sweep.measures import Measure

    rows, seeds = plan["rows"], plan["seeds"]
    names = ["control" if r["trial"] == CONTROL else f"t{r['trial']}" for r in rows]
    budgets = plan.get("frame_budgets") or [0] * len(dirs)
    cplan = {
        "name": f"{study.study_name}/validate-{plan.get('id') or where.name}",
        "seeds": seeds,
        "arms": {n: plan["overrides"][i * len(seeds)] for i, n in enumerate(names)
                 if n != "control"},
        "measure": dataclasses.asdict(Measure.of(study.user_attrs.get("spec", {}))),
        "threshold": None,
        "sequential": None,
        "runs": [{"arm": names[o], "seed": seeds[k % len(seeds)], "frame_budget": budgets[k]}
                 for k, o in enumerate(plan["owners"])],
    }  # fmt: skip
    table = compare_table(cplan, dirs)
    write_table(where, table, cplan)
    return verdict(table, cplan)


def _new_plan(
    study: optuna.Study,
    top: int,
    seeds: int,
    make_config: MakeConfig,
    out_dir: Path,
    first_seed: int,
    extra_overrides: list[str] | None,
    test_episodes: int,
    control: str | None = None,
) -> tuple[Path, dict, list[list[str]]]:
    """A new validation of the top trials: its dir, its ``validation_plan.json`` (written)
    and each run's overrides."""
    from tatd3.checkpoint import write_json
    from tatd3.population import check_shared, new_population_id

    rows = [r for r in best_table(study, top) if r["value"] is not None]
    if control:
        rows.append(control_row(rows[0], control))
    vid = new_population_id()
    where = out_dir / study.study_name / f"validate-{vid}"
    seed_range = fresh_seeds(study, seeds, first_seed)
    runs = [(i, row, seed) for i, row in enumerate(rows) for seed in seed_range]
    run_overrides = [
        _validation_overrides(study.study_name, row, seed, extra_overrides) for _, row, seed in runs
    ]
    configs = _run_configs(make_config, run_overrides, [row for _, row, _ in runs])
    try:
        check_shared(configs)
        together = len(configs) > 1
    except UserError:
        together = False  # e.g. a population=1 sweep over hidden sizes
    plan = _plan(study.study_name, vid, rows, runs, run_overrides, configs, seed_range)
    plan.update(control=control, together=together, test_episodes=test_episodes)
    plan["keys"], plan["reused"] = _served(configs, runs, where, test_episodes)
    where.mkdir(parents=True, exist_ok=True)
    write_json(where / PLAN, plan)
    return where, plan, run_overrides


def _served(configs: list, runs: list, where: Path, test_episodes: int) -> tuple[list, list]:
    """Each run's key, as ``tatd3 compare`` keys runs, and the finished run that serves it
    (:func:`tatd3.run_index.reuse`), where it holds what the validation reads: its summary, and
    with test episodes its final and best policies or that test already made."""
    from tatd3.run import RunPaths
    from tatd3.run_index import reuse

    served = reuse(configs, [seed for _, _, seed in runs],
                   [where / _run_dir_name(row, seed) for _, row, seed in runs])  # fmt: skip

    def whole(found: str | None) -> bool:
        if found is None or not test_episodes:
            return found is not None
        paths, tests = RunPaths(Path(found)), Path(found) / TESTS
        if tests.is_file():
            return json.loads(tests.read_text()).get("episodes") == test_episodes
        return paths.final.is_file() and paths.best.is_file()

    return [k for k, _ in served], [f if whole(f) else None for _, f in served]


def _validation_overrides(
    study_name: str, row: dict, seed: int, extra_overrides: list[str] | None
) -> list[str]:
    """What makes the validation run of ``row``'s config on ``seed``."""
    return [
        # Stored overrides are masked: tracking comes from this command.
        *replay_overrides(row),
        *(extra_overrides or []),
        f"train.seed={seed}",
        "train.progress=false",
        f"+tags.validate_of={study_name}",
        f"+tags.validate_trial={row['trial']}",
    ]


def _plan(study_name, vid, rows, runs, run_overrides, configs, seed_range) -> dict:
    """``validation_plan.json``'s runs: names, dirs, owners, what makes each again, costs."""
    return {
        "study": study_name,
        "id": vid,
        "rows": rows,
        "dirs": [_run_dir_name(row, seed) for _, row, seed in runs],
        "names": [f"{study_name}/validate-t{row['trial']}-s{seed}" for _, row, seed in runs],
        "owners": [i for i, _, _ in runs],
        # What makes each run again (the runs of later chunks, a sequential validation's
        # runs not started yet); the tracking URI is not kept: it comes from the command.
        "overrides": [
            [o for o in ov if not o.lstrip("+").startswith("tracking.")] for ov in run_overrides
        ],
        # Per run, batch size x agent steps: what its updates cost, for chunk=.
        "costs": [c.agent.batch_size * c.train.total_steps for c in configs],
        # Per run, where frames_to_threshold censors (tatd3.sweep.measures.frame_budget).
        "frame_budgets": [frame_budget(c) for c in configs],
        "seeds": seed_range,  # none of them a seed a trial of the study trained on
    }


def _run_configs(make_config: MakeConfig, overrides: list[list[str]], rows: list[dict]) -> list:
    """Each run's config; a control that does not make one is named in the line."""
    configs = []
    for ov, row in zip(overrides, rows, strict=True):
        try:
            configs.append(make_config(ov))
        except UserError as exc:
            if row["trial"] != CONTROL:
                raise
            raise UserError(f"control={row['control']!r} does not make a run: {exc}") from None
    return configs


def _run_dir_name(row: dict, seed: int) -> str:
    if row["trial"] == CONTROL:
        return f"control_s{seed}"
    return f"trial_{row['trial']:04d}_s{seed}"


def _resume_hint(study_name: str, where: Path) -> str:
    return (
        f"tatd3 best: validation stopped; continue it with: tatd3 best study={study_name} "
        f"validate=true resume={where}"
    )


def _read_plan(where: Path, study_name: str) -> dict:
    import json

    path = where / PLAN
    if not path.is_file():
        raise UserError(
            f"resume={str(where)!r} has no {PLAN}; allowed: a validation dir that "
            f"tatd3 best validate=true made (runs/sweeps/{study_name}/validate-<id>)"
        )
    plan = json.loads(path.read_text())
    if plan.get("study") != study_name:
        raise UserError(
            f"resume={str(where)!r} validates study {plan.get('study')!r}, not {study_name!r}; "
            f"allowed: study={plan.get('study')}"
        )
    return plan
