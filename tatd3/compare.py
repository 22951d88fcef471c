"""``tatd3 compare``: configs against a control on the same seeds, fixed before any look, with
finished runs reused and an answer that says how sure it is (:mod:`tatd3.compare_stats`).

    tatd3 compare arms.noise02="agent.exploration_noise=0.2" arms.td3=paper_normal_td3_untuned \\
        control=paper_normal_untuned seeds=10

Each arm and the control is an experiment (``conf/experiment/<name>.yaml``) or a quoted list
of overrides; an arm of overrides is a change to the control (``noise02`` is the control with
exploration noise 0.2), an arm that names an experiment stands alone. The overrides after
them apply to every arm (``train.max_episodes=200``, say). The seeds are
``first_seed .. first_seed + seeds - 1`` and are written to the plan
(``<out>/<name>/compare_plan.json``) before anything trains; a later compare of the same
``name`` may add arms or seeds, never take them away or change them.

A run is reused, not trained again, where a finished run (its ``summary.json`` and the
resolved ``config.yaml`` beside it) under ``runs/`` or ``experiments/results/`` has the same
key: the hash of its resolved config less the seed and the keys that change nothing it
computes (:data:`BOOKKEEPING`), its seed, and its precision (resolved: ``auto`` is what the
run trained in). What is left trains as one population where the configs can share one
(else one after another), resumable: running the command again goes on from the
checkpoints.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shlex
from pathlib import Path

from tatd3 import command, notices
from tatd3.config import flatten, from_dict, to_dict
from tatd3.errors import UserError

PLAN = "compare_plan.json"
KEYS = {
    "control": "",
    "seeds": 0,
    "first_seed": 2000,
    "measure": "",
    "threshold": "",
    "name": "compare",
    "out": "runs/compare",
    "plan_only": False,
}
MEASURES = ("train_mean_at_episode", "last_k_mean", "best", "final", "eval_auc")
# Keys that change how a run is kept or shown, not what it computes: left out of its key.
BOOKKEEPING = ("train.seed", "train.seeds", "train.checkpoint_every", "train.keep_eval_policies",
               "train.threads", "train.progress", "train.log_every", "tracking.", "tags",
               "resume", "population")  # fmt: skip
SEARCHED = ("runs", "experiments/results")


def cmd_compare(args: list[str], command_line: str = "tatd3 compare") -> int:
    """tatd3 compare arms.<name>=<experiment or "k=v ..."> ... control=<experiment or
    "k=v ..."> seeds=N [first_seed=2000 measure= threshold= name=compare out=runs/compare
    plan_only=false] [overrides for every arm]

    plan_only=true writes the plan and says what is reused and what would train, and trains
    nothing (the table too, where nothing is left to train)."""
    if any(a in ("-h", "--help") for a in args):
        print(cmd_compare.__doc__)
        return 0
    opts, arms, common = _parse(args)
    plan, where = _plan(opts, arms, common)
    dirs = [Path(r["reused"]) if r["reused"] else where / r["dir"] for r in plan["runs"]]
    todo = [i for i, d in enumerate(dirs) if not (d / "summary.json").is_file()]
    reused = sum(r["reused"] is not None for r in plan["runs"])
    shown = f"{reused} reused, {len(plan['runs']) - reused - len(todo)} done, {len(todo)} to train"
    n = len(plan["arms"])
    print(f"compare {opts['name']!r}: {n} arm{'s' * (n != 1)} and the control x seeds "
          f"{_seed_text(plan['seeds'])} ({shown}); plan in {where / PLAN}", flush=True)  # fmt: skip
    if todo and opts["plan_only"]:
        print("plan_only=true: nothing trained; to train: "
              + ", ".join(plan["runs"][i]["dir"] for i in todo))  # fmt: skip
        return 0
    if todo:
        _train(plan, where, dirs, todo, command_line)
    table = compare_table(plan, dirs)
    _write(where, table, plan)
    config = command.load_config(plan["runs"][0]["overrides"])
    if config.tracking.enabled:
        _log_compare(config.tracking.uri, plan, table, where)
    _print_table(table, plan, where)
    return 0


def _train(plan: dict, where: Path, dirs: list[Path], todo: list[int], command_line: str) -> None:
    """Train the plan's runs ``todo``: a population in progress (a compare killed before)
    goes on first; what is left after it (arms added since) trains next."""
    # Torch comes in here, after the last refusal.
    from tatd3.process import interrupt_on_signals
    from tatd3.sweep.export import train_plan

    interrupt_on_signals(checkpoint=True)
    try:
        while todo:
            sub = _training_plan(plan, todo)
            run_overrides = [plan["runs"][i]["overrides"] for i in todo]
            train_plan(where, sub, [dirs[i] for i in todo], command.load_config,
                       run_overrides, [], 0, (where / "population.json").is_file(),
                       command_line)  # fmt: skip
            left = [i for i in todo if not (dirs[i] / "summary.json").is_file()]
            if left == todo:
                raise RuntimeError(f"compare: runs {left} did not finish")
            todo = left
    except KeyboardInterrupt:
        notices.status(f"tatd3 compare: stopped; it goes on with the same command ({where})")
        raise


def _log_compare(uri: str, plan: dict, table: list[dict], where: Path) -> None:
    """The compare's own run, in its experiment beside the runs it trained: the table as
    artifacts, each arm's mean and difference as metrics, the verdict as a tag."""
    from tatd3.tracking_store import get_or_create_experiment, mlflow_client

    client = mlflow_client(uri)
    exp = get_or_create_experiment(client, uri, f"compare-{plan['name']}")
    run = client.create_run(exp, run_name=f"compare-{plan['name']}",
                            tags={"role": "compare", "verdict": verdict(table, plan)})  # fmt: skip
    run_id = run.info.run_id
    for row in table:
        client.log_metric(run_id, f"{row['arm']}/mean", row["mean"])
        if "diff" in row:
            client.log_metric(run_id, f"{row['arm']}/diff", row["diff"])
    for name in ("compare.csv", "compare.md", PLAN):
        client.log_artifact(run_id, str(where / name))
    client.set_terminated(run_id, "FINISHED")


