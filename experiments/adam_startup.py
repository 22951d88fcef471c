"""What a training process's first optimizer costs: SoloAdam against torch.optim.Adam(fused=True).

    .venv/bin/python experiments/adam_startup.py [--pairs 5]

Each sample is a fresh Python process (one torch thread) that imports torch and tatd3's agent
module, then times building a solo agent's two optimizers over its actor and critic and
taking one step: the cost every ``tatd3 train`` process pays once. ``torch.optim.Adam`` pays
for importing ``torch._dynamo`` there (its ``add_param_group`` is wrapped in
``torch._disable_dynamo``); :class:`tatd3.optim.SoloAdam` does not. The kinds alternate, so
both see the same machine load. Prints JSON and writes it to
experiments/results/adam_startup.json.

Result: experiments/results/adam_startup.json (7 pairs, a Zen 3): 1.329 s with torch's
fused Adam against 0.005 s with SoloAdam (medians), the 1.3 s of a core every training
process saves (docs/testing.md).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from tatd3.bench import machine

CHILD = r"""
import sys, time
import torch
from tatd3.agent import TATD3Agent
from tatd3.config import AgentConfig
from tatd3.optim import SoloAdam

agent = TATD3Agent(24, 4, AgentConfig(), torch.device("cpu"), 0, optimizers=False)
kind = sys.argv[1]
t0 = time.perf_counter()
adam = SoloAdam if kind == "solo_adam" else (lambda p, lr: torch.optim.Adam(p, lr=lr, fused=True))
opts = [adam(agent.actor.parameters(), 1e-3), adam(agent.critic.parameters(), 1e-3)]
for net, opt in ((agent.actor, opts[0]), (agent.critic, opts[1])):
    for p in net.parameters():
        p.grad = torch.ones_like(p)
    opt.step()
print(time.perf_counter() - t0, "torch._dynamo" in sys.modules)
"""


def sample(kind: str) -> tuple[float, bool]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, kind], capture_output=True, text=True, env=env, check=True
    )
    seconds, dynamo = out.stdout.split()
    return float(seconds), dynamo == "True"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--out", default="experiments/results/adam_startup.json")
    args = parser.parse_args()
    kinds = ("torch_adam_fused", "solo_adam")
    times: dict[str, list[float]] = {k: [] for k in kinds}
    dynamo: dict[str, set[bool]] = {k: set() for k in kinds}
    for _ in range(args.pairs):
        for kind in kinds:
            seconds, imported = sample(kind)
            times[kind].append(round(seconds, 4))
            dynamo[kind].add(imported)
    medians = {k: statistics.median(v) for k, v in times.items()}
    result = {
        "machine": machine(),
        "pairs": args.pairs,
        "seconds": times,
        "median_s": medians,
        "imports_torch_dynamo": {k: sorted(v) for k, v in dynamo.items()},
        "saved_per_process_s": round(medians[kinds[0]] - medians[kinds[1]], 4),
    }
    text = json.dumps(result, indent=2)
    print(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
