"""Typed settings for tatd3.

The dataclasses below are both the Hydra schema (registered in the ConfigStore, so a
misspelt key or a non-numeric learning rate is rejected while composing) and the plain
values the library works with: the CLI converts the composed ``DictConfig`` with
:func:`from_dictconfig` and nothing else in the library touches OmegaConf.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from tatd3.errors import UserError

ACTOR_Q = ("min", "q1")
ACTION_SELECTION = ("mean", "best_q")
NOISE_SCHEDULES = ("constant", "linear", "exponential")
LR_SCHEDULES = ("constant", "linear", "cosine")
PRECISIONS = ("fp32", "bf16", "bf16_fp32_heads", "auto")
# The precisions whose matmuls run in bf16 (bf16_fp32_heads: all but each network's last).
BF16 = ("bf16", "bf16_fp32_heads")
NOISE_TYPES = ("gaussian", "pink")


@dataclass
class EnvConfig:
    """Which environment to train on and how its reward is shaped for learning."""

    id: str = "BipedalWalker-v3"
    """Any gymnasium id with Box observation and action spaces."""
    fall_penalty: float | None = None
    """Replaces BipedalWalker's -100 on a fall (None keeps it)."""
    reward_scale: float = 1.0
    """Multiplies the learning reward; logged returns stay the original ones."""
    action_repeat: int = 1
    """Each agent action is applied this many env steps (rewards summed)."""


@dataclass
class AgentConfig:
    """TATD3 hyperparameters; TD3's defaults unless a sweep here found better."""

    n_actors: int = 2
    """Number of actors K; 1 is plain TD3."""
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    batch_size: int = 256
    buffer_size: int = 1_000_000
    exploration_noise: float = 0.1
    """Std of the Gaussian behaviour noise (action units, actions in [-1, 1])."""
    exploration_noise_final: float = 0.1
    noise_schedule: str = "constant"
    """constant, linear or exponential decay to exploration_noise_final."""
    noise_decay_steps: int = 500_000
    noise_type: str = "gaussian"
    """gaussian (TD3's, white in time) or pink (1/f in time, drawn per episode: tatd3.noise)."""
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2
    tau: float = 0.005
    gamma: float = 0.99
    hidden_sizes: list[int] = field(default_factory=lambda: [400, 300])
    actor_q: str = "min"
    """min: actors maximise min(Q1, Q2) (the seed's lower Q); q1: TD3's rule."""
    action_selection: str = "mean"
    """mean of the actors, or best_q: the actor whose action has the larger min Q."""
    lr_schedule: str = "constant"
    """constant, linear or cosine decay of both learning rates to 0 over the run."""
    precision: str = "fp32"
    """fp32, bf16 (autocast matmuls), bf16_fp32_heads (bf16 but each network's output layer
    in fp32: Q values and actions carry fp32's 24 bits, not bf16's 8), or auto."""
    n_step: int = 1
    """Steps of the TD target's return: sum_{i<n} gamma^i r_{t+i} + gamma^n min Q'(s_{t+n}),
    fewer where the episode ends first; 1 is TD3's."""
    critic_layer_norm: bool = False
    """A LayerNorm after each of the critics' hidden layers, before the ReLU (DroQ, RLPD)."""
    critic_penultimate_norm: bool = False
    """The critics' last hidden features scaled to unit norm (Bjorck et al., ICLR 2022)."""
    critic_dropout: float = 0.0
    """Dropout rate after each of the critics' hidden affine maps, before their LayerNorm, in
    every critic forward of an update (DroQ: Hiraoka et al., ICLR 2022); 0 is none."""


# What fixes the stacked networks' shapes (or the update's form): one value per population.
SHARED_AGENT_KEYS = ("n_actors", "hidden_sizes", "precision", "actor_q", "action_selection",
                     "critic_layer_norm", "critic_penultimate_norm", "critic_dropout")  # fmt: skip