# --------------------------------------------------------------------------- the command line
def _parse(args: list[str]) -> tuple[dict, dict[str, list[str]], list[str]]:
    """The options, the arms (name -> overrides, the control as ``control``) and the
    overrides for every arm; every arm checked to compose."""
    arms: dict[str, list[str]] = {}
    rest = []
    for arg in args:
        key, sep, value = arg.partition("=")
        if key.startswith("arms.") and sep:
            name = key.removeprefix("arms.")
            if not name or not name.replace("_", "").replace("-", "").isalnum():
                raise UserError(f"{key}= is invalid; allowed: arms.<letters, digits, _ or ->=")
            arms[name] = _arm(key, value)
        else:
            rest.append(arg)
    opts, common = command.split_options(rest, KEYS, "compare")
    if not arms:
        raise UserError('compare needs at least one arms.<name>=<experiment or "k=v ...">')
    if not opts["control"]:
        raise UserError('compare needs control=<experiment or "k=v ...">')
    if opts["seeds"] < 2:
        raise UserError(f"seeds={opts['seeds']} is invalid; allowed: an integer >= 2")
    if opts["first_seed"] < 0:
        raise UserError(f"first_seed={opts['first_seed']} is invalid; allowed: an integer >= 0")
    if opts["measure"] and opts["measure"] not in MEASURES:
        raise UserError(f"measure={opts['measure']!r} is invalid; allowed: {', '.join(MEASURES)}")
    if opts["threshold"]:
        try:
            opts["threshold"] = float(opts["threshold"])
        except ValueError:
            bad = opts["threshold"]
            raise UserError(f"threshold={bad!r} is invalid; allowed: a number") from None
    if not all(c.isalnum() or c in "_-." for c in opts["name"]):
        raise UserError(f"name={opts['name']!r} is invalid; allowed: letters, digits, _ - .")
    control = _arm("control", opts["control"])
    # An arm of overrides is a change to the control (its experiment included); an arm that
    # names an experiment (alone, or +experiment= among its overrides) stands on its own.
    arms = {name: a if any(o.startswith("+experiment=") for o in a) else [*control, *a]
            for name, a in arms.items()}  # fmt: skip
    return opts, {**arms, "control": control}, common


