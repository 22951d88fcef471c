"""Optuna sweeps: search-space specs, resumable studies, parallel workers, best configs.

Each trial composes its config through the ``make_config(overrides)`` function the CLI
passes in (Hydra's compose API) and calls the same :func:`tatd3.train.train` as
``tatd3 train``, reporting every evaluation so the pruner can stop it early.

Nothing is lost: the storage is an RDB (sqlite file by default, PostgreSQL for many
machines) with heartbeats, so a trial whose worker died is failed and re-queued with the
same parameters; a Ctrl-C re-queues the interrupted trials; a rerun of the same command
resumes the study.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import signal
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import yaml

from tatd3.config import Config, flatten, to_dict
from tatd3.errors import UserError
from tatd3.masking import mask_uri
from tatd3.train import NonFiniteError, StopTraining, train

SAMPLERS = ("tpe", "random", "cmaes", "qmc", "gp")
PRUNERS = ("median", "percentile", "halving", "hyperband", "none")
AGGREGATES = ("last_k_mean", "best", "final")
METRICS = ("eval/mean",)
DEFAULT_STORAGE = "sqlite:///optuna.db"
FINISHED = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)

MakeConfig = Callable[[list[str]], Config]

# Heartbeat retries and fail_stale_trials are marked experimental; we rely on them on purpose.
warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)


# --------------------------------------------------------------------------- spec
@dataclass
class Distribution:
    """One searched config key."""

    key: str
    type: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    choices: list | None = None

    def suggest(self, trial: optuna.Trial) -> Any:
        """Sample this key's value for ``trial``."""
        if self.type == "float":
            return trial.suggest_float(self.key, self.low, self.high, log=self.log, step=self.step)
        if self.type == "int":
            return trial.suggest_int(
                self.key, int(self.low), int(self.high), log=self.log, step=int(self.step or 1)
            )
        return trial.suggest_categorical(self.key, self.choices)


@dataclass
class SweepSpec:
    """A search space file in ``sweeps/``."""

    path: Path
    study: str
    params: dict[str, Distribution]
    metric: str = "eval/mean"
    aggregate: str = "last_k_mean"
    k: int = 3
    direction: str = "maximize"
    sampler: dict = field(default_factory=lambda: {"name": "tpe"})
    pruner: dict = field(default_factory=lambda: {"name": "median"})
    seeds_per_trial: int = 1
    base_overrides: list[str] = field(default_factory=list)
    heartbeat_interval: int = 10
    grace_period: int = 30
    max_retry: int = 3


def searchable_keys() -> list[str]:
    """Config keys a spec may search (everything but tracking, device and bookkeeping)."""
    keys = flatten(to_dict(Config()))
    return sorted(
        k
        for k in keys
        if k.split(".")[0] in ("env", "agent", "train")
        and k not in ("train.seed", "train.threads", "train.progress")
    )


def _spec_error(path: Path, message: str) -> UserError:
    return UserError(f"sweep spec {path}: {message}")


