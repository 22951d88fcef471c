"""What a sweep does with a loaded spec (:mod:`tatd3.sweep.spec`): check it against the
config and the population, build its sampler, record it, and compare it with the record a
study keeps."""

from __future__ import annotations

import dataclasses

import optuna

from tatd3.errors import UserError
from tatd3.sweep.pruning import build, make_pruner
from tatd3.sweep.spec import Distribution, SweepSpec, _spec_error, format_value


def boundary_values(dist: Distribution) -> list:
    """The values at the edges of what ``dist`` can give: each choice, or ``low`` and
    ``high``."""
    if dist.type == "categorical":
        return list(dist.choices)
    if dist.type == "int":
        return [int(dist.low), int(dist.high)]
    return [float(dist.low), float(dist.high)]


def check_space(spec: SweepSpec, overrides: list[str], make_config) -> None:
    """Every value the spec's distributions can give at their edges makes a config the run
    accepts (``make_config`` validates it), before the study exists: one line naming the
    key, the value and why, so that a corrected spec can still use the study's name."""
    from tatd3.sweep.measures import Measure, frame_budget

    measure, where = Measure.of(spec), f"sweep spec {spec.path}"
    base = [*spec.base_overrides, *overrides]
    first = make_config(base)
    measure.check_reachable(first, where)
    for key, dist in spec.params.items():
        for value in boundary_values(dist):
            try:
                config = make_config([*base, f"{key}={format_value(value)}"])
            except UserError as exc:
                raise _spec_error(
                    spec.path, f"{key} can be {format_value(value)}, which a run refuses: {exc}"
                ) from None
            measure.check_reachable(config, f"{where} ({key}={format_value(value)})")
            censored = measure.aggregate == "frames_to_threshold" and not measure.frame_budget
            if censored and frame_budget(config) != frame_budget(first):
                raise _spec_error(
                    spec.path,
                    f"{key}={format_value(value)} gives trials a budget of "
                    f"{frame_budget(config)} frames, not {frame_budget(first)}: "
                    "frames_to_threshold censors every trial at one budget; set "
                    "objective.frame_budget (at least "
                    "the largest trial's train.total_steps x env.action_repeat)",
                )
    named = [("control", spec.control)] if spec.control else []
    for where, point in named + [(f"enqueue[{n}]", p) for n, p in enumerate(spec.enqueue)]:
        try:
            make_config([*base, *(f"{k}={format_value(v)}" for k, v in point.items())])
        except UserError as exc:
            raise _spec_error(spec.path, f"{where} makes a config a run refuses: {exc}") from None


def check_sampler_and_pruner(spec: SweepSpec) -> None:
    """The spec's sampler and pruner options are ones Optuna accepts: one line if not."""
    for kind, make, cfg in (
        ("sampler", make_sampler, spec.sampler),
        ("pruner", make_pruner, spec.pruner),
    ):
        try:
            make(cfg)
        except UserError:
            raise
        except (ValueError, TypeError) as exc:
            raise _spec_error(spec.path, f"{kind} {cfg['name']}: {exc}") from None


def make_sampler(cfg: dict, worker: int = 0) -> optuna.samplers.BaseSampler:
    """The spec's sampler; each worker gets its own seed so workers don't repeat each other."""
    kwargs = {k: v for k, v in cfg.items() if k != "name"}
    if kwargs.get("seed") is not None:
        kwargs["seed"] = int(kwargs["seed"]) + worker
    if cfg["name"] == "tpe":
        # Concurrent asks (a population's slots, several workers) must not all get the same
        # suggestion: running trials count as bad until they finish.
        kwargs.setdefault("constant_liar", True)
    return build("sampler", SAMPLER_CLASSES, cfg["name"], kwargs)


SAMPLER_CLASSES = {
    "tpe": optuna.samplers.TPESampler,
    "random": optuna.samplers.RandomSampler,
    "cmaes": optuna.samplers.CmaEsSampler,
    "qmc": optuna.samplers.QMCSampler,
    "gp": optuna.samplers.GPSampler,
}


# Command-line overrides that change how trials run here, not what they learn: a study may
# go on with other values of these (another machine, another store, quieter logs).
RUN_ONLY_KEYS = (
    "tracking", "hydra", "device", "train.progress", "train.threads", "train.checkpoint_every",
    "train.log_every", "train.keep_eval_policies",
)  # fmt: skip


def _override_key(override: str) -> str:
    """``train.total_steps`` of ``train.total_steps=9`` (``+``/``~`` prefixes dropped)."""
    return override.partition("=")[0].lstrip("+~")


