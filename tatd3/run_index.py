"""The index of finished runs that ``tatd3 compare`` and ``tatd3 best validate=true`` reuse:
a run is served, not trained again, by a finished run with the same key (its resolved config
less :data:`BOOKKEEPING`, its seed, and its precision as it ran)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from tatd3.config import flatten, from_dict, to_dict
from tatd3.errors import UserError

# Keys that change how a run is kept or shown, not what it computes: left out of its key.
BOOKKEEPING = ("train.seed", "train.seeds", "train.checkpoint_every", "train.keep_eval_policies",
               "train.threads", "train.workers", "train.progress", "train.log_every",
               "tracking.", "tags", "resume", "population")  # fmt: skip
SEARCHED = ("runs", "experiments/results")
# Folders of an MLflow store's artifacts: the copies of a run's files that its MLflow run
# logged (summary.json, config.yaml) are not a run dir.
ARTIFACT_STORES = {"mlartifacts", "mlruns"}


def reuse(configs: list, seeds: list[int], here: list[Path]) -> list[tuple[str, str | None]]:
    """Each run's key (:func:`run_key`, its precision resolved on this machine) and the
    finished run under :data:`SEARCHED` that serves it (None: it trains, in ``here[i]``)."""
    from tatd3.agent import resolve_device
    from tatd3.process import native_bf16, resolve_precision

    native = native_bf16()
    index = finished_runs([Path(p) for p in SEARCHED])
    served = []
    for config, seed, mine in zip(configs, seeds, here, strict=True):
        device = resolve_device(config.device).type
        precision = resolve_precision(config.agent.precision, device, native)
        key = run_key(to_dict(config), seed, precision)
        found = index.get(key)
        if found is not None and Path(found).resolve() == mine.resolve():
            found = None  # this plan's own run: trained here, not reused
        served.append((key, found))
    return served


def computed(overrides: list[str]) -> list[str]:
    """The overrides that change what a run computes (those of :data:`BOOKKEEPING` left
    out): a compare may go on with another store or thread count, not another config."""
    return [o for o in overrides if not o.partition("=")[0].lstrip("+~").startswith(BOOKKEEPING)]


def run_key(raw: dict, seed: int, precision: str) -> str:
    """What makes two runs the same run: their resolved config less :data:`BOOKKEEPING`,
    their seed and their precision, hashed."""
    flat = flatten(to_dict(from_dict(raw)))  # a saved config's missing keys: their defaults
    kept = {k: v for k, v in flat.items() if not k.startswith(BOOKKEEPING)}
    kept["agent.precision"] = precision
    text = json.dumps({"config": kept, "seed": seed}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def finished_runs(roots: list[Path]) -> dict[str, str]:
    """Every finished run under ``roots`` (a ``summary.json`` with its resolved
    ``config.yaml``) by its :func:`run_key`; a config this version cannot read is skipped,
    and so are the copies in an MLflow artifact store under them (:data:`ARTIFACT_STORES`)."""
    import yaml

    index: dict[str, str] = {}
    for root in roots:
        if not root.is_dir():
            continue
        for summary in sorted(root.rglob("summary.json")):
            config = summary.with_name("config.yaml")
            if not config.is_file() or ARTIFACT_STORES & set(summary.relative_to(root).parts):
                continue
            try:
                raw = yaml.safe_load(config.read_text())
                seed = int(raw["train"]["seed"])
                key = run_key(raw, seed, raw["agent"]["precision"])
            except (UserError, KeyError, TypeError, ValueError, yaml.YAMLError):
                continue
            index.setdefault(key, str(summary.parent))
    return index
