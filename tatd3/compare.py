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
key (:mod:`tatd3.run_index`): the hash of its resolved config less the seed and the keys
that change nothing it computes, its seed, and its precision (resolved: ``auto`` is what
the run trained in). What is left trains as populations, one per core, each run with those
it can share a population with (arms that differ in a key members share, ``train.utd`` say,
train one population after another; :mod:`tatd3.compare_train`), resumable: running the
command again goes on from the checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
from pathlib import Path

from tatd3 import command
from tatd3.compare_report import (
    compare_table,
    measure_values,
    print_table,
    seed_text,
    verdict,
    write_table,
)
from tatd3.compare_train import train_runs, unfinished
from tatd3.errors import UserError
from tatd3.run_index import computed, reuse
from tatd3.spawned import check_workers

PLAN = "compare_plan.json"
KEYS = {
    "control": "",
    "seeds": "",
    "max_seeds": 0,
    "block": 5,
    "first_seed": 2000,
    "measure": "",
    "threshold": "",
    "name": "compare",
    "out": "runs/compare",
    "plan_only": False,
    "workers": "auto",
    "launcher": "local",
    "ray.address": "auto",
}
MEASURES = ("train_mean_at_episode", "last_k_mean", "best", "final", "eval_auc")
# The measures that say where a seed got to, which a success (at or above threshold=) reads.
SUCCESS_MEASURES = MEASURES[:4]


def cmd_compare(args: list[str], command_line: str = "tatd3 compare") -> int:
    """tatd3 compare arms.<name>=<experiment or "k=v ..."> ... control=<experiment or
    "k=v ..."> seeds=N|auto [max_seeds= block=5 first_seed=2000 measure= threshold=
    name=compare out=runs/compare plan_only=false workers=auto launcher=local
    ray.address=auto] [overrides for every arm]

    workers=N trains what is left as N populations, a process each (auto: one per core at
    the runs' train.threads; 1: one population in this process). launcher=ray makes each
    population a task on the Ray cluster at ray.address= (auto: $RAY_ADDRESS, or the one
    this machine started), training in out=, a folder every node mounts at the same path.
    seeds=auto max_seeds=M block=K adds blocks of K seeds (of the M planned) and stops each
    arm when it is told apart from the control or cannot be by M seeds. plan_only=true writes
    the plan and says what is reused and what would train, and trains nothing (the table
    too, where nothing is left to train)."""
    if any(a in ("-h", "--help") for a in args):
        print(cmd_compare.__doc__)
        return 0
    opts, arms, common = _parse(args)
    from tatd3 import compare_ray

    # The control's config: the tracking store every node's tasks would log to.
    with compare_ray.cluster(opts, lambda: command.load_config([*arms["control"], *common])) as on:
        return _compare(opts, arms, common, command_line, on)


def _compare(opts: dict, arms: dict, common: list[str], command_line: str, cluster) -> int:
    """The plan, its runs trained (here, or on ``cluster``), and the table."""
    plan, where = _plan(opts, arms, common)
    dirs = [Path(r["reused"]) if r["reused"] else where / r["dir"] for r in plan["runs"]]
    stops = None
    if plan["sequential"]:
        stops = _looks(plan, where, dirs, command_line, opts, cluster)
        if stops is None:
            return 0
    else:
        _fixed(plan, where, dirs, command_line, opts, cluster)
        if opts["plan_only"] and unfinished(dirs, range(len(dirs))):
            return 0
    table = compare_table(plan, dirs, stops)
    write_table(where, table, plan)
    config = command.load_config(plan["runs"][0]["overrides"])
    if config.tracking.enabled:
        _log_compare(config.tracking.uri, plan, table, where)
    print_table(table, plan, where)
    return 0


def _nothing_trained(plan: dict, todo: list[int]) -> None:
    print("plan_only=true: nothing trained; to train: "
          + ", ".join(plan["runs"][i]["dir"] for i in todo))  # fmt: skip


