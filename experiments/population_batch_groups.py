"""Updates/s of a population whose members' batch sizes differ: grouped by batch size (what
the trainer does) against the padded update it replaced (every member at the largest batch,
which costs what the old padding cost), side by side in one process.

    python experiments/population_batch_groups.py --threads 1 \
        --out experiments/results/population_batch_groups.json

Batch sizes default to the first population of the future-work study (64-1024). Run it
with nothing else on the machine, or say what else ran.

Result: experiments/results/population_batch_groups.json and _2threads.json (bf16, Zen 4):
the grouped update is 2.09x the padded one on 1 thread and 1.73x on 2 (docs/usage.md,
"Population sweeps").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch

from tatd3.agent import TATD3Agent
from tatd3.bench import machine
from tatd3.buffer import Batch, MemberGroup
from tatd3.config import AgentConfig

OBS, ACT = 24, 4  # BipedalWalker-v3


def batch(n: int, b: int) -> Batch:
    return Batch(
        obs=torch.randn(n, b, OBS),
        action=torch.rand(n, b, ACT) * 2 - 1,
        reward=torch.randn(n, b),
        next_obs=torch.randn(n, b, OBS),
        terminated=torch.zeros(n, b),
    )


def updates_per_s(sizes: list[int], data, precision: str, n: int) -> float:
    base = AgentConfig(precision=precision)
    cfgs = [dataclasses.replace(base, batch_size=b) for b in sizes]
    agent = TATD3Agent(OBS, ACT, cfgs, torch.device("cpu"), list(range(len(sizes))))
    for _ in range(3):
        agent.update(data)
    start = time.perf_counter()
    for _ in range(n):
        agent.update(data)
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="512,512,1024,64,64,128,256,1024")
    parser.add_argument("--precision", default="bf16", choices=["fp32", "bf16"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--updates", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sizes = [int(s) for s in args.sizes.split(",")]
    by_size: dict[int, list[int]] = {}
    for p, b in enumerate(sizes):
        by_size.setdefault(b, []).append(p)
    groups = sorted(by_size.items(), key=lambda kv: kv[1][0])
    grouped = [MemberGroup(ps, batch(len(ps), b)) for b, ps in groups]
    padded = batch(len(sizes), max(sizes))
    rows: dict[str, list[float]] = {"padded_to_largest": [], "grouped": []}
    for _ in range(args.repeats):  # interleaved, so drift hits both alike
        rows["padded_to_largest"].append(
            updates_per_s([max(sizes)] * len(sizes), padded, args.precision, args.updates)
        )
        rows["grouped"].append(updates_per_s(sizes, grouped, args.precision, args.updates))
    best = {k: max(v) for k, v in rows.items()}
    result = {
        "sizes": sizes,
        "precision": args.precision,
        "threads": args.threads,
        "updates_per_s": rows,
        "best_updates_per_s": best,
        "ratio_grouped_over_padded": best["grouped"] / best["padded_to_largest"],
        "machine": machine(),
    }
    print(json.dumps(result, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
