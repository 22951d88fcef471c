"""``tatd3 train`` (one run, ``-m`` multirun, ``resume=``) and ``tatd3 evaluate``.

Each job's config is composed once, with Hydra's compose API, and every job of a multirun
is validated before the first one starts. This module writes what Hydra's own launcher
would: the run directory from ``hydra.run.dir`` (``hydra.sweep.dir/<job number>`` for
``-m``), and ``.hydra/config.yaml``, ``hydra.yaml`` and ``overrides.yaml`` in it, with any
password masked.
"""

from __future__ import annotations

import contextlib
import logging
import sys
from pathlib import Path

from tatd3 import command
from tatd3.errors import UserError
from tatd3.masking import MaskingFormatter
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
        atomic_write_text(RunPaths(run_dir).hydra / name, text)


@contextlib.contextmanager
def job_log(run_dir: Path):
    """Log records of the run (MLflow's among them) to ``<run dir>/train.log``."""
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    handler = logging.FileHandler(Path(run_dir) / JOB_LOG)
    handler.setFormatter(MaskingFormatter(LOG_FORMAT))  # a log file is a sink too
    root = logging.getLogger()
    root.addHandler(handler)
    if root.level > logging.INFO or root.level == logging.NOTSET:
        root.setLevel(logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        handler.close()


def _print_run(run_dir: Path, summary: dict) -> None:
    print(
        f"run {run_dir}: {summary['total_steps']} steps, {summary['episodes']} episodes, "
        f"final eval {summary['final_eval_mean']:.1f}, best {summary['best_eval_mean']:.1f}, "
        f"{summary['steps_per_s']:.0f} steps/s"
    )


def _print_population(
    population_dir: Path, dirs: list[Path], summaries: list[dict], entries: list | None = None
) -> None:
    from tatd3.run import read_population

    print(f"population {population_dir}: {len(dirs)} members")
    entries = entries or read_population(population_dir)["members"]
    for d, s, entry in zip(dirs, summaries, entries, strict=True):
        if s is None and entry["state"] == "failed":
            print(f"  {d.name}: failed, {entry['reason']}; the others went on")
            continue
        if s is None:
            print(f"  {d.name}: stopped early")
            continue
        print(
            f"  {d.name}: {s['total_steps']} steps, {s['episodes']} episodes, "
            f"final eval {s['final_eval_mean']:.1f}, best {s['best_eval_mean']:.1f}"
        )


@contextlib.contextmanager
def diverged_exit():
    """Training that diverges ends the command with one line and exit code 1."""
    from tatd3.errors import NonFiniteError

    try:
        yield
    except NonFiniteError as exc:
        print(f"tatd3: training diverged: {exc}", file=sys.stderr)
        raise SystemExit(1) from None


# --------------------------------------------------------------------------- train
def cmd_train(args: list[str], command_line: str = "tatd3 train") -> int:
    """``tatd3 train [-m] [key=value ...]`` or ``tatd3 train resume=<run dir>``."""
    from tatd3.process import interrupt_on_signals
    from tatd3.tracking_uri import check_reachable

    if any(a in ("-h", "--help") for a in args):
        return train_help()
    resume = [a for a in args if a.startswith("resume=")]
    if resume:
        others = [a for a in args if a not in resume]
        return cmd_resume(resume[0].partition("=")[2], others, command_line)
    multirun = any(a in ("-m", "--multirun") for a in args)
    overrides = [a for a in args if a not in ("-m", "--multirun")]
    jobs = command.expand_multirun(overrides) if multirun else [overrides]
    if multirun:  # each job's number picks its subdir (hydra.sweep.subdir)
        jobs = [[*job, f"hydra.job.num={i}"] for i, job in enumerate(jobs)]
    composed = [command.compose_config(job, with_hydra=True) for job in jobs]
    configs = [command.typed(cfg) for cfg in composed]  # every job is valid, or none runs
    for uri in sorted({c.tracking.uri for c in configs if c.tracking.enabled}):
        check_reachable(uri)
    for uri, name in sorted({(c.tracking.uri, c.tracking.experiment) for c in configs
                             if c.tracking.enabled}):  # fmt: skip
        from tatd3.tracking_store import refuse_deleted_experiment

        refuse_deleted_experiment(uri, name)
    interrupt_on_signals(checkpoint=True)
    dirs = _job_dirs(composed, multirun)
    from tatd3.population import is_population, member_configs

    for config in configs:
        if is_population(config):
            member_configs(config)  # a key members may not differ in fails before any run
    dirs = _claim_dirs(dirs, overrides, multirun)
    from tatd3.launch import run_training
    from tatd3.run import RunLock

    for cfg, config, job, run_dir in zip(composed, configs, jobs, dirs, strict=True):
        with RunLock(run_dir), job_log(run_dir), diverged_exit():
            write_hydra_files(run_dir, cfg, [o for o in job if not o.startswith("hydra.")])
            if is_population(config):
                _train_population(config, run_dir, command_line)
            else:
                _print_run(run_dir, run_training(config, run_dir, command_line))
    _print_look(configs[-1])
    return 0


def _train_population(config, run_dir: Path, command_line: str) -> None:
    """A population, split into one process a core where that is the layout chosen
    (:mod:`tatd3.train_split`), which its first line names."""
    from tatd3.launch import run_population
    from tatd3.population import member_configs
    from tatd3.train_split import layout, run_split

    parts, threads, line = layout(config, member_configs(config))
    print(line, flush=True)
    if parts == 1:
        _print_population(run_dir, *run_population(config, run_dir, command_line))
    else:
        _print_population(run_dir, *run_split(config, run_dir, command_line, parts, threads))


def _print_look(config) -> None:
    """How to look at what the command made (its MLflow runs)."""
    from tatd3.ui import look_hint

    if config.tracking.enabled:
        print(look_hint(config.tracking.uri))


def _job_dirs(composed: list, multirun: bool) -> list[Path]:
    """Each job's run dir (``hydra.run.dir``; ``hydra.sweep.dir/<subdir>`` with ``-m``,
    whose ``multirun.yaml`` is written here)."""
    from omegaconf import OmegaConf

    if not multirun:
        return [Path(composed[0].hydra.run.dir)]
    # One sweep dir for all jobs: its ${now:} is resolved once, from the first job.
    sweep_dir = Path(composed[0].hydra.sweep.dir)
    from tatd3.checkpoint import atomic_write_text

    atomic_write_text(sweep_dir / "multirun.yaml", OmegaConf.to_yaml(composed[0], resolve=False))
    return [sweep_dir / str(cfg.hydra.sweep.subdir) for cfg in composed]


def _claim_dirs(dirs: list[Path], overrides: list[str], multirun: bool) -> list[Path]:
    """The run dirs, none of which holds a run: a default dir taken in the same second gets
    a new name; a dir the user named that holds one is refused."""
    from tatd3.run import holds_run

    dirs = list(dirs)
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
    return dirs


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


def cmd_resume(run_dir: str, overrides: list[str], command_line: str) -> int:
    """``tatd3 train resume=<run dir or population dir> [train.total_steps=N ...]``."""
    from tatd3.launch import resume_population, resumed_config, run_training
    from tatd3.member import latest_checkpoint
    from tatd3.process import interrupt_on_signals
    from tatd3.run import RunLock, is_population, load_state

    path = Path(run_dir)
    if not path.is_dir():
        raise UserError(f"resume={run_dir!r} is not a directory")
    from tatd3.train_split import is_split, resume_split

    if is_split(path):
        interrupt_on_signals(checkpoint=True)
        with RunLock(path), job_log(path), diverged_exit():
            found = resume_split(path, overrides, command_line)
        _print_population(path, *found)
        return 0
    if is_population(path):
        from tatd3.run import read_population

        read_population(path)  # a damaged manifest is one line, before the lock and the log
        interrupt_on_signals(checkpoint=True)
        with RunLock(path), job_log(path), diverged_exit():
            dirs, summaries = resume_population(path, overrides, command_line)
        _print_population(path, dirs, summaries)
        return 0
    state = load_state(latest_checkpoint(path))
    config = resumed_config(state, path, overrides)
    interrupt_on_signals(checkpoint=True)
    with RunLock(path), job_log(path), diverged_exit():
        run_id = state.get("mlflow_run_id")
        summary = run_training(config, path, command_line, resume=True, run_id=run_id)
    _print_run(path, summary)
    return 0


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


def cmd_evaluate(args: list[str], command_line: str = "tatd3 evaluate") -> int:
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
    if opts["seed"] < 0:  # gymnasium's reset refuses it, after the checkpoint was loaded
        raise UserError(f"seed={opts['seed']} is invalid; allowed: an integer >= 0")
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