@dataclass
class TrainConfig:
    """The training loop's budget and bookkeeping."""

    total_steps: int = 1_000_000
    max_episodes: int | None = None
    learning_starts: int | None = None
    """Random-action steps before learning; None: 10% of total_steps, at most 10,000."""
    learning_starts_episodes: int | None = None
    """Random actions end after this many episodes too, where that comes first: a seed whose
    random episodes are short spends fewer of an episode budget before it learns."""
    utd: int = 1
    """Gradient updates per env step."""
    eval_every: int | None = None
    """Steps between evaluations; None: total_steps / 10, clamped to [1,000, 10,000]."""
    eval_episodes: int = 10
    seed: int = 0
    seeds: list[int] | None = None
    """Train these seeds as a population (train.seed is then unused); see ``workers``."""
    workers: int = 0
    """Processes a population trains in, each with its share of the members: 0 (auto) is one
    a core, with one torch thread each unless ``threads`` asks for more (one matrix product a
    core runs faster than one split over cores); 1 is one process on ``threads``."""
    checkpoint_every: int = 20_000
    keep_eval_policies: bool = False
    """Also save each evaluated policy as checkpoints/evals/<env frames>.pt (actor only)."""
    threads: int = 0
    """torch threads; 0 means all cores, or ``$OMP_NUM_THREADS`` when that is set and smaller."""
    progress: bool = True
    log_every: int = 1_000
    """Env steps between loss/Q/steps-per-second metrics."""
    schedule: list[dict[str, Any]] = field(default_factory=list)
    """Hyperparameter changes during training, e.g. ``[{step: 10000, agent.actor_lr: 2.0e-4}]``:
    from agent step ``step`` on, the listed values hold (a PBT member's schedule replayed)."""


DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"


@dataclass
class TrackingConfig:
    """Where runs are recorded."""

    enabled: bool = True
    uri: str = DEFAULT_TRACKING_URI
    """Where runs go; conf/tracking/mlflow.yaml defaults it to ``$MLFLOW_TRACKING_URI``."""
    experiment: str = "tatd3"
    video: bool = True
    run_name: str | None = None


@dataclass
class Config:
    """Everything one training run needs."""

    env: EnvConfig = field(default_factory=EnvConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    device: str = "auto"
    """auto (CUDA when present), cpu or cuda."""
    resume: str | None = None
    """A run directory to continue from its latest checkpoint."""
    tags: dict[str, str] = field(default_factory=dict)
    population: list[dict[str, Any]] = field(default_factory=list)
    """Members of a population, each a mapping of config keys to its own values (e.g.
    ``{agent.actor_lr: 3.0e-4}``); combined with every seed of ``train.seeds``."""


SCHEDULE_KEYS = (
    "agent.actor_lr",
    "agent.critic_lr",
    "agent.exploration_noise",
    "agent.policy_noise",
    "agent.noise_clip",
    "agent.tau",
    "agent.gamma",
    "agent.batch_size",
)
"""What may change during training (``train.schedule``, PBT's explore)."""


def scheduled_agent(agent: AgentConfig, schedule: list[dict], step: int) -> AgentConfig:
    """The agent's values at agent step ``step``: every schedule entry up to it applied."""
    for entry in schedule:
        if entry["step"] > step:
            break
        changes = {k.split(".", 1)[1]: v for k, v in entry.items() if k != "step"}
        agent = dataclasses.replace(agent, **changes)
    return agent


def _check_schedule(config: Config) -> None:
    schedule = config.train.schedule
    _check(isinstance(schedule, list), "train.schedule", schedule, "a list of mappings")
    last = -1
    for entry in schedule:
        _check(
            isinstance(entry, dict) and isinstance(entry.get("step"), int),
            "train.schedule",
            entry,
            "mappings with an integer 'step' and agent values, e.g. {step: 10000, agent.tau: 0.01}",
        )
        step = entry["step"]
        _check(step > last, "train.schedule step", step, f"an integer > {last} (steps increase)")
        last = step
        for key in entry:
            if key != "step":
                _check(key in SCHEDULE_KEYS, "train.schedule key", key, ", ".join(SCHEDULE_KEYS))
    if schedule:
        # Every scheduled value must pass the checks its key has at the start.
        for entry in schedule:
            agent = scheduled_agent(config.agent, schedule, entry["step"])
            train = dataclasses.replace(config.train, schedule=[])
            try:
                validate(dataclasses.replace(config, agent=agent, train=train))
            except UserError as exc:
                raise UserError(f"train.schedule step {entry['step']}: {exc}") from None


def register_configs() -> None:
    """Register the schema so Hydra validates types and key names while composing."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="tatd3_schema", node=Config)


def from_dictconfig(cfg: Any) -> Config:
    """Turn a composed (Dict)Config into plain dataclasses and validate the values."""
    from omegaconf import OmegaConf, open_dict

    if "hydra" in cfg:  # Hydra's own node (run dirs, job number) is not the run's config
        cfg = cfg.copy()
        with open_dict(cfg):
            del cfg["hydra"]
    return from_dict(OmegaConf.to_container(cfg, resolve=True))


def config_keys() -> list[str]:
    """Every key a user may set: the sections' dotted keys and the top-level ones."""
    keys = []
    for f in dataclasses.fields(Config):
        factory = f.default_factory
        if factory is not dataclasses.MISSING and dataclasses.is_dataclass(factory()):
            keys += [f"{f.name}.{g.name}" for g in dataclasses.fields(factory())]
        else:
            keys.append(f.name)
    return keys


def closest(name: str, candidates) -> str | None:
    """The candidate ``name`` is most likely a misspelling of (``agent.batchsize``:
    ``agent.batch_size``; ``train.batch_size``: ``agent.batch_size``), or None."""
    import difflib

    candidates = list(candidates)
    found = difflib.get_close_matches(name, candidates, n=1, cutoff=0.75)
    if not found and "." in name:  # the right key in the wrong section
        leaf = name.rpartition(".")[2]
        found = [c for c in candidates if c.rpartition(".")[2] == leaf][:1]
    return found[0] if found else None


def unknown_key(name: str, allowed: list[str]) -> str:
    """``unknown config key 'x'; did you mean y?``, or the list of what is allowed when no
    key is near."""
    near = closest(name, config_keys() if "." in name else allowed)
    if near:
        return f"unknown config key '{name}'; did you mean {near}? (tatd3 train --help lists all)"
    return f"unknown config key '{name}'; allowed: {', '.join(allowed)}"


def from_dict(raw: dict) -> Config:
    """Build a validated :class:`Config` from nested plain dicts (e.g. a saved config)."""
    known = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise UserError(unknown_key(unknown[0], sorted(known)))
    sections = {}
    for name, cls in (
        ("env", EnvConfig),
        ("agent", AgentConfig),
        ("train", TrainConfig),
        ("tracking", TrackingConfig),
    ):
        values = dict(raw.get(name) or {})
        allowed = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(values) - allowed)
        if bad:
            raise UserError(
                unknown_key(f"{name}.{bad[0]}", [f"{name}.{k}" for k in sorted(allowed)])
            )
        sections[name] = cls(**values)
    if not sections["tracking"].uri:  # MLFLOW_TRACKING_URI set but empty: unset, as in MLflow
        sections["tracking"].uri = DEFAULT_TRACKING_URI
    rest = {k: v for k, v in raw.items() if k not in sections}
    config = Config(**sections, **rest)
    validate(config)
    return resolve_auto(config)