def _distribution(path: Path, key: str, raw: Any) -> Distribution:
    if not isinstance(raw, dict) or raw.get("type") not in ("float", "int", "categorical"):
        got = raw.get("type") if isinstance(raw, dict) else raw
        raise _spec_error(path, f"{key}: type={got!r} is invalid; allowed: float, int, categorical")
    allowed = {"type", "low", "high", "log", "step", "choices"}
    extra = sorted(set(raw) - allowed)
    if extra:
        raise _spec_error(path, f"{key}: unknown field {extra[0]!r}; allowed: {sorted(allowed)}")
    dist = Distribution(key=key, **raw)
    if dist.type == "categorical":
        if not isinstance(dist.choices, list) or not dist.choices:
            raise _spec_error(path, f"{key}: categorical needs a non-empty 'choices' list")
        return dist
    for name in ("low", "high"):
        value = getattr(dist, name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _spec_error(path, f"{key}: {name}={value!r} must be a number")
    if not dist.low < dist.high:
        raise _spec_error(path, f"{key}: low={dist.low} must be below high={dist.high}")
    if dist.log and dist.low <= 0:
        raise _spec_error(path, f"{key}: log=true needs low > 0, got low={dist.low}")
    if dist.log and dist.step is not None:
        raise _spec_error(path, f"{key}: log and step cannot be combined")
    if dist.type == "int" and not (float(dist.low).is_integer() and float(dist.high).is_integer()):
        raise _spec_error(path, f"{key}: int bounds must be integers")
    return dist


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a search-space YAML file; any mistake is one :class:`UserError` line."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"sweep spec {str(path)!r} does not exist")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise _spec_error(path, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    allowed = {
        "study",
        "objective",
        "sampler",
        "pruner",
        "seeds_per_trial",
        "base_overrides",
        "params",
        "heartbeat",
        "max_retry",
    }
    extra = sorted(set(raw) - allowed)
    if extra:
        raise _spec_error(
            path, f"unknown field {extra[0]!r}; allowed: {', '.join(sorted(allowed))}"
        )
    params_raw = raw.get("params") or {}
    if not isinstance(params_raw, dict) or not params_raw:
        raise _spec_error(path, "'params' must map config keys to distributions")
    valid = searchable_keys()
    params = {}
    for key, dist in params_raw.items():
        if key not in valid:
            raise _spec_error(path, f"unknown config key {key!r}; valid keys: {', '.join(valid)}")
        params[key] = _distribution(path, key, dist)
    objective = raw.get("objective") or {}
    spec = SweepSpec(
        path=path,
        study=str(raw.get("study") or path.stem),
        params=params,
        metric=objective.get("metric", "eval/mean"),
        aggregate=objective.get("aggregate", "last_k_mean"),
        k=int(objective.get("k", 3)),
        direction=objective.get("direction", "maximize"),
        sampler=dict(raw.get("sampler") or {"name": "tpe"}),
        pruner=dict(raw.get("pruner") or {"name": "median"}),
        seeds_per_trial=int(raw.get("seeds_per_trial", 1)),
        base_overrides=[str(o) for o in raw.get("base_overrides") or []],
        heartbeat_interval=int((raw.get("heartbeat") or {}).get("interval", 10)),
        grace_period=int((raw.get("heartbeat") or {}).get("grace", 30)),
        max_retry=int(raw.get("max_retry", 3)),
    )
    checks = [
        ("objective.metric", spec.metric, METRICS),
        ("objective.aggregate", spec.aggregate, AGGREGATES),
        ("objective.direction", spec.direction, ("maximize", "minimize")),
        ("sampler.name", spec.sampler.get("name"), SAMPLERS),
        ("pruner.name", spec.pruner.get("name"), PRUNERS),
    ]
    for name, value, choices in checks:
        if value not in choices:
            raise _spec_error(path, f"{name}={value!r} is invalid; allowed: {', '.join(choices)}")
    if spec.seeds_per_trial < 1 or spec.k < 1:
        raise _spec_error(path, "seeds_per_trial and objective.k must be >= 1")
    return spec


def make_sampler(cfg: dict, worker: int = 0) -> optuna.samplers.BaseSampler:
    """The spec's sampler; each worker gets its own seed so workers don't repeat each other."""
    kwargs = {k: v for k, v in cfg.items() if k != "name"}
    if kwargs.get("seed") is not None:
        kwargs["seed"] = int(kwargs["seed"]) + worker
    return _build("sampler", SAMPLER_CLASSES, cfg["name"], kwargs)


def make_pruner(cfg: dict) -> optuna.pruners.BasePruner:
    """The spec's pruner (``none`` never prunes)."""
    kwargs = {k: v for k, v in cfg.items() if k != "name"}
    return _build("pruner", PRUNER_CLASSES, cfg["name"], kwargs)


SAMPLER_CLASSES = {
    "tpe": optuna.samplers.TPESampler,
    "random": optuna.samplers.RandomSampler,
    "cmaes": optuna.samplers.CmaEsSampler,
    "qmc": optuna.samplers.QMCSampler,
    "gp": optuna.samplers.GPSampler,
}
PRUNER_CLASSES = {
    "median": optuna.pruners.MedianPruner,
    "percentile": optuna.pruners.PercentilePruner,
    "halving": optuna.pruners.SuccessiveHalvingPruner,
    "hyperband": optuna.pruners.HyperbandPruner,
    "none": optuna.pruners.NopPruner,
}


