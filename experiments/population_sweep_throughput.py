"""One study's trials three ways: a population sweep, and two plain workers in fp32 and bf16.

    python experiments/population_sweep_throughput.py            # 16 trials x 10k agent steps
    python experiments/population_sweep_throughput.py --trials 8 --steps 3000 --runs population

Every run trains the same trials: the published future-work study's own trials
(``experiments/results/future_work/trials.csv``, first tries only), 16 of them picked in
proportion to the study's batch-size mix (64: 12, 128: 9, 256: 3, 512: 11, 1024: 13 of 48),
enqueued in that order into a fresh store, on BipedalWalker-v3 with paper_normal's env
settings (actions repeated 3 frames, a fall scoring -10), with the study's evaluations
(every 5k agent steps, 5 episodes), no pruning. The runs:

- ``population``: ``population=8 workers=1 threads=2`` at ``--precision`` (auto: bf16 where
  the CPU has bf16 instructions);
- ``pop4_two``: ``population=4 workers=2 threads=1`` (two processes of 4 members, one core
  each) at ``--precision``;
- ``two_fp32`` and ``two_bf16``: ``population=1 workers=2 threads=1``, today's way.

Each worker writes where its wall time went (``TATD3_PHASES_DIR``, :mod:`tatd3.phases`: env
stepping, action selection, update, evaluation, logging, checkpoints, the study's
bookkeeping). The JSON at ``--out`` holds every run's wall time, worker-seconds by phase, the
ratios against the population run, and the machine. Each row's ``roofline_fraction``: the
update phase's FLOPs per second (every trial's learning steps x
``tatd3.bench.update_flops`` at its batch size) over the GEMM rate this machine measures at
the row's threads and precision (``--add-roofline <json>`` adds it to a result written
without it). Run it with nothing else on the machine.

Result: experiments/results/population_sweep_throughput_zen4.json (2026-12-21); earlier ones
(fp32, before grouped batches): population_sweep_throughput_small.json and _small_b256.json.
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
import pandas as pd
import yaml

from tatd3.bench import machine

REPO = Path(__file__).resolve().parent.parent
PUBLISHED = REPO / "experiments/results/future_work/trials.csv"
PARAMS = ("agent.actor_lr", "agent.critic_lr", "agent.batch_size", "agent.exploration_noise")
RUNS = {
    "population": {"population": 8, "workers": 1, "threads": 2},
    "pop4_two": {"population": 4, "workers": 2, "threads": 1},
    "two_fp32": {"population": 1, "workers": 2, "threads": 1, "precision": "fp32"},
    "two_bf16": {"population": 1, "workers": 2, "threads": 1, "precision": "bf16"},
}


def published_trials(n: int) -> list[dict]:
    """``n`` of the study's first tries, each batch size in proportion to the study's mix."""
    table = pd.read_csv(PUBLISHED)
    first = table[table["retry_of"].isna()].sort_values("trial")
    mix = first["param.agent.batch_size"].value_counts()
    counts = (mix * n / len(first)).round().astype(int)
    while counts.sum() > n:
        counts[counts.idxmax()] -= 1
    while counts.sum() < n:
        counts[counts.idxmin()] += 1
    picked = pd.concat(
        [first[first["param.agent.batch_size"] == b].head(c) for b, c in counts.items()]
    )
    picked = picked.sort_values("trial")
    return [
        {key: (int(r[f"param.{key}"]) if key == "agent.batch_size" else float(r[f"param.{key}"]))
         for key in PARAMS}
        for _, r in picked.iterrows()
    ]  # fmt: skip


def spec_file(folder: Path, steps: int, eval_every: int, eval_episodes: int, precision: str):
    spec = yaml.safe_load((REPO / "sweeps" / "future_work.yaml").read_text())
    spec["pruner"] = {"name": "none"}  # the same work in every run
    spec["objective"]["k"] = max(1, min(3, steps // eval_every))  # the evaluations there are
    spec["base_overrides"] = [
        "env.action_repeat=3",
        "env.fall_penalty=-10.0",
        f"train.total_steps={steps}",
        f"train.learning_starts={min(5000, steps // 4)}",
        f"train.eval_every={eval_every}",
        f"train.eval_episodes={eval_episodes}",
        f"agent.precision={precision}",
        "tracking.enabled=false",
        "tracking.video=false",  # as the study ran (the 2026-12-21 result recorded videos)
    ]
    path = folder / "spec.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def run(label: str, how: dict, trials: list[dict], args) -> dict:
    folder = Path(tempfile.mkdtemp(prefix=f"tatd3-throughput-{label}-"))
    precision = how.get("precision", args.precision)
    spec = spec_file(folder, args.steps, args.eval_every, args.eval_episodes, precision)
    storage = f"sqlite:///{folder / 'optuna.db'}"
    study = optuna.create_study(study_name="future_work", storage=storage, direction="maximize")
    for params in trials:
        study.enqueue_trial(params)
    cmd = [sys.executable, "-m", "tatd3.cli", "sweep", str(spec), f"n_trials={len(trials)}",
           f"population={how['population']}", f"workers={how['workers']}",
           f"threads={how['threads']}"]  # fmt: skip
    env = {**os.environ, "TATD3_PHASES_DIR": str(folder / "phases")}
    start = time.perf_counter()
    out = subprocess.run(cmd, cwd=folder, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    if out.returncode != 0:
        raise SystemExit(f"{label} failed:\n{out.stderr[-3000:]}")
    study = optuna.load_study(study_name="future_work", storage=storage)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    runs = (folder / "runs" / "sweeps" / "future_work").glob("trial_*/seed_*/summary.json")
    ran = {json.loads(p.read_text()).get("precision") for p in runs}
    workers = [json.loads(p.read_text()) for p in sorted((folder / "phases").glob("*.json"))]
    seconds: dict[str, float] = {}
    for w in workers:
        for name, value in w["phases"].items():
            seconds[name] = seconds.get(name, 0.0) + value
    worker_s = sum(w["wall_s"] for w in workers)
    seconds["other"] = worker_s - sum(seconds.values())  # imports, Optuna between trials
    print(f"{label}: {len(done)} trials in {wall:.0f} s", flush=True)
    return {
        **how, "precision": precision, "precision_ran": sorted(map(str, ran)),
        "wall_s": wall, "complete": len(done), "best_value": study.best_value,
        "worker_s": worker_s, "phase_s": seconds,
        "phase_share": {k: v / worker_s for k, v in seconds.items()},
        "member_steps_per_s": len(done) * args.steps / wall,
    }  # fmt: skip


def roofline(result: dict) -> dict:
    """Each run's update FLOPs/s as a fraction of the measured GEMM rate, in its threads and
    precision (measured here and now: run it with nothing else on the machine)."""
    import torch

    from tatd3 import command
    from tatd3.bench import gemm_flops_per_s, update_flops
    from tatd3.config import register_configs

    register_configs()
    steps = result["steps_per_trial"]
    learning = steps - min(5000, steps // 4)  # spec_file's learning_starts
    flops = sum(
        update_flops(24, 4, command.load_config([f"agent.batch_size={b}"]).agent) * learning
        for b in result["batch_sizes"]
    )
    rates = {}
    for run in result["runs"].values():
        precision = (run.get("precision_ran") or [run["precision"]])[0]
        key = (run["threads"], precision)
        if key not in rates:
            torch.set_num_threads(run["threads"])
            dtype = torch.bfloat16 if precision == "bf16" else torch.float32
            rates[key] = max(gemm_flops_per_s(dtype=dtype) for _ in range(3))
        # Worker-seconds in the update, each at the row's threads: two 1-thread workers side by
        # side each get the 1-thread rate.
        seconds = run["phase_s"]["update"]
        run["gemm_flops_per_s"] = rates[key]
        run["update_flops"] = flops
        run["roofline_fraction"] = flops / seconds / rates[key]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--steps", type=int, default=10_000, help="agent steps per trial")
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--precision", default="auto", help="the population run's")
    parser.add_argument("--runs", default=",".join(RUNS), help=f"some of {', '.join(RUNS)}")
    parser.add_argument(
        "--out", type=Path, default=REPO / "experiments/results/population_sweep_throughput.json"
    )
    parser.add_argument("--add-roofline", type=Path, help="a result to add the roofline to")
    args = parser.parse_args()
    if args.add_roofline:
        result = roofline(json.loads(args.add_roofline.read_text()))
        args.add_roofline.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps({k: r["roofline_fraction"] for k, r in result["runs"].items()}))
        return
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    trials = published_trials(args.trials)
    results = {label: run(label, RUNS[label], trials, args) for label in args.runs.split(",")}
    base = results.get("population")
    result = {
        "trials": args.trials,
        "steps_per_trial": args.steps,
        "env": "BipedalWalker-v3, action_repeat 3, fall_penalty -10",
        "evaluations": f"every {args.eval_every} agent steps, {args.eval_episodes} episodes",
        "batch_sizes": [t["agent.batch_size"] for t in trials],
        "runs": results,
        # Above 1: the population sweep is faster (the other run's wall / the population's).
        "speedup_of_population": {
            label: r["wall_s"] / base["wall_s"] for label, r in results.items() if base
        },
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d"),
        "command": " ".join(["python experiments/population_sweep_throughput.py", *sys.argv[1:]]),
    }
    result = roofline(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