def trial_overrides(overrides: list[str]) -> list[str]:
    """The command-line overrides that shape what every trial learns (not RUN_ONLY_KEYS)."""
    kept = []
    for override in overrides:
        key = _override_key(override)
        if not any(key == k or key.startswith(k + ".") for k in RUN_ONLY_KEYS):
            kept.append(override)
    return kept


def spec_summary(spec: SweepSpec, overrides: list[str] | None = None) -> dict:
    """What the study remembers of its spec (for ``best`` and resumption checks), with the
    command line's train overrides that shape what trials learn."""
    summary = {
        "path": str(spec.path),
        "metric": spec.metric,
        "aggregate": spec.aggregate,
        "k": spec.k,
        "direction": spec.direction,
        "episode": spec.episode,
        "window": spec.window,
        "threshold": spec.threshold,
        "across_seeds": spec.across_seeds,
        "quantile": spec.quantile,
        "frame_budget": spec.frame_budget,
        "seeds_per_trial": spec.seeds_per_trial,
        "max_retry": spec.max_retry,
        "params": sorted(spec.params),
        "space": {
            key: {k: v for k, v in dataclasses.asdict(d).items() if k != "key" and v is not None}
            for key, d in sorted(spec.params.items())
        },
        "base_overrides": list(spec.base_overrides),
        "mode": spec.mode,
    }
    if overrides is not None:
        summary["overrides"] = trial_overrides(overrides)
    return summary


# What may not change while a study runs: its trials would no longer be comparable.
FIXED_SPEC_KEYS = (
    "metric", "aggregate", "k", "direction", "episode", "window", "threshold", "across_seeds",
    "quantile", "frame_budget", "seeds_per_trial", "params", "space",
    "base_overrides", "mode", "overrides",
)  # fmt: skip


def _without_budget(overrides: list[str]) -> list[str]:
    return [o for o in overrides if _override_key(o) != "train.total_steps"]


def spec_changes(stored: dict, spec: SweepSpec, overrides: list[str] | None = None) -> list[str]:
    """``key: before -> now`` for each fixed part of the spec (and of the command line's
    ``overrides``) that differs from what the study stored when it started (parts an
    older study did not store are not compared). A PBT's command-line
    ``train.total_steps`` may change: its members share one budget, which a rerun may
    extend or cut, as ``tatd3 train resume=`` may (not below the steps done: ``tatd3
    sweep`` refuses that before it resumes)."""
    now = spec_summary(spec, overrides)
    changes = []
    for key in FIXED_SPEC_KEYS:
        if key not in stored or key not in now or stored[key] == now[key]:
            continue
        before, after = stored[key], now[key]
        if key == "overrides" and spec.mode == "pbt":
            before, after = _without_budget(before), _without_budget(after)
            if before == after:
                continue
        if isinstance(before, dict) and isinstance(after, dict):
            for name in sorted(set(before) | set(after)):
                if before.get(name) != after.get(name):
                    changes.append(f"{key}.{name}: {before.get(name)} -> {after.get(name)}")
        elif isinstance(before, list) and isinstance(after, list):
            gone = [x for x in before if x not in after]
            new = [x for x in after if x not in before]
            changes.append(f"{key}: " + ", ".join([f"-{x}" for x in gone] + [f"+{x}" for x in new]))
        else:
            changes.append(f"{key}: {before!r} -> {after!r}")
    return changes


# Searched keys that change the stacked tensors' shapes, or what a step is (frames per
# action, updates per step), cannot share one population: they go in a population=1 study.
SHAPE_KEYS = (
    "env.id", "agent.hidden_sizes", "agent.n_actors", "agent.precision", "agent.actor_q",
    "agent.action_selection", "env.action_repeat", "train.utd",
)  # fmt: skip


def check_population_spec(spec, population: int) -> None:
    """Refuse, in one line, a spec that a population of ``population`` cannot run."""
    if population < spec.seeds_per_trial:
        raise UserError(
            f"population={population} is below seeds_per_trial={spec.seeds_per_trial}; "
            f"allowed: population >= {spec.seeds_per_trial}"
        )
    shaped = [k for k in spec.params if k in SHAPE_KEYS]
    if shaped and population > 1:
        raise UserError(
            f"sweep spec {spec.path}: {shaped[0]} changes the ensemble's shape or what a step "
            "is, so its trials cannot share a population; use population=1 or take it out of "
            f"params (such keys: {', '.join(SHAPE_KEYS)})"
        )