def _arm(key: str, value: str) -> list[str]:
    """An arm's overrides: ``+experiment=<name>`` for an experiment, else its own list."""
    if "=" in value:
        return shlex.split(value)
    command.check_experiment(key, value)
    return [f"+experiment={value}"]


# --------------------------------------------------------------------------- the plan
def _plan(opts: dict, arms: dict[str, list[str]], common: list[str]) -> tuple[dict, Path]:
    """The compare's plan: the one it wrote before (with any new arms or seeds added), or a
    new one; every run with its key, and the finished run that serves it where there is one.
    Refused in one line, before anything is written: an arm that does not compose, a measure
    its budget cannot reach, a changed arm or measure, fewer seeds than planned."""
    where = Path(opts["out"]) / opts["name"]
    seeds = list(range(opts["first_seed"], opts["first_seed"] + opts["seeds"]))
    old = _read(where)
    if old is not None:  # the arms planned before stay in, after the control
        arms = {**old["arms"], **arms}
        arms["control"] = arms.pop("control")
    configs = {}
    for name, overrides in arms.items():
        try:
            config = command.load_config([*overrides, *common])
        except UserError as exc:
            raise UserError(f"{_key(name)} does not make a run: {exc}") from None
        configs[name] = config
    measure = _measure(opts, next(iter(configs.values())))
    for name, config in configs.items():
        measure.check_reachable(config, _key(name))
    if old is not None:
        _refuse_changes(old, arms, common, seeds, measure, opts)
    plan = {
        "name": opts["name"],
        "seeds": seeds,
        "arms": {k: v for k, v in arms.items() if k != "control"},
        "control": arms["control"],
        "common": common,
        "measure": dataclasses.asdict(measure),
        "threshold": opts["threshold"] if opts["threshold"] != "" else None,
        "runs": _runs(opts["name"], arms, configs, common, seeds, where),
    }
    from tatd3.checkpoint import write_json

    where.mkdir(parents=True, exist_ok=True)
    write_json(where / PLAN, plan)
    return plan, where


def _key(name: str) -> str:
    """The command-line key of an arm (``control`` for the control)."""
    return "control" if name == "control" else f"arms.{name}"


def _runs(compare: str, arms: dict, configs: dict, common: list, seeds: list, where: Path) -> list:
    """Every run of the plan (arm by arm, seed by seed): its key, its folder here, its
    overrides, and the finished run elsewhere that serves it, if one does."""
    from tatd3.agent import resolve_device
    from tatd3.process import native_bf16, resolve_precision

    native = native_bf16()
    index = finished_runs([Path(p) for p in SEARCHED])
    runs = []
    for name, config in configs.items():
        device = resolve_device(config.device).type
        precision = resolve_precision(config.agent.precision, device, native)
        for seed in seeds:
            key = run_key(to_dict(config), seed, precision)
            here = where / f"{name}_s{seed}"
            found = index.get(key)
            if found is not None and Path(found).resolve() == here.resolve():
                found = None  # this compare's own run: trained here, not reused
            runs.append({
                "arm": name, "seed": seed, "key": key, "dir": f"{name}_s{seed}",
                "reused": found,
                "overrides": [*arms[name], *common, f"train.seed={seed}", "train.progress=false",
                              f"tracking.experiment=compare-{compare}",
                              f"+tags.compare={compare}", f"+tags.compare_arm={name}"],
            })  # fmt: skip
    return runs


def _measure(opts: dict, config):
    """The measure: ``measure=``, by default the training mean at the last episode where the
    budget is in episodes (the seed paper's), else the mean of the last 3 evaluations."""
    from tatd3.sweep.measures import Measure

    aggregate = opts["measure"] or (
        "train_mean_at_episode" if config.train.max_episodes else "last_k_mean"
    )
    if aggregate == "train_mean_at_episode":
        if not config.train.max_episodes:
            raise UserError(
                "measure=train_mean_at_episode needs train.max_episodes=<N> (a step budget "
                "cannot promise that episode)"
            )
        measure = Measure(aggregate=aggregate, episode=config.train.max_episodes)
    else:
        measure = Measure(aggregate=aggregate)
    measure.check("compare")
    return measure


def _read(where: Path) -> dict | None:
    path = where / PLAN
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        raise UserError(f"{path} is not a compare plan (damaged)") from None


