"""Training steps/s with MLflow tracking on versus off, measured side by side in one process.

    .venv/bin/python experiments/tracking_overhead.py [--steps 4000] [--pairs 3] [--env ID]

Runs alternate off/on with the same seed (so both do identical learning work) into a fresh
sqlite store; the ratio is median(on) / median(off) of the loop's steps/s. Prints JSON and
writes it to experiments/results/tracking_overhead.json.

Result: experiments/results/tracking_overhead.json: steps/s with MLflow on over off, 1.05
(within the noise): the background sender costs the loop nothing measurable.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
from pathlib import Path

import torch

from tatd3.command import load_config
from tatd3.config import register_configs
from tatd3.tracking import make_logger
from tatd3.train import train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--env", default="BipedalWalker-v3")
    parser.add_argument("--out", default="experiments/results/tracking_overhead.json")
    args = parser.parse_args()
    register_configs()
    tmp = Path(tempfile.mkdtemp(prefix="tatd3-overhead-"))
    overrides = [
        f"env.id={args.env}",
        f"train.total_steps={args.steps}",
        "train.learning_starts=500",
        f"train.eval_every={args.steps}",
        "train.eval_episodes=1",
        "train.log_every=1000",
        "train.progress=false",
        "tracking.video=false",
        f"tracking.uri=sqlite:///{tmp / 'mlflow.db'}",
    ]
    rates: dict[str, list[float]] = {"off": [], "on": []}
    for i in range(args.pairs):
        for mode in ("off", "on"):
            config = load_config([*overrides, f"tracking.enabled={mode == 'on'}"])
            run_dir = tmp / f"{mode}{i}"
            logger = make_logger(config, run_dir)
            summary = train(config, run_dir, logger=logger)
            rates[mode].append(summary["steps_per_s"])
            print(f"pair {i} tracking {mode}: {summary['steps_per_s']:.1f} steps/s", flush=True)
    off, on = statistics.median(rates["off"]), statistics.median(rates["on"])
    result = {
        "env": args.env,
        "steps_per_run": args.steps,
        "steps_per_s_off": rates["off"],
        "steps_per_s_on": rates["on"],
        "median_off": off,
        "median_on": on,
        "ratio_on_off": on / off,
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} "
        f"threads, torch {torch.__version__}",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
