"""The same study twice: as population sweeps (one process) and as today's two workers.

    python experiments/population_sweep_throughput.py                    # 16 trials x 10k steps
    python experiments/population_sweep_throughput.py --trials 8 --steps 2000 --population 4

Both runs use ``sweeps/future_work.yaml`` on BipedalWalker-v3 with paper_normal's env
settings (actions repeated 3 frames, a fall scoring -10), the same sampler seed, the same
per-trial budget and no pruning, into fresh stores. It writes the two wall times and their
ratio, with the machine, to ``--out`` (JSON). Run it with nothing else on the machine.

Result: experiments/results/population_sweep_throughput_small.json and _small_b256.json
(2026-12-15, fp32): the population sweep took 2.1x the two workers' time with the batch size
searched (before grouped batches) and 1.15x at a fixed batch of 256 (ratios 0.47 and 0.87).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import optuna
import yaml

from tatd3.bench import machine

REPO = Path(__file__).resolve().parent.parent


def spec_file(folder: Path, steps: int, fixed_batch: int | None = None) -> Path:
    spec = yaml.safe_load((REPO / "sweeps" / "future_work.yaml").read_text())
    spec["pruner"] = {"name": "none"}  # the same work in both runs
    if fixed_batch:  # without the batch-size search: no member pads to a larger batch
        spec["params"].pop("agent.batch_size")
    spec["base_overrides"] = [
        "env.action_repeat=3",
        "env.fall_penalty=-10.0",
        f"train.total_steps={steps}",
        f"train.learning_starts={min(5000, steps // 4)}",
        f"train.eval_every={steps}",
        "train.eval_episodes=2",
        "tracking.enabled=false",
        *([f"agent.batch_size={fixed_batch}"] if fixed_batch else []),
    ]
    path = folder / "spec.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def run(
    label: str, trials: int, steps: int, population: int, workers: int, fixed_batch=None
) -> dict:
    folder = Path(tempfile.mkdtemp(prefix=f"tatd3-throughput-{label}-"))
    spec = spec_file(folder, steps, fixed_batch)
    cmd = [sys.executable, "-m", "tatd3.cli", "sweep", str(spec), f"n_trials={trials}",
           f"population={population}", f"workers={workers}"]  # fmt: skip
    start = time.perf_counter()
    out = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if out.returncode != 0:
        raise SystemExit(f"{label} failed:\n{out.stderr[-3000:]}")
    study = optuna.load_study(study_name="future_work", storage=f"sqlite:///{folder / 'optuna.db'}")
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    print(f"{label}: {len(done)} trials in {wall:.0f} s", flush=True)
    return {"population": population, "workers": workers, "wall_s": wall, "complete": len(done),
            "best_value": study.best_value}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--steps", type=int, default=10_000, help="agent steps per trial")
    parser.add_argument("--population", type=int, default=8)
    parser.add_argument(
        "--fixed-batch", type=int, default=None,
        help="search only the lrs and noise, with this batch size for every trial",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=REPO / "experiments/results/population_sweep_throughput.json"
    )
    args = parser.parse_args()
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    pop = run("population", args.trials, args.steps, args.population, 1, args.fixed_batch)
    today = run("today", args.trials, args.steps, 1, 2, args.fixed_batch)
    result = {
        "trials": args.trials,
        "steps_per_trial": args.steps,
        "env": "BipedalWalker-v3, action_repeat 3, fall_penalty -10",
        "batch_size": args.fixed_batch or "searched: 64, 128, 256, 512, 1024",
        "population_sweep": pop,
        "two_workers": today,
        "ratio": today["wall_s"] / pop["wall_s"],
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"),
        "command": " ".join(["python experiments/population_sweep_throughput.py", *sys.argv[1:]]),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
