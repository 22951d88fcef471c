"""What ``tatd3 compare``'s ``workers=auto`` rests on: one compare's runs in two layouts.

    python experiments/compare_layouts.py --seeds 4 --steps 3000 \\
        --out experiments/results/compare_layouts_<machine>.json

The same compare, TD3's defaults on the paper's protocol (``paper_normal_untuned``, fp32)
with one arm (``agent.exploration_noise=0.2``) against its control, ``--seeds`` seeds each,
each run cut to ``--steps`` agent steps with learning from ``--learning-starts``, no
evaluation before the end, trained from nothing in a fresh folder in each of:

- ``one_process``: ``workers=1 train.threads=<cores>``: one population, every product
  split over the cores;
- ``per_core``: ``workers=<cores> train.threads=1``: one population per core, a process
  each (what ``workers=auto`` picks for the paper's ``train.threads=1``).

The JSON holds each layout's wall time and member steps/s (every run's agent steps over the
wall time), their ratio and the machine. Run it with nothing else on the machine.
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

REPO = Path(__file__).resolve().parent.parent


def run(layout: str, cores: int, args) -> dict:
    workers, threads = (1, cores) if layout == "one_process" else (cores, 1)
    with tempfile.TemporaryDirectory(prefix=f"tatd3-layout-{layout}-") as folder:
        command = [
            sys.executable, "-m", "tatd3.cli", "compare",
            "control=+experiment=paper_normal_untuned agent.precision=fp32",
            "arms.noise02=agent.exploration_noise=0.2", f"seeds={args.seeds}", "measure=final",
            f"workers={workers}", f"train.threads={threads}",
            f"train.total_steps={args.steps}", f"train.learning_starts={args.learning_starts}",
            "train.max_episodes=100000", f"train.eval_every={args.steps}",
            "train.eval_episodes=1", "train.progress=false", "tracking.enabled=false",
            "tracking.video=false",
        ]  # fmt: skip
        start = time.perf_counter()
        done = subprocess.run(command, cwd=folder, capture_output=True, text=True)
        wall = time.perf_counter() - start
        if done.returncode != 0:
            raise SystemExit(f"{layout}: compare failed\n{done.stderr[-3000:]}")
        steps = 0
        for summary in Path(folder).glob("runs/compare/compare/*/summary.json"):
            steps += json.loads(summary.read_text())["total_steps"]
    layout_line = next((ln for ln in done.stdout.splitlines() if ln.startswith("training ")), "")
    return {"workers": workers, "threads": threads, "wall_s": wall, "agent_steps": steps,
            "member_steps_per_s": steps / wall, "layout": layout_line}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--learning-starts", type=int, default=750)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    from tatd3.bench import machine

    cores = len(os.sched_getaffinity(0))
    result = {"machine": machine(), "cores": cores, "seeds": args.seeds, "steps": args.steps,
              "learning_starts": args.learning_starts, "layouts": {}}  # fmt: skip
    for layout in ("one_process", "per_core"):
        result["layouts"][layout] = run(layout, cores, args)
        print(layout, json.dumps(result["layouts"][layout]), flush=True)
    rates = {k: v["member_steps_per_s"] for k, v in result["layouts"].items()}
    result["per_core_against_one_process"] = rates["per_core"] / rates["one_process"]
    print(f"per_core / one_process: {result['per_core_against_one_process']:.2f}x")
    if args.out:
        args.out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
