"""A validation again on seeds that are fresh for every config: keep the finished runs whose
seed no trial of the study trained on, and plan new seeds for the rest.

Validations before 2026-12-21 started at seed 1000, and a population sweep trains its trial n
on n x 1000 + s: trial 1's validation then replayed its own study runs on seeds 1000 and 1001.
This writes a new validation dir whose plan runs every config (and the control) on the same
``--seeds`` seeds, none of them a trial's (``tatd3.sweep.study.trial_seeds``): the old
validation's fresh seeds first, then the next unused ones. The finished runs of those seeds
are copied in (summary, episodes, evals, test episodes; no checkpoints), so that
``tatd3 best study=<study> validate=true resume=<new dir>`` trains only the new seeds and
writes the table.

    python experiments/fresh_seed_plan.py runs/sweeps/<study>/validate-<id> \
        --storage sqlite:///optuna.db --seeds 5
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import optuna

from tatd3.checkpoint import write_json
from tatd3.population import new_population_id
from tatd3.run import VALIDATION_PLAN
from tatd3.sweep.study import trial_seeds


def seed_of(overrides: list[str]) -> int:
    return next(int(o.partition("=")[2]) for o in overrides if o.startswith("train.seed="))


def fresh_plan(old_dir: Path, storage: str, n: int) -> Path:
    """The new validation dir (plan written, reusable runs copied in)."""
    plan = json.loads((old_dir / VALIDATION_PLAN).read_text())
    study = optuna.load_study(study_name=plan["study"], storage=storage)
    used = trial_seeds(study)
    seeds = sorted({seed_of(ov) for ov in plan["overrides"]})
    keep = [s for s in seeds if s not in used]
    candidate = max(seeds) + 1
    while len(keep) < n:
        if candidate not in used:
            keep.append(candidate)
        candidate += 1
    keep = keep[:n]
    # One run of each config as its template: its overrides, cost and frame budget.
    first = {}
    for j, owner in enumerate(plan["owners"]):
        first.setdefault(owner, j)
    vid = new_population_id()
    where = old_dir.parent / f"validate-{vid}"
    new = {**plan, "id": vid, "seeds": keep}
    for key in ("dirs", "names", "owners", "overrides", "costs", "frame_budgets"):
        new[key] = []
    for owner, j in sorted(first.items()):
        old_seed = seed_of(plan["overrides"][j])
        for s in keep:
            new["dirs"].append(plan["dirs"][j].replace(f"_s{old_seed}", f"_s{s}"))
            new["names"].append(plan["names"][j].replace(f"-s{old_seed}", f"-s{s}"))
            new["owners"].append(owner)
            new["overrides"].append(
                [f"train.seed={s}" if o.startswith("train.seed=") else o
                 for o in plan["overrides"][j]]
            )  # fmt: skip
            new["costs"].append((plan.get("costs") or [0] * len(plan["dirs"]))[j])
            new["frame_budgets"].append((plan.get("frame_budgets") or [0] * len(plan["dirs"]))[j])
    where.mkdir(parents=True)
    for d in new["dirs"]:
        if d in plan["dirs"] and (old_dir / d / "summary.json").is_file():
            shutil.copytree(old_dir / d, where / d, ignore=shutil.ignore_patterns("checkpoints"))
    write_json(where / VALIDATION_PLAN, new)
    return where


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("validation_dir", type=Path)
    parser.add_argument("--storage", required=True)
    parser.add_argument("--seeds", type=int, default=5)
    args = parser.parse_args()
    where = fresh_plan(args.validation_dir, args.storage, args.seeds)
    plan = json.loads((where / VALIDATION_PLAN).read_text())
    kept = sum((where / d / "summary.json").is_file() for d in plan["dirs"])
    print(
        f"{where}: seeds {plan['seeds']}, {kept} finished runs kept, "
        f"{len(plan['dirs']) - kept} to train; go on with: tatd3 best study={plan['study']} "
        f"validate=true resume={where}"
    )


if __name__ == "__main__":
    main()