def resolve_auto(config: Config) -> Config:
    """Replace the budget-relative ``None`` defaults by concrete numbers."""
    t = config.train
    if t.learning_starts is None:
        t.learning_starts = min(10_000, t.total_steps // 10)
    if t.eval_every is None:
        t.eval_every = max(1_000, min(10_000, t.total_steps // 10))
    return config


def to_dict(config: Config) -> dict:
    """Nested plain dict of a config (what checkpoints and MLflow store)."""
    return dataclasses.asdict(config)


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """Dotted keys of a nested dict: {'agent': {'tau': 1}} -> {'agent.tau': 1}."""
    out: dict[str, Any] = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(flatten(value, f"{name}."))
        else:
            out[name] = value
    return out


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise UserError(f"{name}={value!r} is not a number")
    if not math.isfinite(value):
        raise UserError(f"{name}={value!r} is invalid; allowed: a finite number")
    return float(value)


def _check(cond: bool, name: str, value: Any, allowed: str) -> None:
    if not cond:
        raise UserError(f"{name}={value!r} is invalid; allowed: {allowed}")


def _positive(name: str, value: Any) -> None:
    _check(_number(name, value) > 0, name, value, "a number > 0")


def _positive_int(name: str, value: Any) -> None:
    _check(isinstance(value, int) and value > 0, name, value, "an integer >= 1")


def _non_negative(name: str, value: Any) -> None:
    _check(_number(name, value) >= 0, name, value, "a number >= 0")


def _choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    _check(value in choices, name, value, " or ".join(choices))


# gymnasium seeds must be >= 0, and torch's generators take a signed 64-bit seed; a run draws
# its streams from seed, seed + 1, seed + 2 and its evaluation episodes from seed + 1,000,000
# + k, so the top of the range is kept clear for them.
MAX_SEED = 2**62
SEED_RANGE = f"an integer from 0 to {MAX_SEED}"


def _is_seed(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= MAX_SEED


def validate(config: Config) -> None:
    """Raise :class:`UserError` naming the first bad value and what is allowed."""
    _validate_agent(config.agent)
    _validate_train(config.train)
    e = config.env
    if e.fall_penalty is not None:
        _number("env.fall_penalty", e.fall_penalty)
    _positive("env.reward_scale", e.reward_scale)
    _positive_int("env.action_repeat", e.action_repeat)
    _choice("device", config.device, ("auto", "cpu", "cuda"))
    if config.device == "cuda":
        import torch  # only here: a CPU run's refusals need not load it

        if not torch.cuda.is_available():
            raise UserError(
                "device='cuda' is invalid here: torch sees no CUDA device; allowed: auto or cpu"
            )
    _check_schedule(config)


def _validate_agent(a: AgentConfig) -> None:
    _positive_int("agent.n_actors", a.n_actors)
    _positive("agent.actor_lr", a.actor_lr)
    _positive("agent.critic_lr", a.critic_lr)
    _positive_int("agent.batch_size", a.batch_size)
    _positive_int("agent.buffer_size", a.buffer_size)
    _non_negative("agent.exploration_noise", a.exploration_noise)
    _non_negative("agent.exploration_noise_final", a.exploration_noise_final)
    _choice("agent.noise_schedule", a.noise_schedule, NOISE_SCHEDULES)
    _positive_int("agent.noise_decay_steps", a.noise_decay_steps)
    _non_negative("agent.policy_noise", a.policy_noise)
    _non_negative("agent.noise_clip", a.noise_clip)
    _positive_int("agent.policy_delay", a.policy_delay)
    _positive_int("agent.n_step", a.n_step)
    _check(0.0 <= a.critic_dropout < 1.0, "agent.critic_dropout", a.critic_dropout,
           "a rate in [0, 1)")  # fmt: skip
    _choice("agent.noise_type", a.noise_type, NOISE_TYPES)
    _check(0 < _number("agent.tau", a.tau) <= 1, "agent.tau", a.tau, "a number in (0, 1]")
    _check(0 <= _number("agent.gamma", a.gamma) <= 1, "agent.gamma", a.gamma, "in [0, 1]")
    _check(
        len(a.hidden_sizes) >= 1 and all(isinstance(h, int) and h > 0 for h in a.hidden_sizes),
        "agent.hidden_sizes",
        a.hidden_sizes,
        "a non-empty list of positive integers",
    )
    _choice("agent.actor_q", a.actor_q, ACTOR_Q)
    _choice("agent.action_selection", a.action_selection, ACTION_SELECTION)
    _choice("agent.lr_schedule", a.lr_schedule, LR_SCHEDULES)
    _choice("agent.precision", a.precision, PRECISIONS)


def _validate_train(t: TrainConfig) -> None:
    _positive_int("train.total_steps", t.total_steps)
    if t.max_episodes is not None:
        _positive_int("train.max_episodes", t.max_episodes)
    if t.learning_starts is not None:
        _check(
            isinstance(t.learning_starts, int) and t.learning_starts >= 0,
            "train.learning_starts",
            t.learning_starts,
            "an integer >= 0, or null for 10% of total_steps",
        )
    if t.learning_starts_episodes is not None:
        _positive_int("train.learning_starts_episodes", t.learning_starts_episodes)
    _positive_int("train.utd", t.utd)
    if t.eval_every is not None:
        _positive_int("train.eval_every", t.eval_every)
    _positive_int("train.eval_episodes", t.eval_episodes)
    _positive_int("train.checkpoint_every", t.checkpoint_every)
    _positive_int("train.log_every", t.log_every)
    _check(
        isinstance(t.threads, int) and t.threads >= 0, "train.threads", t.threads, "integer >= 0"
    )
    _check(
        isinstance(t.workers, int) and t.workers >= 0, "train.workers", t.workers,
        "integer >= 0 (0: one process a core)",
    )  # fmt: skip
    _check(_is_seed(t.seed), "train.seed", t.seed, SEED_RANGE)
    if t.seeds is not None:
        _check(
            len(t.seeds) >= 1 and all(_is_seed(x) for x in t.seeds),
            "train.seeds",
            t.seeds,
            f"a non-empty list of integers, each {SEED_RANGE}, or null",
        )
        _check(len(set(t.seeds)) == len(t.seeds), "train.seeds", t.seeds, "distinct seeds")
