"""Training speed of two source trees side by side: ``tatd3 bench``'s solo TATD3 and TD3-mode
contenders and a population of 8 in the real loop, one tree after the other in every round
(the order alternating), each in a fresh process with the same threads.

It answers whether a change to the update or the loop kept its speed (issue 59's bound: the
solo ratio >= 0.97, a population of 8 not slower). Check the trees out at the two commits:

    git worktree add /tmp/before <commit> && git worktree add /tmp/after <commit>
    python experiments/update_ab.py /tmp/before /tmp/after --rounds 5 \\
        --out experiments/results/update_ab.json
    python experiments/update_ab.py /tmp/before /tmp/after --rounds 6 --concurrent \\
        --out experiments/results/update_ab_concurrent.json

Run it with nothing else on the machine. On a shared host whose speed drifts between rounds,
``--concurrent`` is the steadier: both trees at once, one core each. Result: the JSON named
by ``--out`` (every round's env steps/s per tree and contender, the medians, the after/before
ratios of the medians and of each round, ``lscpu``'s model).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

# One measurement in a fresh process of one tree: env steps/s of each contender's learning
# phase (after its buffer is filled), as tatd3 bench measures it, and its updates/s alone on
# the filled buffer. The contenders moved from
# tatd3.bench to tatd3.bench_contenders; both layouts are read.
PROBE = r"""
import json, sys, tempfile, torch
from pathlib import Path
try:
    from tatd3.bench_contenders import BATCH, HIDDEN, OurContender, PopulationContender
except ImportError:
    from tatd3.bench import BATCH, HIDDEN, OurContender, PopulationContender
from tatd3.config import AgentConfig
steps, starts, threads, size = (int(a) for a in sys.argv[1:5])
torch.set_num_threads(threads)
ours = {"hidden_sizes": HIDDEN, "batch_size": BATCH, "precision": "fp32"}
out = {}
with tempfile.TemporaryDirectory() as work:
    for name, cfg in (("tatd3", AgentConfig(**ours)),
                      ("td3_mode", AgentConfig(n_actors=1, actor_q="q1", **ours))):
        c = OurContender(name, cfg, starts, Path(work))
        c.run(100)
        out[name] = c.run(steps)
        out[name + "_updates_only"] = c.update_only(steps)
        c.logger.finish("FINISHED")
    if size:
        pop = PopulationContender(size, "fp32", starts, threads, Path(work))
        out[f"population_{size}"] = pop.run(max(steps // size, 50))
print(json.dumps(out))
"""


def probe(tree: Path, steps: int, starts: int, threads: int, size: int) -> dict[str, float]:
    return _read(_start(tree, steps, starts, threads, size))


def _start(tree, steps, starts, threads, size, core: int | None = None) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(threads)}
    args = [sys.executable, "-c", PROBE, str(steps), str(starts), str(threads), str(size)]
    if core is not None:
        args = ["taskset", "-c", str(core), *args]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip


def _read(proc: subprocess.Popen) -> dict[str, float]:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(err)
    return json.loads(out.strip().splitlines()[-1])


def cpu_model() -> str:
    out = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
    return ", ".join(
        f"{k} {fields[k].strip()}" for k in ("Model name", "CPU family", "Model") if k in fields
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--population", type=int, default=8)
    parser.add_argument(
        "--concurrent", action="store_true",
        help="run both trees at once, each pinned to its own core with 1 thread (the cores "
        "swap every round): both see the same host, whose speed drifts between rounds",
    )  # fmt: skip
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    if args.concurrent:
        args.threads = 1
    trees = {"before": args.before, "after": args.after}
    rounds: dict[str, list[dict]] = {"before": [], "after": []}
    for r in range(args.rounds):
        order = ["before", "after"] if r % 2 == 0 else ["after", "before"]
        budget = (args.steps, args.learning_starts, args.threads, args.population)
        if args.concurrent:
            procs = {w: _start(trees[w], *budget, core=i) for i, w in enumerate(order)}
            for which in order:
                rounds[which].append(_read(procs[which]))
                print(f"round {r + 1} {which}: {rounds[which][-1]}", flush=True)
            continue
        for which in order:
            rounds[which].append(probe(trees[which], *budget))
            print(f"round {r + 1} {which}: {rounds[which][-1]}", flush=True)
    keys = list(rounds["before"][0])
    medians = {w: {k: statistics.median(x[k] for x in rounds[w]) for k in keys} for w in rounds}
    result = {
        "trees": {w: str(t) for w, t in trees.items()},
        "commits": {w: _commit(t) for w, t in trees.items()},
        "machine": cpu_model(),
        "threads": args.threads,
        "concurrent": args.concurrent,
        "steps_per_round": args.steps,
        "date": time.strftime("%Y-%m-%d"),
        "rounds": rounds,
        "median_env_steps_per_s": medians,
        "ratio_after_over_before": {k: medians["after"][k] / medians["before"][k] for k in keys},
        # Round by round (the host drifts between rounds more than within one): the geometric
        # mean of each round's after/before.
        "paired_ratio_geomean": {
            k: statistics.geometric_mean(
                a[k] / b[k] for a, b in zip(rounds["after"], rounds["before"], strict=True)
            )
            for k in keys
        },
    }
    print(json.dumps({k: result[k] for k in ("ratio_after_over_before", "paired_ratio_geomean")},
                     indent=2))  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


def _commit(tree: Path) -> str:
    done = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True)  # fmt: skip
    return done.stdout.strip()


if __name__ == "__main__":
    main()
