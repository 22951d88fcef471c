"""Populations: which members a config stands for, and what they must share.

A population is P members trained in lockstep in one process as one stacked ensemble
(docs/design.md, "Populations"). Members share what fixes the tensors' shapes and the
loop's rhythm, and own everything else.
"""

from __future__ import annotations

import copy
import uuid

from tatd3.config import SHARED_AGENT_KEYS, Config, flatten, from_dict, to_dict
from tatd3.errors import UserError

# One value per population: the stacked tensors' shapes, the update's form, the loop.
SHARED_KEYS = (
    "env.id",
    *(f"agent.{key}" for key in SHARED_AGENT_KEYS),
    "device",
    "train.utd",
    "train.threads",
    "train.checkpoint_every",
    "train.log_every",
    "train.progress",
    "tracking.enabled",
)


def is_population(config: Config) -> bool:
    """Whether ``config`` asks for a population (``train.seeds`` or ``population``)."""
    return config.train.seeds is not None or bool(config.population)


def _set(tree: dict, dotted: str, value) -> None:
    node = tree
    parts = dotted.split(".")
    for part in parts[:-1]:
        if not isinstance(node.get(part), dict):
            raise UserError(f"population: {dotted!r} is not a config key")
        node = node[part]
    if parts[-1] not in node:
        raise UserError(f"population: {dotted!r} is not a config key")
    node[parts[-1]] = value


def member_configs(config: Config) -> list[Config]:
    """Every member's own, validated config: each ``population`` entry x each seed."""
    base = to_dict(config)
    base["population"] = []
    seeds = config.train.seeds if config.train.seeds is not None else [config.train.seed]
    base["train"]["seeds"] = None
    members = []
    for overrides in config.population or [{}]:
        if not isinstance(overrides, dict):
            raise UserError(f"population entry {overrides!r} is invalid; allowed: a mapping")
        flat = flatten(overrides)
        for key in flat:
            if key in ("population", "train.seeds") or key.startswith("tags"):
                raise UserError(f"population: {key!r} cannot be set per member")
        for seed in seeds:
            raw = copy.deepcopy(base)
            raw["train"]["seed"] = seed
            for key, value in flat.items():
                _set(raw, key, value)
            members.append(from_dict(raw))
    check_shared(members)
    return members


def shared_values(config: Config) -> list:
    """``config``'s value of each of :data:`SHARED_KEYS`: one population's members agree on
    every one."""
    flat = flatten(to_dict(config))
    return [flat.get(key) for key in SHARED_KEYS]


def shape_key(config: Config) -> str:
    """A short digest of :func:`shared_values`: configs with one key can share a population
    (the name of the folder a group of them trains in)."""
    import hashlib

    return hashlib.sha256(repr(shared_values(config)).encode()).hexdigest()[:8]


def check_shared(configs: list[Config]) -> None:
    """Refuse, in one line naming the key, members that differ where they must not."""
    shared = [shared_values(c) for c in configs]
    for k, key in enumerate(SHARED_KEYS):
        values = [row[k] for row in shared]
        if any(v != values[0] for v in values[1:]):
            other = next(v for v in values if v != values[0])
            raise UserError(
                f"population members differ in {key} ({values[0]!r} and {other!r}); it must be "
                f"one value per population: allowed to differ are every key but "
                + ", ".join(SHARED_KEYS)
            )
    seeds = [c.train.seed for c in configs]
    if len(set(seeds)) != len(seeds) and len({str(flatten(to_dict(c))) for c in configs}) < len(
        configs
    ):
        raise UserError(f"population has identical members (seeds {seeds}); give distinct seeds")


def new_population_id() -> str:
    """A short id tagging every member's MLflow run."""
    return uuid.uuid4().hex[:8]


def member_dir_name(index: int, config: Config) -> str:
    """``m<index>-s<seed>``: a member's run directory inside the population's."""
    return f"m{index}-s{config.train.seed}"
