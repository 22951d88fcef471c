"""What every verb's command line needs: ``key=value`` parsing, config composition, paths.

This is the only module that turns Hydra's ``DictConfig`` into the library's typed
settings (:func:`load_config`), and the place where a user's mistake becomes one line on
stderr and exit code 2 (:func:`fail`). The verbs (``tatd3.train_cli``, ``tatd3.sweep.cli``,
``tatd3.sweep.best_cli``, ``tatd3.report``, ``tatd3.bench``, ``tatd3.compare``) import it;
none imports the dispatcher ``tatd3.cli``.
"""

from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path

from tatd3.config import Config, from_dictconfig, register_configs
from tatd3.errors import UserError

PACKAGE_ROOT = Path(__file__).resolve().parent.parent
CONF_DIR = Path(os.environ.get("TATD3_CONF_DIR", PACKAGE_ROOT / "conf")).resolve()
EXPERIMENT_DIR = CONF_DIR / "experiment"
SWEEPS_DIR = PACKAGE_ROOT / "sweeps"
CONFIG_GROUPS = ("env", "agent", "train", "tracking")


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
            from tatd3.config import closest

            near = closest(key, allowed) if sep else None
            if near:
                raise UserError(f"unknown argument {arg!r} for {verb}; did you mean {near}=?")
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


def parse_int(key: str, value: str) -> int:
    """``int(value)``, or a one-line error naming the key."""
    try:
        return int(value)
    except ValueError:
        raise UserError(f"{key}={value!r} is not an integer") from None


def check_writable(key: str, value: str, path: Path) -> None:
    """Refuse an output ``path`` (given as ``key=value``) that cannot be written, before
    anything is printed or made: the nearest folder that exists must be a folder this user
    can write in (a path under a file cannot, nor one in /proc or /sys, where even root's
    new files are refused)."""
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"{key}={value!r} cannot be written: {parent} is a file")
    kernel = parent.resolve().parts[1:2] in (("proc",), ("sys",))
    if kernel or not os.access(parent, os.W_OK):
        raise UserError(
            f"{key}={value!r} cannot be written: {parent} does not take new files; allowed: "
            "a path in a folder this user can write in"
        )


# --------------------------------------------------------------------------- config tree
def local_conf() -> Path | None:
    """The working directory's own ``conf/`` (where ``tatd3 best`` exports, wherever tatd3 is
    installed), when there is one and it is not the package's."""
    local = (Path.cwd() / "conf").resolve()
    return local if local.is_dir() and local != CONF_DIR else None


def check_experiment(key: str, value: str) -> None:
    """``value`` names an experiment (``conf/experiment/<value>.yaml``, the package's or the
    working directory's), else a one-line :class:`UserError` that lists them."""
    known = sorted(p.stem for p in (CONF_DIR / "experiment").glob("*.yaml"))
    local = local_conf()
    if local is not None:
        known += sorted(p.stem for p in (local / "experiment").glob("*.yaml"))
    if value not in known:
        raise UserError(
            f"{key}={value!r} is not an experiment; allowed: one of {', '.join(known)}, or "
            'overrides such as "agent.actor_lr=0.001 agent.batch_size=256"'
        )


def best_dir() -> Path:
    """Where ``tatd3 best`` exports a study's winner: the working directory's
    ``conf/experiment/best/`` (in a clone, the clone's own), found by every verb through
    Hydra's search path (:func:`compose_config`), never the installed package's tree."""
    return Path.cwd() / "conf" / "experiment" / "best"


def config_groups() -> dict[str, list[str]]:
    """The choices of each config group, read from the trees (``conf/<group>/*.yaml``: the
    package's, and the working directory's)."""
    groups = {}
    roots = [CONF_DIR, *filter(None, [local_conf()])]
    for group in (*CONFIG_GROUPS, "experiment"):
        found = set()
        for folder in (root / group for root in roots):
            found |= {str(p.relative_to(folder).with_suffix("")) for p in folder.rglob("*.yaml")}
        groups[group] = sorted(found)
    return groups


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
            from tatd3.config import unknown_key

            return unknown_key(key, valid_keys_hint(key).removeprefix("allowed: ").split(", "))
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


def compose_config(overrides: list[str], with_hydra: bool = False):
    """Compose ``conf/config.yaml`` with overrides (Hydra's compose API).

    ``with_hydra`` keeps the ``hydra`` node (run and sweep dirs), which ``train`` needs.
    """
    from hydra import compose, initialize_config_dir

    register_configs()
    local = local_conf()
    if local is not None:  # the working directory's conf/ (its exports) is searched too
        overrides = [f"hydra.searchpath=[file://{local}]", *overrides]
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            return compose(
                config_name="config", overrides=overrides, return_hydra_config=with_hydra
            )
    except UserError:
        raise
    except Exception as exc:  # Hydra and OmegaConf raise many types for bad overrides
        raise UserError(describe_hydra_error(exc)) from None


def typed(cfg) -> Config:
    """The typed, validated :class:`Config` of a composed ``DictConfig``."""
    from tatd3.envs import check_env_id

    config = from_dictconfig(cfg)
    check_env_id(config.env.id)
    return config


def load_config(overrides: list[str]) -> Config:
    """Composed, typed and validated config for one set of overrides."""
    return typed(compose_config(overrides))


_COMPOSED: dict[tuple, Config] = {}


def load_config_once(overrides: list[str]) -> Config:
    """:func:`load_config` for a command that reads the same runs' configs again and again
    (compare: its plan, its split, each population's check and start): one composition per
    set of overrides, a copy each time (Hydra's compose costs about 0.1 s of a core). The
    working directory (its ``conf/``) and the tracking URI's variable are part of the key."""
    import copy

    key = (tuple(overrides), os.getcwd(), os.environ.get("MLFLOW_TRACKING_URI"))
    if key not in _COMPOSED:
        _COMPOSED[key] = load_config(overrides)
    return copy.deepcopy(_COMPOSED[key])


def expand_multirun(overrides: list[str]) -> list[list[str]]:
    """Every combination a ``-m`` override list stands for, first override slowest.

    The same rule as Hydra's basic sweeper, through the public override parser: Hydra
    offers no public function that expands a sweep without also launching it.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:
        raise UserError(describe_hydra_error(exc)) from None
    choices = []
    for override in parsed:
        if override.is_sweep_override():
            key = override.get_key_element()
            choices.append([f"{key}={value}" for value in override.sweep_string_iterator()])
        else:
            choices.append([override.input_line])
    return [list(job) for job in itertools.product(*choices)]


def split_options(args: list[str], known: dict, verb: str) -> tuple[dict, list[str]]:
    """The verb's own ``key=value`` options, and the train overrides; an undotted key that is
    no config key but near one of the verb's (``n_trial=``) is refused by name."""
    from tatd3.config import closest, config_keys

    mine = [a for a in args if a.partition("=")[0] in known]
    rest = [a for a in args if a.partition("=")[0] not in known]
    for arg in rest:
        key = arg.partition("=")[0].lstrip("+~")
        if "." not in key and key not in config_keys():
            near = closest(key, known)
            if near:
                raise UserError(f"unknown argument {arg!r} for {verb}; did you mean {near}=?")
    return parse_kv(mine, known, verb), rest
