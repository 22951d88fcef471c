"""Member env steps/s of a population in the real training loop (tatd3.trainer.Trainer), fp32
against bf16, side by side in one process: what PBT's precision costs on this CPU.

    OMP_NUM_THREADS=2 .venv/bin/python experiments/population_precision.py --threads 2 \
        --out experiments/results/population_precision.json

Batch sizes default to a PBT population of the future-work keys late in its run (the leaders
at 1024). BipedalWalker-v3 as gymnasium ships it (no action repeat: the updates, not the env,
bound these populations). Each precision builds its own population, fills the buffers past
``learning_starts``, warms up, then times ``--steps`` lockstep steps. Run it with nothing else
on the machine, or say what else ran. bf16 is emulated (~12x slower) on a CPU without
avx512_bf16 or amx_bf16 (``tatd3.process.native_bf16``).

Result: experiments/results/population_precision.json (Zen 5, 2 threads): fp32 33.7 against
bf16 75.1 member steps/s, 2.23x: why PBT runs in bf16 on a CPU with bf16 instructions.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from tatd3.bench import machine
from tatd3.config import AgentConfig, Config, EnvConfig, TrackingConfig, TrainConfig
from tatd3.logger import NullLogger
from tatd3.member import Member
from tatd3.process import native_bf16
from tatd3.trainer import Trainer

LEARNING_STARTS = 1100


def member_steps_per_s(batches: list[int], precision: str, threads: int, steps: int) -> float:
    with tempfile.TemporaryDirectory(prefix="tatd3-precision-") as tmp:
        members = []
        for p, b in enumerate(batches):
            config = Config(
                env=EnvConfig(id="BipedalWalker-v3"),
                agent=AgentConfig(
                    hidden_sizes=[400, 300], batch_size=b, precision=precision,
                    buffer_size=200_000,
                ),
                train=TrainConfig(
                    total_steps=10**8, learning_starts=LEARNING_STARTS, eval_every=10**8,
                    checkpoint_every=10**8, threads=threads, progress=False, seed=p,
                ),
                tracking=TrackingConfig(enabled=False),
            )  # fmt: skip
            members.append(Member(p, config, Path(tmp) / f"m{p}", None, NullLogger()))
        trainer = Trainer(members, Path(tmp))
        trainer.start()
        for _ in range(LEARNING_STARTS + 10):  # fill the buffers, warm up the update
            trainer.iteration()
        start = time.perf_counter()
        for _ in range(steps):
            trainer.iteration()
        return len(batches) * steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="1024,1024,1024,1024,512,512,256,128")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    try:
        batches = [int(b) for b in args.batches.split(",")]
    except ValueError:
        parser.error(f"--batches {args.batches!r} is invalid; allowed: batch sizes, e.g. 256,1024")
    torch.set_num_threads(args.threads)
    rates = {p: member_steps_per_s(batches, p, args.threads, args.steps) for p in ("fp32", "bf16")}
    result = {
        "machine": machine(),
        "native_bf16": native_bf16(),
        "threads": args.threads,
        "batches": batches,
        "steps": args.steps,
        "member_steps_per_s": {p: round(r, 1) for p, r in rates.items()},
        "bf16_over_fp32": round(rates["bf16"] / rates["fp32"], 2),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
