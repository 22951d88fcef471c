"""The goals of "Walk on every seed" for each arm of the remedies programme, from the
published runs: per arm, how many seeds walk, fall, reach the paper's 300 in each reading.

    python experiments/paper_goals.py --seeds 2000-2009 \\
        --arm control=experiments/results/precision_fp32_s{seed} \\
        --arm ln=experiments/results/remedies_ln_s{seed} \\
        --arm pnorm=experiments/results/remedies_pnorm_s{seed} \\
        --arm lse30=experiments/results/remedies_lse30_s{seed} \\
        --out experiments/results/compare/remedies/goals.md

Reads each run's ``episodes.csv`` (its training returns, episode by episode) and counts, at
episode 300 (``--episode``):

- walk: the 100-episode training mean at least 150 (the issue's split; ``tatd3 compare``'s
  ``threshold=150`` success);
- fall: that mean below 0;
- mean ≥ 300: the paper's claim in its strict reading;
- 10-ep ≥ 300: a 10-episode moving average touching 300 by that episode (the loose one);

and gives each arm's mean and median of the 100-episode mean. Writes a Markdown table to
``--out`` (and prints it). An arm missing a seed's run is refused in one line.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

WALK, WINDOW, SHORT, CLAIM = 150.0, 100, 10, 300.0


def refuse(line: str) -> None:
    print(line, file=sys.stderr)
    sys.exit(2)


def seed_list(text: str) -> list[int]:
    """``2000-2009`` or ``2000,2003``."""
    if "-" in text:
        first, last = (int(x) for x in text.split("-"))
        return list(range(first, last + 1))
    return [int(x) for x in text.split(",")]


def run_goals(path: Path, episode: int) -> dict:
    """One run's 100-episode mean at ``episode`` and whether it reached each goal."""
    returns = pd.read_csv(path / "episodes.csv")["return"].to_numpy()[:episode]
    mean = float(np.mean(returns[-WINDOW:]))
    short = pd.Series(returns).rolling(SHORT).mean().max()
    return {"mean": mean, "walk": mean >= WALK, "fall": mean < 0, "claim": mean >= CLAIM,
            "short_claim": bool(short >= CLAIM), "episodes": len(returns)}  # fmt: skip


def table(arms: dict[str, str], seeds: list[int], episode: int) -> str:
    rows = ["| arm | walk (≥ 150) | fall (< 0) | 100-ep mean ≥ 300 | 10-ep average ≥ 300 "
            "| mean | median | 100-episode mean at episode 300, per seed |",
            "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, pattern in arms.items():
        goals = []
        for seed in seeds:
            path = Path(pattern.format(seed=seed))
            if not (path / "episodes.csv").is_file():
                refuse(f"--arm {name}: no episodes.csv at {path}; allowed: a published run "
                       "for every seed")  # fmt: skip
            goals.append(run_goals(path, episode))
        short = [g for g in goals if g["episodes"] < episode]
        if short:
            refuse(
                f"--arm {name}: a run ended before episode {episode}; allowed: runs of "
                f"{episode} episodes or more"
            )
        count = {k: f"{sum(g[k] for g in goals)} of {len(goals)}"
                 for k in ("walk", "fall", "claim", "short_claim")}  # fmt: skip
        means = [g["mean"] for g in goals]
        per_seed = " / ".join(f"{m:.1f}" for m in means)
        rows.append(f"| {name} | {count['walk']} | {count['fall']} | {count['claim']} | "
                    f"{count['short_claim']} | {np.mean(means):.1f} | {np.median(means):.1f} "
                    f"| {per_seed} |")  # fmt: skip
    return "\n".join(rows) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", required=True, type=seed_list)
    parser.add_argument("--arm", action="append", required=True, help="name=path with {seed}")
    parser.add_argument("--episode", type=int, default=300)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    arms = dict(a.split("=", 1) for a in args.arm)
    text = table(arms, args.seeds, args.episode)
    seeds = f"{args.seeds[0]}-{args.seeds[-1]}"
    head = (f"# Goals of \"Walk on every seed\", seeds {seeds}, at episode {args.episode}\n\n"
            f"`python experiments/paper_goals.py {' '.join(sys.argv[1:])}`\n\n")  # fmt: skip
    print(text, end="")
    if args.out:
        args.out.write_text(head + text)


if __name__ == "__main__":
    main()
