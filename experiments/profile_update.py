"""Where the solo update's time goes: torch's profiler over ``tatd3 bench``'s TATD3 and TD3-mode
updates (BipedalWalker sizes: 400x300 networks, batch 256, fp32), grouped by operator, against
the time its GEMMs would take at the rate this machine's GEMM probe reaches.

    python experiments/profile_update.py --threads 2 --updates 300 \\
        --out experiments/results/profile_update_zen3.json

Result: the JSON named by ``--out``: per contender, milliseconds per update in all, in matrix
products (``aten::mm``, ``addmm``, ``bmm``, ``baddbmm``), in the optimizer, in elementwise
work and in the rest, the top operators by self CPU time, and the roofline's share (the
update's FLOPs at the probe's rate over the measured time). Run it with nothing else on the
machine.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch

from tatd3.bench import ceiling_flops_per_s, machine, update_flops
from tatd3.bench_contenders import BATCH, HIDDEN, OurContender
from tatd3.config import AgentConfig

GEMM = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::matmul", "aten::linear")
ADAM = ("_fused_adam", "_foreach")


def profile(name: str, cfg: AgentConfig, updates: int, workdir: Path) -> dict:
    contender = OurContender(name, cfg, 1000, workdir)
    agent, batches = contender.agent, contender.batches
    for _ in range(50):  # warm: lazily made optimizer state, allocator pools
        agent.update(batches.sample([True]))
    samples = [batches.sample([True]) for _ in range(updates)]
    start = time.perf_counter()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for batch in samples:
            agent.update(batch)
    wall = time.perf_counter() - start
    contender.logger.finish("FINISHED")
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)  # microseconds

    def share(match) -> float:
        return sum(e.self_cpu_time_total for e in events if match(e.key)) / total

    gemm = share(lambda k: k in GEMM)
    adam = share(lambda k: any(a in k for a in ADAM))
    top = sorted(events, key=lambda e: e.self_cpu_time_total, reverse=True)[:15]
    flops = update_flops(24, 4, cfg)
    per_update = wall / updates
    return {
        "ms_per_update_profiled": 1e3 * per_update,
        "share_gemm": gemm,
        "share_optimizer": adam,
        "share_rest": 1 - gemm - adam,
        "roofline_fraction": flops / per_update / ceiling_flops_per_s(cfg.precision),
        "top_self_cpu_ms_per_update": {e.key: 1e-3 * e.self_cpu_time_total / updates for e in top},
        "top_calls_per_update": {e.key: e.count / updates for e in top},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--updates", type=int, default=300)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ours = {"hidden_sizes": HIDDEN, "batch_size": BATCH, "precision": "fp32"}
    with tempfile.TemporaryDirectory(prefix="tatd3-profile-") as tmp:
        result = {
            "tatd3": profile("tatd3", AgentConfig(**ours), args.updates, Path(tmp)),
            "td3_mode": profile(
                "td3_mode", AgentConfig(n_actors=1, actor_q="q1", **ours), args.updates, Path(tmp)
            ),
        }
    result.update(threads=args.threads, updates=args.updates, machine=machine(),
                  date=time.strftime("%Y-%m-%d"))  # fmt: skip
    text = json.dumps(result, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
