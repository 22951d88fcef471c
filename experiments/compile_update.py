"""Does ``torch.compile`` pay on the update? Eager against compiled, solo and population.

    python experiments/compile_update.py                       # P = 1 and 8, batch 256, fp32
    python experiments/compile_update.py --sizes 1,8 --precision bf16 --threads 2

The agent's loss functions (the critics' target, the critic loss and the actor loss: the
update's forwards and, through AOTAutograd, its backwards) are wrapped in ``torch.compile``
(inductor, default mode); the Adam steps and Polyak averages stay eager ``_foreach`` kernels.
Each variant runs ``--warmup`` updates (the compile happens there, and is timed apart), then
``--updates`` timed ones, on BipedalWalker-sized random batches (obs 24, action 4, TATD3's two
actors, hidden 256x256). Eager and compiled alternate ``--repeats`` times in one process.
Writes updates/s, member updates/s and the compile's seconds per variant to ``--out``.

Result: experiments/results/compile_update_zen4.json (2026-12-21).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from tatd3.agent import TATD3Agent
from tatd3.bench import machine
from tatd3.buffer import Batch
from tatd3.config import AgentConfig

REPO = Path(__file__).resolve().parent.parent
OBS, ACT = 24, 4


def batch(p: int, b: int, seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    shape = (p, b)  # one batch per member, a solo agent's too
    return Batch(
        obs=torch.randn(*shape, OBS, generator=g),
        action=torch.rand(*shape, ACT, generator=g) * 2 - 1,
        reward=torch.randn(*shape, generator=g),
        next_obs=torch.randn(*shape, OBS, generator=g),
        terminated=(torch.rand(*shape, generator=g) < 0.05).float(),
    )


def make_agent(p: int, b: int, precision: str, compiled: bool) -> TATD3Agent:
    cfg = AgentConfig(batch_size=b, precision=precision)
    agent = TATD3Agent(OBS, ACT, [cfg] * p, torch.device("cpu"), list(range(p)))
    if compiled:
        for name in ("critic_target_value", "critic_loss", "actor_loss"):
            setattr(agent, name, torch.compile(getattr(agent, name)))
    return agent


def time_updates(agent: TATD3Agent, batches: list[Batch], n: int) -> float:
    start = time.perf_counter()
    for i in range(n):
        agent.update(batches[i % len(batches)])
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,8")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--precision", default="fp32")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--updates", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=2)
    out = REPO / "experiments/results/compile_update.json"
    parser.add_argument("--out", type=Path, default=out)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for p in (int(s) for s in args.sizes.split(",")):
        batches = [batch(p, args.batch, s) for s in range(8)]
        agents = {c: make_agent(p, args.batch, args.precision, c) for c in (False, True)}
        compile_s = {}
        for compiled, agent in agents.items():
            compile_s[compiled] = time_updates(agent, batches, args.warmup)
        timed = {False: [], True: []}
        for _ in range(args.repeats):
            for compiled, agent in agents.items():
                timed[compiled].append(args.updates / time_updates(agent, batches, args.updates))
        for compiled in (False, True):
            best = max(timed[compiled])
            rows.append({
                "population": p, "compiled": compiled, "updates_per_s": best,
                "member_updates_per_s": best * p, "all_repeats": timed[compiled],
                "warmup_s": compile_s[compiled],
            })  # fmt: skip
            print(f"P={p} {'compiled' if compiled else 'eager':>8}: {best:7.1f} updates/s "
                  f"(warm-up {compile_s[compiled]:.1f} s)", flush=True)  # fmt: skip
    speedups = {
        str(p): next(r for r in rows if r["population"] == p and r["compiled"])["updates_per_s"]
        / next(r for r in rows if r["population"] == p and not r["compiled"])["updates_per_s"]
        for p in sorted({r["population"] for r in rows})
    }
    result = {
        "batch": args.batch, "precision": args.precision, "threads": args.threads,
        "rows": rows, "compiled_over_eager": speedups, "torch": torch.__version__,
        "machine": machine(), "date": time.strftime("%Y-%m-%d"),
        "command": " ".join(["python experiments/compile_update.py", *sys.argv[1:]]),
    }  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(speedups))


if __name__ == "__main__":
    main()