def _refuse_changes(old: dict, arms: dict, common: list, seeds: list, measure, opts) -> None:
    """A compare goes on as it was planned: new arms and seeds may join, nothing changes."""
    where = f"compare {opts['name']!r} ({Path(opts['out']) / opts['name'] / PLAN})"
    allowed = "allowed: the same arms, control, overrides and measure, or a new name="
    if old["control"] != arms["control"] or old["common"] != common:
        raise UserError(f"{where} was planned with another control or overrides; {allowed}")
    for name, overrides in old["arms"].items():
        if name in arms and arms[name] != overrides:
            raise UserError(f"{where}: arms.{name} was planned as {overrides}; {allowed}")
    if old["measure"] != dataclasses.asdict(measure):
        raise UserError(f"{where} was planned with another measure; {allowed}")
    if seeds[0] != old["seeds"][0] or len(seeds) < len(old["seeds"]):
        raise UserError(
            f"{where} planned seeds {_seed_text(old['seeds'])}; allowed: first_seed="
            f"{old['seeds'][0]} and seeds={len(old['seeds'])} or more (seeds are added, "
            "never taken away)"
        )


def _training_plan(plan: dict, todo: list[int]) -> dict:
    """What :func:`tatd3.sweep.export.train_plan` reads of a plan, for the runs to train."""
    from tatd3.population import check_shared, new_population_id

    configs = [command.load_config(plan["runs"][i]["overrides"]) for i in todo]
    try:
        check_shared(configs)
        together = len(configs) > 1
    except UserError:
        together = False  # arms that differ in a shape: one after another
    return {
        "id": new_population_id(),
        "together": together,
        "names": [f"{plan['name']}/{plan['runs'][i]['dir']}" for i in todo],
        "costs": [c.agent.batch_size * c.train.total_steps for c in configs],
        "test_episodes": 0,
    }