def _build(kind: str, classes: dict, name: str, kwargs: dict):
    # A misspelt option of the spec's sampler/pruner is the user's mistake: one line.
    try:
        return classes[name](**kwargs)
    except TypeError as exc:
        raise UserError(f"{kind} {name}: {exc}") from None


# --------------------------------------------------------------------------- storage
def make_storage(url: str, spec: SweepSpec | None = None) -> optuna.storages.RDBStorage:
    """RDB storage with heartbeats; a worker that dies has its trial failed and re-queued."""
    heartbeat = spec.heartbeat_interval if spec else None
    engine_kwargs = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {}
    if url.startswith("postgresql"):
        engine_kwargs = {"pool_pre_ping": True}
    try:
        return optuna.storages.RDBStorage(
            url,
            engine_kwargs=engine_kwargs,
            heartbeat_interval=heartbeat,
            grace_period=spec.grace_period if spec else None,
            heartbeat_stale_trial_callback=(
                optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=spec.max_retry)
                if spec
                else None
            ),
        )
    except Exception as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"storage={mask_uri(url)!r} cannot be opened ({first[:160]})") from None


def retried_numbers(trials: list[optuna.trial.FrozenTrial]) -> set[int]:
    """Numbers of failed trials that were re-queued (by a heartbeat or a Ctrl-C)."""
    numbers: set[int] = set()
    for t in trials:
        numbers.update(t.system_attrs.get("retry_history", []))
        if "retry_of" in t.user_attrs:
            numbers.add(int(t.user_attrs["retry_of"]))
    return numbers


def count_trials(trials: list[optuna.trial.FrozenTrial]) -> dict[str, int]:
    """done (complete + pruned + failed for good), running, waiting, pruned, failed, retried."""
    retried = retried_numbers(trials)
    states = optuna.trial.TrialState
    failed_for_good = [t for t in trials if t.state == states.FAIL and t.number not in retried]
    return {
        "complete": sum(t.state == states.COMPLETE for t in trials),
        "pruned": sum(t.state == states.PRUNED for t in trials),
        "failed": len(failed_for_good),
        "retried": len(retried),
        "running": sum(t.state == states.RUNNING for t in trials),
        "waiting": sum(t.state == states.WAITING for t in trials),
        "done": sum(t.state in FINISHED for t in trials) + len(failed_for_good),
    }


# --------------------------------------------------------------------------- objective
def format_value(value: Any) -> str:
    """A sampled value as a Hydra override value."""
    if value is None:
        return "null"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def aggregate(evals: list[dict], how: str, k: int) -> float:
    """Reduce a run's evaluation history to one objective value."""
    means = [e["mean"] for e in evals]
    if how == "best":
        return max(means)
    if how == "final":
        return means[-1]
    return float(np.mean(means[-k:]))


class TrialPrunedStop(StopTraining):
    """Raised from ``report`` when Optuna's pruner stops the trial."""

    status = "KILLED"


@dataclass
class SweepContext:
    """What every worker needs; plain data so it pickles into spawned processes."""

    spec: SweepSpec
    storage_url: str
    study_name: str
    cli_overrides: list[str]
    make_config: MakeConfig
    out_dir: Path
    threads: int
    parent_run_id: str | None
    tracking_uri: str | None


def trial_overrides(ctx: SweepContext, params: dict[str, Any]) -> list[str]:
    """Spec budget, then the user's overrides, then the sampled values (last one wins)."""
    sampled = [f"{k}={format_value(v)}" for k, v in params.items()]
    return [*ctx.spec.base_overrides, *ctx.cli_overrides, *sampled]


