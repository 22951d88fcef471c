"""``tatd3 <verb> [key=value ...]``: the command-line edge.

This is the only module that turns Hydra's ``DictConfig`` into the library's typed
settings, and the place where a user's mistake becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import os
import shutil
import signal
import sys
from pathlib import Path

from tatd3.config import Config, from_dictconfig, register_configs
from tatd3.errors import UserError

REPO_ROOT = Path(__file__).resolve().parent.parent
CONF_DIR = Path(os.environ.get("TATD3_CONF_DIR", REPO_ROOT / "conf")).resolve()

USAGE = """\
usage: tatd3 <verb> [key=value ...]     (Hydra override syntax)

verbs:
  train      one training run            tatd3 train agent.n_actors=1 train.seed=3
             multirun                    tatd3 train -m train.seed=1,2,3 agent.n_actors=1,2
             continue a killed run       tatd3 train resume=<run dir>
  evaluate   deterministic evaluation    tatd3 evaluate run=<run dir> episodes=100 [video=true]
  sweep      Optuna search               tatd3 sweep sweeps/future_work.yaml n_trials=20 workers=2
  best       best trials, export config  tatd3 best study=<name> [top=5 out=... validate=true]
  report     figures and tables          tatd3 report [out=reports/]
  bench      throughput vs SB3/SBX TD3   tatd3 bench [--json]