def _announce(plan: dict, where: Path, dirs: list[Path], todo: list[int], look: str = "") -> None:
    """The compare's first line: its arms and seeds, what is reused, done, left to train."""
    reused = sum(r["reused"] is not None for r in plan["runs"])
    trained = sum(1 for r, d in zip(plan["runs"], dirs, strict=True)
                  if r["reused"] is None and (d / "summary.json").is_file())  # fmt: skip
    shown = f"{reused} reused, {trained} done, {len(todo)} to train{look}"
    n = len(plan["arms"])
    print(f"compare {plan['name']!r}: {n} arm{'s' * (n != 1)} and the control x seeds "
          f"{seed_text(plan['seeds'])} ({shown}); plan in {where / PLAN}", flush=True)  # fmt: skip


def _fixed(
    plan: dict, where: Path, dirs: list[Path], command_line: str, opts: dict, cluster
) -> None:
    """``seeds=N``: every run of the plan, trained now unless ``plan_only``."""
    todo = unfinished(dirs, range(len(dirs)))
    _announce(plan, where, dirs, todo)
    if todo and opts["plan_only"]:
        _nothing_trained(plan, todo)
        return
    if todo:
        train_runs(plan, where, dirs, todo, command_line, opts["workers"], cluster)


def _looks(
    plan: dict, where: Path, dirs: list[Path], command_line: str, opts: dict, cluster
) -> dict[str, dict] | None:
    """``seeds=auto``: look after every block of seeds, in the plan's seed order, and stop
    each arm by the plan's written rule (:func:`tatd3.compare_stats.sequential_decision`);
    the control trains on while any arm does. Each look is recomputed from the finished runs
    (a resumed compare makes the same decisions) and written to the plan. Returns, per arm,
    the seeds it got, the look it stopped at and why; None where ``plan_only`` stops first."""
    from tatd3.checkpoint import write_json
    from tatd3.compare_stats import sequential_decision
    from tatd3.sweep.measures import Measure

    rule, seeds = plan["sequential"], plan["seeds"]
    measure = Measure(**plan["measure"])
    stops: dict[str, dict] = {}
    looks, n = [], 0
    while len(stops) < len(plan["arms"]):
        n = min(n + rule["block"], rule["max_seeds"])
        running = {a for a in plan["arms"] if a not in stops} | {"control"}
        need = [i for i, r in enumerate(plan["runs"])
                if r["arm"] in running and r["seed"] in seeds[:n]]  # fmt: skip
        todo = unfinished(dirs, need)
        _announce(plan, where, dirs, todo, f" for look {len(looks) + 1} at {n} seeds")
        if todo and opts["plan_only"]:
            _nothing_trained(plan, todo)
            return None
        if todo:
            train_runs(plan, where, dirs, todo, command_line, opts["workers"], cluster)
        values = measure_values(plan, dirs, measure, need)
        look = {"look": len(looks) + 1, "seeds": n, "arms": {}}
        control = [values["control"][s] for s in seeds[:n]]
        for arm in sorted(running - {"control"}, key=list(plan["arms"]).index):
            mine = [values[arm][s] for s in seeds[:n]]
            why, low, high = sequential_decision(
                mine, control, rule["level"], rule["max_seeds"], measure.direction != "minimize"
            )
            look["arms"][arm] = {"low": low, "high": high, "stop": why}
            if why is not None:
                stops[arm] = {"seeds": n, "look": look["look"], "stop": why}
        looks.append(look)
    plan["looks"] = looks
    write_json(where / PLAN, plan)
    return stops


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
    _check_seeds(opts)
    opts["workers"] = check_workers(opts["workers"])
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