def run_trial(ctx: SweepContext, trial: optuna.Trial) -> float:
    """The objective: train ``seeds_per_trial`` seeds and aggregate their evaluations."""
    spec = ctx.spec
    params = {key: dist.suggest(trial) for key, dist in spec.params.items()}
    overrides = trial_overrides(ctx, params)
    trial.set_user_attr("overrides", overrides)
    trial.set_user_attr("worker_pid", os.getpid())
    base = ctx.make_config(overrides)
    values = []
    for s in range(spec.seeds_per_trial):
        seed = base.train.seed + s
        config = ctx.make_config(
            [
                *overrides,
                f"train.seed={seed}",
                f"train.threads={ctx.threads}",
                "train.progress=false",
            ]
        )
        run_dir = ctx.out_dir / ctx.study_name / f"trial_{trial.number:04d}" / f"seed_{seed}"
        offset = s * config.train.total_steps

        def report(step: int, value: float, offset: int = offset) -> None:
            trial.report(value, offset + step)
            if trial.should_prune():
                raise TrialPrunedStop(f"pruned at step {offset + step}")

        logger = None
        if config.tracking.enabled:
            from tatd3.tracking import MlflowLogger

            tags = {
                "study": ctx.study_name,
                "trial": str(trial.number),
                "trial_seed": str(seed),
                **{f"param.{k}": format_value(v) for k, v in params.items()},
            }
            logger = MlflowLogger(config, run_dir, parent_run_id=ctx.parent_run_id, extra_tags=tags)
            trial.set_user_attr(f"mlflow_run_id_seed{seed}", logger.run_id)
        try:
            summary = train(config, run_dir, report=report, logger=logger)
        except TrialPrunedStop:
            _tag_child(logger, "PRUNED")
            raise optuna.TrialPruned() from None
        except NonFiniteError as exc:
            trial.set_user_attr("fail_reason", str(exc))
            _tag_child(logger, "FAIL")
            raise
        except BaseException:
            _tag_child(logger, "FAIL")
            raise
        values.append(aggregate(summary["evals"], spec.aggregate, spec.k))
        _tag_child(logger, "COMPLETE")
    value = float(np.mean(values))
    if not math.isfinite(value):
        trial.set_user_attr("fail_reason", f"objective is {value}")
        raise NonFiniteError(f"objective is {value}")
    return value


def _tag_child(logger, state: str) -> None:
    if logger is not None:
        try:
            logger.client.set_tag(logger.run_id, "trial_state", state)
        except Exception:  # the tracking server may be gone; the run keeps its other tags
            pass


# --------------------------------------------------------------------------- workers
def create_study(ctx: SweepContext, worker: int = 0) -> optuna.Study:
    """Create the study (or load it: a rerun resumes) with this worker's sampler."""
    storage = make_storage(ctx.storage_url, ctx.spec)
    return optuna.create_study(
        study_name=ctx.study_name,
        storage=storage,
        sampler=make_sampler(ctx.spec.sampler, worker),
        pruner=make_pruner(ctx.spec.pruner),
        direction=ctx.spec.direction,
        load_if_exists=True,
    )


def worker_loop(ctx: SweepContext, n_trials: int, worker: int = 0) -> None:
    """Run trials until the study has ``n_trials`` finished ones (earlier runs count)."""
    study = create_study(ctx, worker)
    while True:
        optuna.storages.fail_stale_trials(study)
        counts = count_trials(study.get_trials(deepcopy=False))
        if counts["done"] >= n_trials:
            return
        if counts["done"] + counts["running"] >= n_trials and counts["waiting"] == 0:
            # Others run the last trials: wait for them, or for their heartbeat to go stale.
            time.sleep(min(5, ctx.spec.heartbeat_interval))
            continue
        try:
            study.optimize(
                lambda trial: run_trial(ctx, trial),
                n_trials=1,
                catch=(NonFiniteError,),
                gc_after_trial=True,
            )
        except KeyboardInterrupt:
            requeue_interrupted(study)
            raise


def requeue_interrupted(study: optuna.Study) -> None:
    """Queue this worker's interrupted (now failed) trials again, same params, for a rerun."""
    pid = os.getpid()
    retried = retried_numbers(study.get_trials(deepcopy=False))
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.FAIL,)):
        if t.user_attrs.get("worker_pid") == pid and t.number not in retried:
            if "fail_reason" in t.user_attrs:
                continue
            study.enqueue_trial(t.params, user_attrs={"retry_of": t.number}, skip_if_exists=False)