`tatd3 <verb> --help` lists that verb's keys; `tatd3 train --help` prints the config tree.
"""


COMMAND_LINE = ["tatd3"]  # what the user typed, set by main() (Hydra rewrites sys.argv)


def fail(message: str) -> int:
    """Print one error line and return the exit code for user mistakes."""
    print(f"tatd3: error: {message}", file=sys.stderr)
    return 2


def parse_kv(args: list[str], allowed: dict[str, object], verb: str) -> dict:
    """Parse ``key=value`` arguments of the non-Hydra verbs, with typed defaults."""
    values = dict(allowed)
    for arg in args:
        key, sep, raw = arg.partition("=")
        if not sep or key not in allowed:
            raise UserError(
                f"unknown argument {arg!r} for {verb}; allowed: "
                + ", ".join(f"{k}=" for k in allowed)
            )
        default = allowed[key]
        if isinstance(default, bool):
            if raw.lower() not in ("true", "false"):
                raise UserError(f"{key}={raw!r} is invalid; allowed: true or false")
            values[key] = raw.lower() == "true"
        elif isinstance(default, int):
            try:
                values[key] = int(raw)
            except ValueError:
                raise UserError(f"{key}={raw!r} is not an integer") from None
        else:
            values[key] = raw
    return values


# --------------------------------------------------------------------------- config
def describe_hydra_error(exc: BaseException) -> str:
    """One line for a Hydra/OmegaConf composition error, naming the key and what is allowed."""
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

    cause = exc
    while cause.__cause__ is not None:
        cause = cause.__cause__
    if isinstance(cause, OmegaConfBaseException):
        key = getattr(cause, "full_key", None) or ""
        first = str(cause.msg if hasattr(cause, "msg") else cause).strip().splitlines()[0]
        if isinstance(cause, ConfigKeyError | ConfigAttributeError) and key:
            return f"unknown config key '{key}'; {valid_keys_hint(key)}"
        return f"{key}: {first}" if key else first
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    return " ".join(lines[:4]) if lines else type(exc).__name__


def valid_keys_hint(full_key: str) -> str:
    """'allowed: agent.actor_lr, ...' for the section a bad dotted key points into."""
    import dataclasses

    section = full_key.split(".")[0]
    fields = {f.name: f for f in dataclasses.fields(Config)}
    if section in fields and dataclasses.is_dataclass(fields[section].default_factory()):
        names = [
            f"{section}.{f.name}" for f in dataclasses.fields(fields[section].default_factory())
        ]
    else:
        names = list(fields)
    return "allowed: " + ", ".join(names)


def compose_config(overrides: list[str]):
    """Compose ``conf/config.yaml`` with overrides (Hydra's compose API)."""
    from hydra import compose, initialize_config_dir

    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose(config_name="config", overrides=overrides)
    except UserError:
        raise
    except Exception as exc:  # Hydra and OmegaConf raise many types for bad overrides
        raise UserError(describe_hydra_error(exc)) from None


def expand_sweep(overrides: list[str]) -> list[list[str]]:
    """Every combination a ``-m`` override list stands for (Hydra's basic sweeper rule)."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:
        raise UserError(describe_hydra_error(exc)) from None
    batches = BasicSweeper.split_arguments(parsed, max_batch_size=None)
    return [list(job) for batch in batches for job in batch]


def load_config(overrides: list[str]) -> Config:
    """Composed, typed and validated config for one set of overrides."""
    from tatd3.envs import check_env_id

    config = from_dictconfig(compose_config(overrides))
    check_env_id(config.env.id)
    return config


# --------------------------------------------------------------------------- train
def _sigterm_to_interrupt() -> None:
    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)


def make_logger(config: Config, run_dir: Path, run_id: str | None = None):
    """The tracker for a run: MLflow when enabled, otherwise the no-op logger."""
    from tatd3.logger import NullLogger

    if not config.tracking.enabled:
        return NullLogger()
    from tatd3.tracking import MlflowLogger

    return MlflowLogger(config, run_dir, run_id=run_id, extra_tags={"command": COMMAND_LINE[0]})


def run_training(config: Config, run_dir: Path, resume: bool = False, logger=None) -> dict:
    """Train with tracking as configured (shared by ``train``, ``-m`` jobs and ``resume``)."""
    from tatd3.train import train

    if logger is None:
        run_id = None
        if resume:
            from tatd3.checkpoint import load_checkpoint
            from tatd3.train import latest_checkpoint

            run_id = load_checkpoint(latest_checkpoint(run_dir)).get("mlflow_run_id")
        logger = make_logger(config, run_dir, run_id=run_id)
    summary = train(config, run_dir, logger=logger, resume=resume)
    print(
        f"run {run_dir}: {summary['total_steps']} steps, {summary['episodes']} episodes, "
        f"final eval {summary['final_eval_mean']:.1f}, best {summary['best_eval_mean']:.1f}, "
        f"{summary['steps_per_s']:.0f} steps/s"
    )
    return summary


def _hydra_task(cfg) -> float:
    from hydra.core.hydra_config import HydraConfig

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    mask_saved_hydra_files(run_dir)
    try:
        config = from_dictconfig(cfg)
        logger = make_logger(config, run_dir)
    except UserError as exc:
        # Nothing ran yet: leave no half-written run directory behind.
        shutil.rmtree(run_dir, ignore_errors=True)
        sys.exit(fail(str(exc)))
    from tatd3.train import NonFiniteError

    try:
        return run_training(config, run_dir, logger=logger)["final_eval_mean"]
    except NonFiniteError as exc:
        print(f"tatd3: training diverged: {exc} (run {run_dir})", file=sys.stderr)
        sys.exit(1)


def mask_saved_hydra_files(run_dir: Path) -> None:
    """Hydra saved the overrides verbatim: mask any URI password in ``.hydra/``."""
    from tatd3.masking import mask_text

    for path in (run_dir / ".hydra").glob("*.yaml"):
        text = path.read_text()
        masked = mask_text(text)
        if masked != text:
            path.write_text(masked)


def cmd_train(args: list[str]) -> int:
    """``tatd3 train``: validate every job's config first, then hand over to Hydra."""
    if any(a in ("-h", "--help") for a in args):
        return train_help()
    resume = [a for a in args if a.startswith("resume=")]
    if resume:
        return cmd_resume(resume[0].partition("=")[2], [a for a in args if a not in resume])
    multirun = any(a in ("-m", "--multirun") for a in args)
    overrides = [a for a in args if a not in ("-m", "--multirun")]
    user_overrides = [a for a in overrides if not a.startswith(("hydra.", "hydra/", "~hydra"))]
    jobs = expand_sweep(user_overrides) if multirun else [user_overrides]
    uris = set()
    for job in jobs:
        config = load_config(job)
        if config.tracking.enabled:
            uris.add(config.tracking.uri)
    from tatd3.tracking import check_reachable

    for uri in sorted(uris):
        check_reachable(uri)
    import hydra

    _sigterm_to_interrupt()
    sys.argv = ["tatd3 train", *args]
    hydra.main(config_path=str(CONF_DIR), config_name="config", version_base="1.3")(_hydra_task)()
    return 0


def cmd_resume(run_dir: str, overrides: list[str]) -> int:
    """``tatd3 train resume=<run dir> [train.total_steps=N ...]``."""
    import dataclasses

    from tatd3.config import from_dict, to_dict
    from tatd3.train import resume_config

    path = Path(run_dir)
    if not path.is_dir():
        raise UserError(f"resume={run_dir!r} is not a directory")
    raw = to_dict(resume_config(path))
    # Only the budget (and where tracking goes) may change: anything else breaks exact replay.
    for item in overrides:
        key, sep, value = item.partition("=")
        if sep and key == "tracking.uri":
            raw["tracking"]["uri"] = value
        elif sep and key in ("train.total_steps", "train.max_episodes"):
            raw["train"][key.split(".")[1]] = None if value == "null" else _int(key, value)
        else:
            raise UserError(
                f"{item!r} cannot change on resume; allowed: train.total_steps=, "
                "train.max_episodes=, tracking.uri="
            )
    if ":***@" in raw["tracking"]["uri"]:
        if not os.environ.get("MLFLOW_TRACKING_URI"):
            raise UserError(
                "this run's tracking.uri carries a password that was not saved; pass "
                "tracking.uri=<uri> again (or set MLFLOW_TRACKING_URI)"
            )
        raw["tracking"]["uri"] = os.environ["MLFLOW_TRACKING_URI"]
    config = from_dict(raw)
    config = dataclasses.replace(config, resume=str(path))
    _sigterm_to_interrupt()
    run_training(config, path, resume=True)
    return 0


def _int(key: str, value: str) -> int:
    try:
        return int(value)
    except ValueError:
        raise UserError(f"{key}={value!r} is not an integer") from None


def train_help() -> int:
    from omegaconf import OmegaConf

    print(USAGE.split("\n\n")[0])
    print("\ntatd3 train [key=value ...]   keys and defaults (conf/config.yaml):\n")
    print(OmegaConf.to_yaml(compose_config([])))
    print(
        "groups: env=bipedal_walker|bipedal_walker_hardcore|pendulum  agent=tatd3|td3  "
        "tracking=mlflow|off  +experiment=<file in experiments/>"
    )
    return 0


# --------------------------------------------------------------------------- evaluate
def cmd_evaluate(args: list[str]) -> int:
    """``tatd3 evaluate run=<dir> | checkpoint=<file> [episodes=100 seed=0 threads=1 ...]``.

    Also ``video=true``: a GIF of one episode beside the checkpoint.
    """
    allowed = {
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
    if any(a in ("-h", "--help") for a in args):
        print("tatd3 evaluate " + " ".join(f"{k}={v}" for k, v in allowed.items()))
        return 0
    opts = parse_kv(args, allowed, "evaluate")
    from tatd3.evaluation import evaluate_checkpoint

    if bool(opts["run"]) == bool(opts["checkpoint"]):
        raise UserError("give exactly one of run=<run dir> or checkpoint=<file>")
    if opts["episodes"] < 1:
        raise UserError(f"episodes={opts['episodes']} is invalid; allowed: an integer >= 1")
    if opts["threads"] < 0:
        raise UserError(f"threads={opts['threads']} is invalid; allowed: 0 (all cores) or more")
    if opts["run"]:
        path = Path(opts["run"]) / "checkpoints" / "best.pt"
        if not path.is_file():
            raise UserError(f"run={opts['run']!r} holds no best checkpoint (looked for {path})")
    else:
        path = Path(opts["checkpoint"])
    result = evaluate_checkpoint(
        path, opts["episodes"], opts["seed"], opts["video"], opts["threads"]
    )
    verdict = "SOLVED" if result["solved"] else "not solved"
    print(
        f"{result['env_id']}: mean {result['mean']:.1f} ± {result['std']:.1f} "
        f"(min {result['min']:.1f}, max {result['max']:.1f}) over {result['episodes']} episodes"
        f" — {verdict} (bar: mean >= 300)  -> {result['eval_json']}"
    )
    return 0


# --------------------------------------------------------------------------- main
VERBS = {
    "train": "tatd3.cli:cmd_train",
    "evaluate": "tatd3.cli:cmd_evaluate",
    "sweep": "tatd3.sweep_cli:cmd_sweep",
    "best": "tatd3.sweep_cli:cmd_best",
    "report": "tatd3.report:cmd_report",
    "bench": "tatd3.bench:cmd_bench",
}


def _load_verb(verb: str):
    # Import a verb's module only when it runs: `tatd3 train` need not load pandas or optuna.
    import importlib

    module, _, name = VERBS[verb].partition(":")
    if module == "tatd3.cli":  # this module, which may be running as __main__ (python -m)
        return globals()[name]
    return getattr(importlib.import_module(module), name)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tatd3`` console script."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0
    from tatd3.masking import mask_text

    COMMAND_LINE[0] = mask_text(" ".join(["tatd3", *argv]))
    # A process started in the background by a shell (or a test runner) may inherit an
    # ignored SIGINT; `kill -INT` must still stop a run cleanly.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    register_configs()
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        return fail(f"unknown verb {verb!r}; allowed: {', '.join(VERBS)}")
    try:
        return _load_verb(verb)(rest) or 0
    except UserError as exc:
        return fail(str(exc))
    except KeyboardInterrupt:
        print("tatd3: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
