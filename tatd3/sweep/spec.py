"""Search-space specs (``sweeps/*.yaml``): distributions, objective, sampler and pruner."""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
import yaml

from tatd3.config import SCHEDULE_KEYS, Config, flatten, to_dict
from tatd3.errors import UserError
from tatd3.sweep.pruning import PRUNER_CLASSES

SAMPLERS = ("tpe", "random", "cmaes", "qmc", "gp")
PRUNERS = tuple(PRUNER_CLASSES)  # the names make_pruner knows
# The objective's measures (tatd3.sweep.measures), and the metric each one reads.
AGGREGATES = (
    "last_k_mean", "best", "final", "eval_auc", "frames_to_threshold", "train_mean_at_episode",
)  # fmt: skip
METRICS = ("eval/mean", "train/episode_return")
OBJECTIVE_FIELDS = (
    "metric", "aggregate", "k", "episode", "window", "threshold", "direction", "across_seeds",
    "quantile", "frame_budget",
)  # fmt: skip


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

    def optuna(self) -> optuna.distributions.BaseDistribution:
        """This key's distribution as Optuna stores it (what :meth:`suggest` samples from)."""
        from optuna import distributions as d

        if self.type == "float":
            return d.FloatDistribution(self.low, self.high, log=self.log, step=self.step)
        if self.type == "int":
            return d.IntDistribution(
                int(self.low), int(self.high), log=self.log, step=int(self.step or 1)
            )
        return d.CategoricalDistribution(self.choices)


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
    episode: int | None = None
    """train_mean_at_episode: the episode it is measured at."""
    window: int = 100
    """train_mean_at_episode: how many episodes the training mean is over."""
    threshold: float | None = None
    """frames_to_threshold: the evaluation return to reach."""
    across_seeds: str = "mean"
    """How a trial's seeds combine: mean, or their pessimistic quantile."""
    quantile: float = 0.25
    frame_budget: int | None = None
    """frames_to_threshold: where every trial is censored (see tatd3.sweep.measures)."""
    sampler: dict = field(default_factory=lambda: {"name": "tpe"})
    pruner: dict = field(default_factory=lambda: {"name": "median"})
    seeds_per_trial: int = 1
    base_overrides: list[str] = field(default_factory=list)
    heartbeat_interval: int = 10
    grace_period: int = 30
    max_retry: int = 3
    mode: str = "search"
    """search (trials from the sampler) or pbt (population-based training)."""
    pbt: PbtSpec | None = None
    enqueue: list[dict] = field(default_factory=list)
    """Trials the study runs before the sampler's, each a full point of the space (Optuna's
    ``enqueue_trial``): configs to start the search from."""
    control: dict | None = None
    """A point run first, as trial 0, and never pruned: what every trial is compared with."""


# Keys PBT may change during training: per-member values of the stacked update.
PBT_KEYS = SCHEDULE_KEYS  # what PBT may change during training


@dataclass
class PbtSpec:
    """``pbt:`` of a ``mode: pbt`` spec (Jaderberg et al. 2017, exploit by truncation)."""

    population: int = 8
    interval: int = 30_000
    """Env frames between exploit/explore rounds (a multiple of the members' eval_every)."""
    quantile: float = 0.25
    """The bottom quantile copies a member of the top quantile."""
    perturb: dict[str, list[float]] = field(default_factory=dict)
    """Per key, the factors a copied value is multiplied by (one picked at random)."""
    resample: float = 0.25
    """Probability that a key is drawn again from its distribution instead."""
    copy_buffer: bool = False
    seed: int = 0


def _pbt_spec(path: Path, raw, params: dict) -> PbtSpec:
    if not isinstance(raw, dict):
        raise _spec_error(path, f"pbt={raw!r} is invalid; allowed: a mapping")
    allowed = {f.name for f in dataclasses.fields(PbtSpec)}
    extra = sorted(set(raw) - allowed)
    if extra:
        raise _spec_error(path, f"pbt: unknown field {extra[0]!r}; allowed: {sorted(allowed)}")
    try:
        pbt = PbtSpec(**raw)
        checks = [
            (int(pbt.population) >= 2, "population", "an integer >= 2"),
            (int(pbt.interval) >= 1, "interval", "an integer >= 1 (env frames)"),
            (0 < float(pbt.quantile) <= 0.5, "quantile", "a number in (0, 0.5]"),
            (0 <= float(pbt.resample) <= 1, "resample", "a probability in [0, 1]"),
        ]
    except (TypeError, ValueError):
        raise _spec_error(path, f"pbt: {raw!r} has a value of the wrong type") from None
    for ok, name, allowed_text in checks:
        if not ok:
            raise _spec_error(
                path, f"pbt.{name}={getattr(pbt, name)!r} is invalid; allowed: {allowed_text}"
            )
    for key in params:
        if key not in PBT_KEYS:
            raise _spec_error(
                path, f"pbt cannot change {key} during training; allowed: {', '.join(PBT_KEYS)}"
            )
    for key, factors in pbt.perturb.items():
        if key not in params:
            raise _spec_error(path, f"pbt.perturb: {key!r} is not in params")
        if (
            not isinstance(factors, list)
            or not factors
            or not all(isinstance(f, int | float) and f > 0 for f in factors)
        ):
            raise _spec_error(
                path, f"pbt.perturb.{key}={factors!r}; allowed: a list of numbers > 0"
            )
    return pbt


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
    if dist.step is not None:
        step, whole = dist.step, dist.type == "int"
        number = not isinstance(step, bool) and isinstance(step, int | float)
        if not number or step <= 0 or (whole and not float(step).is_integer()):
            allowed = "an integer >= 1" if whole else "a number > 0"
            raise _spec_error(path, f"{key}: step={step!r} is invalid; allowed: {allowed}")
    if dist.type == "int" and not (float(dist.low).is_integer() and float(dist.high).is_integer()):
        raise _spec_error(path, f"{key}: int bounds must be integers")
    return dist


