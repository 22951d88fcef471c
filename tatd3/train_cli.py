"""``tatd3 train`` (one run, ``-m`` multirun, ``resume=``) and ``tatd3 evaluate``.

Each job's config is composed once, with Hydra's compose API, and every job of a multirun
is validated before the first one starts. This module writes what Hydra's own launcher
would: the run directory from ``hydra.run.dir`` (``hydra.sweep.dir/<job number>`` for
``-m``), and ``.hydra/config.yaml``, ``hydra.yaml`` and ``overrides.yaml`` in it, with any
password masked.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import sys
from pathlib import Path

from tatd3 import command
from tatd3.config import Config
from tatd3.errors import UserError
from tatd3.masking import mask_text
from tatd3.run import RunPaths

JOB_LOG = "train.log"
LOG_FORMAT = "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"


# --------------------------------------------------------------------------- run dirs
def write_hydra_files(run_dir: Path, cfg, overrides: list[str]) -> None:
    """``.hydra/`` as Hydra writes it: the job's config, Hydra's config and the task overrides.

    The ``hydra.*`` overrides are in ``hydra.yaml`` (``hydra.overrides.hydra``), as with Hydra.
    """
    from omegaconf import OmegaConf

    from tatd3.checkpoint import atomic_write_text

    job = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    files = {
        "config.yaml": OmegaConf.to_yaml(job),
        "hydra.yaml": OmegaConf.to_yaml(OmegaConf.masked_copy(cfg, ["hydra"])),
        "overrides.yaml": OmegaConf.to_yaml(OmegaConf.create(list(overrides))),
    }
    for name, text in files.items():
        atomic_write_text(RunPaths(run_dir).hydra / name, mask_text(text))


@contextlib.contextmanager
def job_log(run_dir: Path):
    """Log records of the run (MLflow's among them) to ``<run dir>/train.log``."""
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(Path(run_dir) / JOB_LOG)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    root = logging.getLogger()
    root.addHandler(handler)
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        handler.close()


def run_training(
    config: Config, run_dir: Path, resume: bool = False, run_id: str | None = None
) -> dict:
    """Train with tracking as configured (shared by ``train``, ``-m`` jobs and ``resume``)."""
    from tatd3.logger import make_logger
    from tatd3.train import NonFiniteError, train

    logger = make_logger(config, run_dir, run_id=run_id, tags={"command": command.COMMAND_LINE[0]})
    try:
        summary = train(config, run_dir, logger=logger, resume=resume, status=True)
    except NonFiniteError as exc:
        print(f"tatd3: training diverged: {exc} (run {run_dir})", file=sys.stderr)
        raise SystemExit(1) from None
    print(
        f"run {run_dir}: {summary['total_steps']} steps, {summary['episodes']} episodes, "
        f"final eval {summary['final_eval_mean']:.1f}, best {summary['best_eval_mean']:.1f}, "
        f"{summary['steps_per_s']:.0f} steps/s"
    )
    return summary


def run_population(config: Config, population_dir: Path) -> list[dict]:
    """Train the members that ``config`` stands for in one process, one run dir each."""
    from tatd3.logger import make_logger
    from tatd3.population import member_configs, member_dir_name, new_population_id
    from tatd3.train import NonFiniteError, train_population

    members = member_configs(config)
    pop_id = new_population_id()
    dirs = [population_dir / member_dir_name(i, c) for i, c in enumerate(members)]
    loggers = [
        make_logger(
            c,
            d,
            tags={
                "command": command.COMMAND_LINE[0],
                "population": pop_id,
                "member": str(i),
                "run_name": f"pop-{pop_id}/m{i}",
            },
        )
        for i, (c, d) in enumerate(zip(members, dirs, strict=True))
    ]
    try:
        summaries = train_population(members, population_dir, dirs, loggers=loggers, status=True)
    except NonFiniteError as exc:
        print(f"tatd3: training diverged: {exc} (population {population_dir})", file=sys.stderr)
        raise SystemExit(1) from None
    _print_population(population_dir, dirs, summaries)
    return summaries


def resume_population(population_dir: Path, overrides: list[str]) -> list[dict]:
    """Continue a killed population from its last consistent checkpoint."""
    from tatd3.logger import make_logger
    from tatd3.run import RunPaths, load_state, read_population
    from tatd3.train import train_population

    manifest = read_population(population_dir)
    configs, dirs, run_ids = [], [], []
    for entry in manifest["members"]:
        member_dir = population_dir / entry["dir"]
        paths = RunPaths(member_dir)
        path = (
            paths.final if entry["state"] == "finished" else paths.checkpoint_at(manifest["step"])
        )
        state = load_state(path)
        configs.append(resumed_config(state, member_dir, overrides))
        dirs.append(member_dir)
        run_ids.append(state.get("mlflow_run_id"))
    loggers = []
    try:
        for c, d, r in zip(configs, dirs, run_ids, strict=True):
            loggers.append(make_logger(c, d, run_id=r, tags={"command": command.COMMAND_LINE[0]}))
    except BaseException:
        for logger in loggers:  # opened again, but no step taken: each keeps the status it had
            logger.leave()
        raise
    summaries = train_population(
        configs, population_dir, dirs, loggers=loggers, resume=True, status=True
    )
    _print_population(population_dir, dirs, summaries)
    return summaries


def _print_population(population_dir: Path, dirs: list[Path], summaries: list[dict]) -> None:
    print(f"population {population_dir}: {len(dirs)} members")
    for d, s in zip(dirs, summaries, strict=True):
        if s is None:
            print(f"  {d.name}: stopped early")
            continue
        print(
            f"  {d.name}: {s['total_steps']} steps, {s['episodes']} episodes, "
            f"final eval {s['final_eval_mean']:.1f}, best {s['best_eval_mean']:.1f}"
        )


# --------------------------------------------------------------------------- train
def cmd_train(args: list[str]) -> int:
    """``tatd3 train [-m] [key=value ...]`` or ``tatd3 train resume=<run dir>``."""
    from omegaconf import OmegaConf

    from tatd3.process import interrupt_on_signals
    from tatd3.tracking import check_reachable

    if any(a in ("-h", "--help") for a in args):
        return train_help()
    resume = [a for a in args if a.startswith("resume=")]
    if resume:
        return cmd_resume(resume[0].partition("=")[2], [a for a in args if a not in resume])
    multirun = any(a in ("-m", "--multirun") for a in args)
    overrides = [a for a in args if a not in ("-m", "--multirun")]
    jobs = command.expand_multirun(overrides) if multirun else [overrides]
    if multirun:  # each job's number picks its subdir (hydra.sweep.subdir)
        jobs = [[*job, f"hydra.job.num={i}"] for i, job in enumerate(jobs)]
    composed = [command.compose_config(job, with_hydra=True) for job in jobs]
    configs = [command.typed(cfg) for cfg in composed]  # every job is valid, or none runs
    for uri in sorted({c.tracking.uri for c in configs if c.tracking.enabled}):
        check_reachable(uri)
    interrupt_on_signals()
    if multirun:
        # One sweep dir for all jobs: its ${now:} is resolved once, from the first job.
        sweep_dir = Path(composed[0].hydra.sweep.dir)
        from tatd3.checkpoint import atomic_write_text

        atomic_write_text(
            sweep_dir / "multirun.yaml", mask_text(OmegaConf.to_yaml(composed[0], resolve=False))
        )
        dirs = [sweep_dir / str(cfg.hydra.sweep.subdir) for cfg in composed]
    else:
        dirs = [Path(composed[0].hydra.run.dir)]
    from tatd3.population import is_population, member_configs

    for config in configs:
        if is_population(config):
            member_configs(config)  # a key members may not differ in fails before any run
    from tatd3.run import RunLock, holds_run

    if not multirun:
        if not any(o.startswith("hydra.run.dir=") for o in overrides):
            dirs[0] = _unique(dirs[0])  # two runs started in the same second: two names
        elif holds_run(dirs[0]):
            raise UserError(
                f"hydra.run.dir={str(dirs[0])!r} already holds a run; continue it with "
                f"tatd3 train resume={dirs[0]}, or give another hydra.run.dir"
            )
    for d in dirs:
        if multirun and holds_run(d):
            raise UserError(
                f"hydra.sweep.dir job {str(d)!r} already holds a run; allowed: a new dir"
            )
    for cfg, config, job, run_dir in zip(composed, configs, jobs, dirs, strict=True):
        with RunLock(run_dir), job_log(run_dir):
            write_hydra_files(run_dir, cfg, [o for o in job if not o.startswith("hydra.")])
            if is_population(config):
                run_population(config, run_dir)
            else:
                run_training(config, run_dir)
    return 0


def _unique(run_dir: Path) -> Path:
    """Create ``run_dir``, or ``run_dir_2``, ``_3``, ... if taken: the first new one.

    ``mkdir`` is atomic, so two processes that start in the same second get two dirs.
    """
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    n, candidate = 2, run_dir
    while True:
        try:
            candidate.mkdir()
            return candidate
        except FileExistsError:
            candidate = run_dir.with_name(f"{run_dir.name}_{n}")
            n += 1


def cmd_resume(run_dir: str, overrides: list[str]) -> int:
    """``tatd3 train resume=<run dir or population dir> [train.total_steps=N ...]``."""
    from tatd3.process import interrupt_on_signals
    from tatd3.run import is_population, load_state
    from tatd3.train import latest_checkpoint

    path = Path(run_dir)
    if not path.is_dir():
        raise UserError(f"resume={run_dir!r} is not a directory")
    from tatd3.run import RunLock

    if is_population(path):
        interrupt_on_signals()
        with RunLock(path), job_log(path):
            resume_population(path, overrides)
        return 0
    state = load_state(latest_checkpoint(path))
    config = resumed_config(state, path, overrides)
    interrupt_on_signals()
    with RunLock(path), job_log(path):
        run_training(config, path, resume=True, run_id=state.get("mlflow_run_id"))
    return 0


def resumed_config(state: dict, path: Path, overrides: list[str]) -> Config:
    """A checkpoint's config with the changes a resume may make (budget, tracking URI)."""
    from tatd3.config import from_dict, to_dict

    raw = to_dict(from_dict(state["config"]))
    # Only the budget (and where tracking goes) may change: anything else breaks exact replay.
    for item in overrides:
        key, sep, value = item.partition("=")
        if sep and key == "tracking.uri":
            raw["tracking"]["uri"] = value
        elif sep and key == "train.checkpoint_every":
            # How often state is saved: it does not change what is trained.
            raw["train"]["checkpoint_every"] = command.parse_int(key, value)
        elif sep and key == "train.threads":
            # How many cores: the same numbers where the GEMM library splits its work the same
            # way (it did here, 1 and 2 threads, bit for bit); where not, the last bits differ
            # and the resumed logger marks the killed process's points as superseded.
            threads = command.parse_int(key, value)
            if threads < 0:
                raise UserError(f"train.threads={threads} is invalid; allowed: an integer >= 0")
            raw["train"]["threads"] = threads
        elif sep and key in ("train.total_steps", "train.max_episodes"):
            number = None if value == "null" else command.parse_int(key, value)
            done = (
                int(state["step"]) if key == "train.total_steps" else len(state["episode_returns"])
            )
            if key == "train.total_steps" and number is None:
                raise UserError("train.total_steps=null is invalid; allowed: an integer")
            if number is not None and number < done:
                unit = "steps" if key == "train.total_steps" else "episodes"
                raise UserError(
                    f"{key}={number} is below the {done} {unit} this run has done; "
                    f"allowed: {done} or more"
                )
            raw["train"][key.split(".")[1]] = number
        else:
            raise UserError(
                f"{item!r} cannot change on resume; allowed: train.total_steps=, "
                "train.max_episodes=, train.checkpoint_every=, train.threads=, tracking.uri="
            )
    if ":***@" in raw["tracking"]["uri"]:
        if not os.environ.get("MLFLOW_TRACKING_URI"):
            raise UserError(
                "this run's tracking.uri carries a password that was not saved; pass "
                "tracking.uri=<uri> again (or set MLFLOW_TRACKING_URI)"
            )
        raw["tracking"]["uri"] = os.environ["MLFLOW_TRACKING_URI"]
    return dataclasses.replace(from_dict(raw), resume=str(path))


def train_help() -> int:
    """Every key with its default, and the config groups found in ``conf/``."""
    from omegaconf import OmegaConf

    print("tatd3 train [-m] [key=value ...]   keys and defaults (conf/config.yaml):\n")
    print(OmegaConf.to_yaml(command.compose_config([])))
    groups = command.config_groups()
    print("groups:")
    for group, choices in groups.items():
        prefix = "+" if group == "experiment" else ""
        print(f"  {prefix}{group}={'|'.join(choices)}")
    return 0


# --------------------------------------------------------------------------- evaluate
EVALUATE_KEYS = {
    "run": "",
    "checkpoint": "",
    "episodes": 100,
    "seed": 0,
    "video": False,
    # One thread: a batch of 10 observations gains nothing from more, and a matmul's
    # last bits (so, over a long episode, a return) depend on the thread count. The
    # published evaluations in experiments/results/ used one thread.
    "threads": 1,
}


def cmd_evaluate(args: list[str]) -> int:
    """``tatd3 evaluate run=<dir> | checkpoint=<file> [episodes=100 seed=0 threads=1 ...]``.

    Also ``video=true``: a GIF of one episode beside the checkpoint.
    """
    from tatd3.run import SOLVED_THRESHOLD

    if any(a in ("-h", "--help") for a in args):
        print("tatd3 evaluate " + " ".join(f"{k}={v}" for k, v in EVALUATE_KEYS.items()))
        return 0
    opts = command.parse_kv(args, EVALUATE_KEYS, "evaluate")
    if bool(opts["run"]) == bool(opts["checkpoint"]):
        raise UserError("give exactly one of run=<run dir> or checkpoint=<file>")
    if opts["episodes"] < 1:
        raise UserError(f"episodes={opts['episodes']} is invalid; allowed: an integer >= 1")
    if opts["threads"] < 0:
        raise UserError(f"threads={opts['threads']} is invalid; allowed: 0 (all cores) or more")
    if opts["run"]:
        path = RunPaths(opts["run"]).best
        if not path.is_file():
            raise UserError(f"run={opts['run']!r} holds no best checkpoint (looked for {path})")
    else:
        path = Path(opts["checkpoint"])
    from tatd3.checkpoint import require_file

    require_file(path)  # before torch and gymnasium load: a typo is answered at once
    from tatd3.evaluation import evaluate_checkpoint

    result = evaluate_checkpoint(
        path, opts["episodes"], opts["seed"], opts["video"], opts["threads"]
    )
    verdict = "SOLVED" if result["solved"] else "not solved"
    print(
        f"{result['env_id']}: mean {result['mean']:.1f} ± {result['std']:.1f} "
        f"(min {result['min']:.1f}, max {result['max']:.1f}) over {result['episodes']} episodes"
        f" — {verdict} (bar: mean >= {SOLVED_THRESHOLD:g})  -> {result['eval_json']}"
    )
    return 0