# --------------------------------------------------------------------------- reuse
def run_key(raw: dict, seed: int, precision: str) -> str:
    """What makes two runs the same run: their resolved config less :data:`BOOKKEEPING`,
    their seed and their precision, hashed."""
    flat = flatten(to_dict(from_dict(raw)))  # a saved config's missing keys: their defaults
    kept = {k: v for k, v in flat.items() if not k.startswith(BOOKKEEPING)}
    kept["agent.precision"] = precision
    text = json.dumps({"config": kept, "seed": seed}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def finished_runs(roots: list[Path]) -> dict[str, str]:
    """Every finished run under ``roots`` (a ``summary.json`` with its resolved
    ``config.yaml``) by its :func:`run_key`; a config this version cannot read is skipped."""
    import yaml

    index: dict[str, str] = {}
    for root in roots:
        if not root.is_dir():
            continue
        for summary in sorted(root.rglob("summary.json")):
            config = summary.with_name("config.yaml")
            if not config.is_file():
                continue
            try:
                raw = yaml.safe_load(config.read_text())
                seed = int(raw["train"]["seed"])
                key = run_key(raw, seed, raw["agent"]["precision"])
            except (UserError, KeyError, TypeError, ValueError, yaml.YAMLError):
                continue
            index.setdefault(key, str(summary.parent))
    return index


# --------------------------------------------------------------------------- the table
def run_value(measure, run_dir: Path) -> float:
    """The measure of one finished run, from its summary (or, for a published run whose
    summary kept no returns, its ``episodes.csv``)."""
    from tatd3.progress import Progress

    summary = json.loads((run_dir / "summary.json").read_text())
    if summary.get("episode_returns") is None and (run_dir / "episodes.csv").is_file():
        import pandas as pd

        summary["episode_returns"] = pd.read_csv(run_dir / "episodes.csv")["return"].tolist()
    return float(measure.final(Progress.of_summary(summary), 0))


def compare_table(plan: dict, dirs: list[Path]) -> list[dict]:
    """One row per arm (the control last): its values per seed, mean, IQM, median, success
    rate, and against the control the difference of means with its bootstrap interval, the
    paired t interval where pairing helps, the probability of improvement, Fisher's test."""
    import numpy as np

    from tatd3 import compare_stats as cs
    from tatd3.sweep.measures import Measure

    measure = Measure(**plan["measure"])
    sign = -1.0 if measure.direction == "minimize" else 1.0
    values: dict[str, dict[int, float]] = {}
    for run, d in zip(plan["runs"], dirs, strict=True):
        values.setdefault(run["arm"], {})[run["seed"]] = run_value(measure, d)
    threshold = plan["threshold"]
    control = [values["control"][s] for s in plan["seeds"]]
    rows = []
    for arm in [*plan["arms"], "control"]:
        mine = [values[arm][s] for s in plan["seeds"]]
        row = {"arm": arm, "seeds": len(mine), "mean": float(np.mean(mine)),
               "iqm": cs.iqm(mine), "median": float(np.median(mine))}  # fmt: skip
        if threshold is not None:
            wins = sum(sign * v >= sign * threshold for v in mine)
            row["success"] = f"{wins}/{len(mine)}"
            row["success_rate"] = wins / len(mine)
        if arm != "control":
            row["diff"] = row["mean"] - float(np.mean(control))
            row["diff_low"], row["diff_high"] = cs.bootstrap_diff(mine, control)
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
        row["values"] = " ".join(f"{s}:{values[arm][s]:.1f}" for s in plan["seeds"])
        rows.append(row)
    return rows


def verdict(table: list[dict], plan: dict) -> str:
    """Which arms beat the control: those whose bootstrap interval of the difference lies
    wholly on the better side of 0."""
    minimize = plan["measure"]["direction"] == "minimize"
    arms = [r for r in table if r["arm"] != "control"]
    won = [r["arm"] for r in arms if (r["diff_high"] < 0 if minimize else r["diff_low"] > 0)]
    lost = [r["arm"] for r in arms if (r["diff_low"] > 0 if minimize else r["diff_high"] < 0)]
    n = len(plan["seeds"])
    text = (f"{', '.join(won)} beat the control" if won else "No arm beat the control") + (
        f" on {n} seeds (95% stratified bootstrap interval of the difference of means)"
    )
    if lost:
        text += f"; {', '.join(lost)} did worse"
    return text + "."


def _write(where: Path, table: list[dict], plan: dict) -> None:
    import pandas as pd

    from tatd3.analysis import markdown_table
    from tatd3.checkpoint import atomic_write_text

    frame = pd.DataFrame(table)
    atomic_write_text(where / "compare.csv", frame.to_csv(index=False))
    text = [f"# compare {plan['name']}", "", f"Measure: {_measure_name(plan)}; seeds "
            f"{_seed_text(plan['seeds'])}, planned before training.", "",
            markdown_table(frame, digits=2), "", verdict(table, plan), ""]  # fmt: skip
    atomic_write_text(where / "compare.md", "\n".join(text))


def _measure_name(plan: dict) -> str:
    from tatd3.sweep.measures import Measure

    return Measure(**plan["measure"]).name()


def _seed_text(seeds: list[int]) -> str:
    contiguous = seeds == list(range(seeds[0], seeds[0] + len(seeds)))
    return f"{seeds[0]}-{seeds[-1]}" if contiguous else ", ".join(map(str, seeds))


def _print_table(table: list[dict], plan: dict, where: Path) -> None:
    def show(v, fmt="{:.1f}"):
        return fmt.format(v) if v is not None else "-"

    print(f"\n{_measure_name(plan)}, seeds {_seed_text(plan['seeds'])}")
    print(f"{'arm':>12}  {'mean':>8}  {'IQM':>8}  {'median':>8}  {'success':>7}  "
          f"{'- control':>9}  {'95% bootstrap':<20}  {'P(better)':>9}")  # fmt: skip
    for r in table:
        interval = f"[{r['diff_low']:.1f}, {r['diff_high']:.1f}]" if "diff_low" in r else ""
        print(f"{r['arm']:>12}  {r['mean']:>8.1f}  {r['iqm']:>8.1f}  {r['median']:>8.1f}  "
              f"{r.get('success', '-'):>7}  {show(r.get('diff'), '{:+.1f}'):>9}  "
              f"{interval:<20}  {show(r.get('p_improvement'), '{:.2f}'):>9}")  # fmt: skip
    print(f"\n{verdict(table, plan)}\n(compare.csv and compare.md in {where})")