def _check_seeds(opts: dict) -> None:
    """``seeds=N``, or ``seeds=auto max_seeds=M block=K`` (sequential); ``opts["seeds"]``
    becomes the number of seeds planned (M where sequential)."""
    seeds, allowed = str(opts["seeds"]), "allowed: an integer >= 2, or auto with max_seeds="
    if seeds == "auto":
        if opts["max_seeds"] < 2:
            got = f"max_seeds={opts['max_seeds']}" if opts["max_seeds"] else "no max_seeds="
            raise UserError(f"seeds=auto needs max_seeds=<an integer >= 2> ({got} given)")
        if not 2 <= opts["block"] <= opts["max_seeds"]:
            raise UserError(
                f"block={opts['block']} is invalid; allowed: 2 to max_seeds={opts['max_seeds']}"
            )
        opts["seeds"], opts["sequential"] = opts["max_seeds"], True
        return
    if not seeds.lstrip("-").isdigit() or int(seeds) < 2:
        raise UserError(f"seeds={seeds or '(none)'} is invalid; {allowed}")
    if opts["max_seeds"]:
        raise UserError(f"max_seeds={opts['max_seeds']} needs seeds=auto; allowed: one of them")
    opts["seeds"], opts["sequential"] = int(seeds), False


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
    if opts["threshold"] != "" and measure.aggregate not in SUCCESS_MEASURES:
        raise UserError(
            f"threshold={opts['threshold']:g} needs a measure that a seed reaches or not; "
            f"allowed with measure={measure.aggregate} (an area, no point of the run): none; "
            f"measures for a success rate: {', '.join(SUCCESS_MEASURES)}"
        )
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
        "sequential": _sequential_rule(opts),
        "runs": _runs(opts["name"], arms, configs, common, seeds, where),
    }
    from tatd3.checkpoint import write_json

    where.mkdir(parents=True, exist_ok=True)
    write_json(where / PLAN, plan)
    return plan, where


def _sequential_rule(opts: dict) -> dict | None:
    """The stopping rule a sequential compare writes down before its first look."""
    if not opts["sequential"]:
        return None
    from tatd3.compare_stats import look_level

    looks = -(-opts["max_seeds"] // opts["block"])
    return {"max_seeds": opts["max_seeds"], "block": opts["block"], "looks": looks,
            "alpha": 0.05, "level": look_level(looks),
            "bound": f"Bonferroni across {looks} planned looks"}  # fmt: skip


def _key(name: str) -> str:
    """The command-line key of an arm (``control`` for the control)."""
    return "control" if name == "control" else f"arms.{name}"


def _runs(compare: str, arms: dict, configs: dict, common: list, seeds: list, where: Path) -> list:
    """Every run of the plan (arm by arm, seed by seed): its key, its folder here, its
    overrides, and the finished run elsewhere that serves it, if one does."""
    names = [(name, seed) for name in configs for seed in seeds]
    served = reuse(
        [configs[name] for name, _ in names],
        [seed for _, seed in names],
        [where / f"{name}_s{seed}" for name, seed in names],
    )
    return [
        {"arm": name, "seed": seed, "key": key, "dir": f"{name}_s{seed}", "reused": found,
         "overrides": [*arms[name], *common, f"train.seed={seed}", "train.progress=false",
                       f"tracking.experiment=compare-{compare}",
                       f"+tags.compare='{compare}'", f"+tags.compare_arm='{name}'"]}
        for (name, seed), (key, found) in zip(names, served, strict=True)
    ]  # fmt: skip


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
    if old["control"] != arms["control"] or computed(old["common"]) != computed(common):
        raise UserError(f"{where} was planned with another control or overrides; {allowed}")
    for name, overrides in old["arms"].items():
        if name in arms and arms[name] != overrides:
            raise UserError(f"{where}: arms.{name} was planned as {overrides}; {allowed}")
    if old["measure"] != dataclasses.asdict(measure):
        raise UserError(f"{where} was planned with another measure; {allowed}")
    threshold = opts["threshold"] if opts["threshold"] != "" else None
    if old.get("threshold") != threshold:
        # A success rate read against a threshold chosen after a look is no test: a new
        # name= reuses every finished run, so another threshold costs no training.
        planned = (
            "no threshold" if old.get("threshold") is None else f"threshold={old['threshold']:g}"
        )
        raise UserError(f"{where} was planned with {planned}; allowed: the same, or a new "
                        "name= (which reuses its finished runs)")  # fmt: skip
    if old.get("sequential") != _sequential_rule(opts):
        raise UserError(f"{where} was planned with another seeds= rule; {allowed}")
    if seeds[0] != old["seeds"][0] or len(seeds) < len(old["seeds"]):
        raise UserError(
            f"{where} planned seeds {seed_text(old['seeds'])}; allowed: first_seed="
            f"{old['seeds'][0]} and seeds={len(old['seeds'])} or more (seeds are added, "
            "never taken away)"
        )