def limit_threads(threads: int) -> None:
    """Cap torch/OpenMP/MKL threads of this process (before torch starts its pools)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(threads)
    import torch

    torch.set_num_threads(threads)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _worker_main(ctx: SweepContext, n_trials: int, worker: int) -> None:
    from tatd3.config import register_configs

    limit_threads(ctx.threads)
    register_configs()
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even if inherited as ignored
    signal.signal(signal.SIGTERM, _raise_interrupt)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        worker_loop(ctx, n_trials, worker)
    except KeyboardInterrupt:
        sys.exit(130)


def run_workers(
    ctx: SweepContext, n_trials: int, workers: int, on_poll: Callable[[], None]
) -> None:
    """Run ``workers`` asynchronous worker processes (or this process for 1) to completion."""
    if workers == 1:
        import threading

        stop = threading.Event()

        def poll() -> None:
            while not stop.wait(2.0):
                on_poll()

        thread = threading.Thread(target=poll, daemon=True)
        thread.start()
        try:
            limit_threads(ctx.threads)
            worker_loop(ctx, n_trials, 0)
        finally:
            stop.set()
            thread.join()
        return
    spawn = mp.get_context("spawn")
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(ctx.threads)  # inherited by the spawned workers
    procs = [
        spawn.Process(target=_worker_main, args=(ctx, n_trials, i), name=f"tatd3-worker-{i}")
        for i in range(workers)
    ]
    for p in procs:
        p.start()
    previous = signal.signal(signal.SIGTERM, lambda s, f: _forward(procs, signal.SIGTERM))
    try:
        while any(p.is_alive() for p in procs):
            on_poll()
            for p in procs:
                p.join(timeout=2.0 / workers)
    except KeyboardInterrupt:
        _forward(procs, signal.SIGINT)
        for p in procs:
            p.join(timeout=120)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
    on_poll()
    bad = [p.exitcode for p in procs if p.exitcode not in (0, None)]
    if bad:
        if any(code == 130 for code in bad):
            raise KeyboardInterrupt
        raise RuntimeError(f"sweep workers exited with codes {bad}")


def _forward(procs, sig) -> None:
    for p in procs:
        if p.is_alive() and p.pid:
            try:
                os.kill(p.pid, sig)
            except ProcessLookupError:
                pass
    if sig == signal.SIGTERM:
        raise KeyboardInterrupt


# --------------------------------------------------------------------------- best
def load_study(storage_url: str, name: str) -> optuna.Study:
    """Load an existing study, or a one-line error listing the studies that exist."""
    storage = make_storage(storage_url)
    names = [s.study_name for s in optuna.get_all_study_summaries(storage)]
    if name not in names:
        raise UserError(
            f"study={name!r} not found in {mask_uri(storage_url)}; "
            f"studies there: {', '.join(names) or 'none'}"
        )
    return optuna.load_study(study_name=name, storage=storage)


def best_table(study: optuna.Study, top: int) -> list[dict]:
    """Finished trials, best first: number, value, state, duration, params."""
    trials = [t for t in study.get_trials(deepcopy=False) if t.state in FINISHED]
    complete = [t for t in trials if t.value is not None]
    reverse = study.direction == optuna.study.StudyDirection.MAXIMIZE
    ranked = sorted(complete, key=lambda t: t.value, reverse=reverse)
    pruned = [t for t in trials if t.value is None]
    rows = []
    for t in (ranked + pruned)[:top]:
        duration = (t.datetime_complete - t.datetime_start).total_seconds() if t.duration else None
        rows.append(
            {
                "trial": t.number,
                "value": t.value,
                "state": t.state.name,
                "duration_s": duration,
                "params": dict(t.params),
                "overrides": list(t.user_attrs.get("overrides", [])),
            }
        )
    return rows


CONFIG_GROUPS = ("env", "agent", "train", "tracking")


def overrides_to_yaml_tree(overrides: list[str]) -> dict:
    """``["env=pendulum", "agent.tau=0.01"]`` -> a Hydra experiment file's contents.

    Group choices become ``defaults: [override /env: pendulum]``; values become a nested dict.
    """
    tree: dict = {}
    groups: dict[str, str] = {}
    for item in overrides:
        key, _, value = item.partition("=")
        key = key.lstrip("+")
        if key in CONFIG_GROUPS:
            groups[key] = value
            continue
        node = tree
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = yaml.safe_load(value) if value != "" else None
    if groups:
        tree = {"defaults": [{f"override /{g}": v} for g, v in groups.items()], **tree}
    return tree


def export_best(study: optuna.Study, out: Path, storage_url: str) -> dict:
    """Write the best trial as a Hydra experiment file holding only overrides."""
    rows = best_table(study, 1)
    if not rows or rows[0]["value"] is None:
        raise UserError(f"study={study.study_name!r} has no completed trial to export yet")
    best = rows[0]
    tree = overrides_to_yaml_tree(best["overrides"])
    tree.setdefault("tags", {})
    tree["tags"].update({"best_of_study": study.study_name, "best_trial": str(best["trial"])})
    header = (
        "# @package _global_\n"
        f"# Best trial {best['trial']} of study '{study.study_name}' "
        f"({mask_uri(storage_url)}): value {best['value']:.4g}.\n"
        f"# Reproduce: tatd3 train +experiment=best/{out.stem}\n"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(header + yaml.safe_dump(tree, sort_keys=False))
    tmp.replace(out)
    return best


def validate_top(
    study: optuna.Study,
    top: int,
    seeds: int,
    make_config: MakeConfig,
    out_dir: Path,
    first_seed: int = 1000,
    extra_overrides: list[str] | None = None,
) -> list[dict]:
    """Retrain the top trials with fresh seeds; rank by mean final evaluation with a 95% CI."""
    spec_attrs = study.user_attrs.get("spec", {})
    results = []
    for row in [r for r in best_table(study, top) if r["value"] is not None]:
        values = []
        for seed in range(first_seed, first_seed + seeds):
            config = make_config(
                [
                    *row["overrides"],
                    *(extra_overrides or []),
                    f"train.seed={seed}",
                    "train.progress=false",
                    f"+tags.validate_of={study.study_name}",
                    f"+tags.validate_trial={row['trial']}",
                ]
            )
            logger = None
            run_dir = out_dir / study.study_name / "validate" / f"trial_{row['trial']:04d}_s{seed}"
            if config.tracking.enabled:
                from tatd3.tracking import MlflowLogger

                logger = MlflowLogger(config, run_dir)
            summary = train(config, run_dir, logger=logger)
            how = spec_attrs.get("aggregate", "last_k_mean")
            values.append(aggregate(summary["evals"], how, int(spec_attrs.get("k", 3))))
        from tatd3.analysis import bootstrap_mean_ci

        _, lo, hi = bootstrap_mean_ci(values, n=10_000)
        results.append(
            {
                **row,
                "validate_mean": float(np.mean(values)),
                "ci_low": lo,
                "ci_high": hi,
                "validate_values": values,
            }
        )
    reverse = study.direction == optuna.study.StudyDirection.MAXIMIZE
    return sorted(results, key=lambda r: r["validate_mean"], reverse=reverse)


def spec_summary(spec: SweepSpec) -> dict:
    """What the study remembers of its spec (for ``best`` and resumption checks)."""
    return {
        "path": str(spec.path),
        "metric": spec.metric,
        "aggregate": spec.aggregate,
        "k": spec.k,
        "direction": spec.direction,
        "seeds_per_trial": spec.seeds_per_trial,
        "params": sorted(spec.params),
    }


def describe(ctx: SweepContext) -> str:
    """One line for the start of a sweep."""
    return (
        f"study {ctx.study_name!r} in {mask_uri(ctx.storage_url)}: "
        f"{len(ctx.spec.params)} params, sampler {ctx.spec.sampler['name']}, "
        f"pruner {ctx.spec.pruner['name']}, {ctx.spec.seeds_per_trial} seed(s)/trial"
    )