SPEC_FIELDS = (
    "base_overrides",
    "control",
    "enqueue",
    "heartbeat",
    "max_retry",
    "mode",
    "objective",
    "params",
    "pbt",
    "pruner",
    "sampler",
    "seeds_per_trial",
    "study",
)


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a search-space YAML file; any mistake is one :class:`UserError` line."""
    path = Path(path)
    raw = _read_spec(path)
    params = _spec_params(path, raw)
    _check_types(path, raw)
    objective = raw.get("objective") or {}
    heartbeat = raw.get("heartbeat") or {}
    study_name = str(raw.get("study") or path.stem)
    if not re.fullmatch(r"[A-Za-z0-9_.\-]+", study_name):
        raise _spec_error(
            path, f"study={study_name!r} is invalid; allowed: letters, digits, '_', '-', '.'"
        )
    aggregate = objective.get("aggregate", "last_k_mean")
    train_mean = aggregate == "train_mean_at_episode"
    spec = SweepSpec(
        path=path,
        study=study_name,
        params=params,
        metric=objective.get("metric", "train/episode_return" if train_mean else "eval/mean"),
        aggregate=aggregate,
        k=int(objective.get("k", 3)),
        direction=objective.get(
            "direction", "minimize" if aggregate == "frames_to_threshold" else "maximize"
        ),
        episode=objective.get("episode"),
        window=objective.get("window", 100),
        threshold=objective.get("threshold"),
        across_seeds=objective.get("across_seeds", "mean"),
        quantile=objective.get("quantile", 0.25),
        frame_budget=objective.get("frame_budget"),
        sampler=dict(raw.get("sampler") or {"name": "tpe"}),
        pruner=dict(raw.get("pruner") or {"name": "median"}),
        seeds_per_trial=int(raw.get("seeds_per_trial", 1)),
        base_overrides=[str(o) for o in raw.get("base_overrides") or []],
        heartbeat_interval=int(heartbeat.get("interval", 10)),
        grace_period=int(heartbeat.get("grace", 30)),
        max_retry=int(raw.get("max_retry", 3)),
    )
    _set_mode_and_points(spec, path, raw, params)
    _check_choices(spec)
    return spec


def _set_mode_and_points(spec: SweepSpec, path: Path, raw: dict, params: dict) -> None:
    """The spec's ``mode`` (and PBT's settings), its ``enqueue`` points and ``control``."""
    spec.mode = str(raw.get("mode", "search"))
    if spec.mode not in ("search", "pbt"):
        raise _spec_error(path, f"mode={spec.mode!r} is invalid; allowed: search, pbt")
    if spec.mode == "pbt":
        spec.pbt = _pbt_spec(path, raw.get("pbt") or {}, params)
    elif "pbt" in raw:
        raise _spec_error(path, "pbt: needs mode: pbt")
    spec.enqueue = _enqueued(path, raw.get("enqueue"), params)
    control = raw.get("control")
    if control is not None:
        if not isinstance(control, dict):
            allowed = "a mapping of every key of params"
            raise _spec_error(path, f"control={control!r} is invalid; allowed: {allowed}")
        spec.control = _enqueued(path, [control], params, "control")[0]


def _enqueued(path: Path, raw, params: dict[str, Distribution], name="enqueue") -> list[dict]:
    """``enqueue:`` (or ``control:``, one point): points each giving every searched key a
    value its distribution holds (a point the sampler could not draw would be a trial of
    another space)."""
    if raw is None:
        return []
    if not isinstance(raw, list) or not all(isinstance(p, dict) for p in raw):
        raise _spec_error(path, f"enqueue={raw!r} is invalid; allowed: a list of mappings")
    for n, point in enumerate(raw):
        where = f"{name}[{n}]" if name == "enqueue" else name
        missing = [k for k in params if k not in point]
        extra = [k for k in point if k not in params]
        if missing or extra:
            what = f"misses {missing[0]}" if missing else f"has {extra[0]}, not in params"
            raise _spec_error(path, f"{where} {what}; allowed: every key of params")
        for key, value in point.items():
            dist = params[key].optuna()
            try:
                held = dist._contains(dist.to_internal_repr(value))
            except (TypeError, ValueError):
                held = False
            if not held:
                raise _spec_error(path, f"{where}: {key}={value!r} is outside its distribution")
    return [dict(p) for p in raw]


def _specs_hint(path: Path) -> str:
    """``did you mean sweeps/future_work.yaml?`` or the specs in ``sweeps/`` (the working
    directory's, else the package's)."""
    from tatd3.command import SWEEPS_DIR
    from tatd3.config import closest

    folder = Path("sweeps") if Path("sweeps").is_dir() else SWEEPS_DIR
    specs = sorted(p.stem for p in folder.glob("*.yaml"))
    if not specs:
        return f"{folder} holds no spec"
    near = closest(path.stem, specs)
    shown = "sweeps" if folder == Path("sweeps") else str(folder)
    if near:
        return f"did you mean {shown}/{near}.yaml?"
    return f"specs in {shown}/: {', '.join(f'{s}.yaml' for s in specs)}"


def _read_spec(path: Path) -> dict:
    """The spec file's mapping, with no field the platform does not know."""
    if not path.is_file():
        raise UserError(f"sweep spec {str(path)!r} does not exist; {_specs_hint(path)}")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise _spec_error(path, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    extra = sorted(set(raw) - set(SPEC_FIELDS))
    if extra:
        raise _spec_error(path, f"unknown field {extra[0]!r}; allowed: {', '.join(SPEC_FIELDS)}")
    return raw


def _check_types(path: Path, raw: dict) -> None:
    """The spec's fields have the types they must have."""
    for name, kind in (("objective", dict), ("sampler", dict), ("pruner", dict),
                       ("heartbeat", dict), ("base_overrides", list)):  # fmt: skip
        if raw.get(name) is not None and not isinstance(raw[name], kind):
            what = "a mapping" if kind is dict else "a list"
            raise _spec_error(path, f"{name}={raw[name]!r} is invalid; allowed: {what}")
    objective, heartbeat = raw.get("objective") or {}, raw.get("heartbeat") or {}
    extra = sorted(set(objective) - set(OBJECTIVE_FIELDS))
    if extra:
        raise _spec_error(
            path, f"objective: unknown field {extra[0]!r}; allowed: {', '.join(OBJECTIVE_FIELDS)}"
        )
    quantile = objective.get("quantile", 0.25)
    if isinstance(quantile, bool) or not isinstance(quantile, int | float):
        raise _spec_error(path, f"objective.quantile={quantile!r} is invalid; allowed: a number")
    for name, value in (
        ("objective.k", objective.get("k", 3)),
        ("objective.window", objective.get("window", 100)),
        ("seeds_per_trial", raw.get("seeds_per_trial", 1)),
        ("max_retry", raw.get("max_retry", 3)),
        ("heartbeat.interval", heartbeat.get("interval", 10)),
        ("heartbeat.grace", heartbeat.get("grace", 30)),
    ):
        if isinstance(value, bool) or not isinstance(value, int):
            raise _spec_error(path, f"{name}={value!r} is invalid; allowed: an integer")


def _spec_params(path: Path, raw: dict) -> dict:
    """The search space: each config key and its distribution, checked."""
    params_raw = raw.get("params") or {}
    if not isinstance(params_raw, dict) or not params_raw:
        raise _spec_error(path, "'params' must map config keys to distributions")
    valid = searchable_keys()
    params = {}
    for key, dist in params_raw.items():
        if key not in valid:
            from tatd3.config import closest

            near = closest(key, valid)
            hint = f"did you mean {near}?" if near else f"valid keys: {', '.join(valid)}"
            raise _spec_error(path, f"unknown config key {key!r}; {hint}")
        params[key] = _distribution(path, key, dist)
    return params


def _check_choices(spec: SweepSpec) -> None:
    """The objective, sampler and pruner are among what the platform knows."""
    checks = [
        ("objective.metric", spec.metric, METRICS),
        ("objective.aggregate", spec.aggregate, AGGREGATES),
        ("objective.direction", spec.direction, ("maximize", "minimize")),
        ("sampler.name", spec.sampler.get("name"), SAMPLERS),
        ("pruner.name", spec.pruner.get("name"), PRUNERS),
    ]
    for name, value, choices in checks:
        if value not in choices:
            raise _spec_error(
                spec.path, f"{name}={value!r} is invalid; allowed: {', '.join(choices)}"
            )
    if spec.seeds_per_trial < 1 or spec.k < 1:
        raise _spec_error(spec.path, "seeds_per_trial and objective.k must be >= 1")
    wanted = "train/episode_return" if spec.aggregate == "train_mean_at_episode" else "eval/mean"
    if spec.metric != wanted:
        raise _spec_error(
            spec.path,
            f"objective.metric={spec.metric!r} does not go with aggregate {spec.aggregate}; "
            f"allowed: {wanted}",
        )
    from tatd3.sweep.measures import Measure

    Measure.of(spec).check(f"sweep spec {spec.path}")


def format_value(value: Any) -> str:
    """A sampled value as a Hydra override value."""
    if value is None:
        return "null"
    if isinstance(value, float):
        return repr(value)
    return str(value)
