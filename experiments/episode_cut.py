"""The validation's runs cut at the seed paper's 300 episodes: what the 300-episode protocol
(issue 15 item 5) would have seen of each config, from the published runs alone.

A validation run (450k frames, constant lrs and noise, 20-episode evals every 15k frames) and
a 300-episode run of the same config differ only in when they stop, so the first 300
episodes of one are the other (on another seed). Per run: the env frames that 300 episodes
took, the 100-episode training mean at episode 300, the first episode where that mean
reached 300, the best 20-episode eval by then and the frames of the first one at 300; per
config, the medians with a seed that never got there counting as never.

    python experiments/episode_cut.py experiments/results --episodes 300 \\
        --out experiments/results/future_work/validation_300ep_cut.csv

Result: experiments/results/future_work/validation_300ep_cut.csv: at 300 episodes trial 57
is ahead of trial 81, the 450k-frame winner (docs/results.md, the future-work study).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import pandas as pd

from tatd3.analysis import first_reached, median_reached
from tatd3.run import episodes_to_threshold

NAME = re.compile(r"future_work_validate_t(\d+)_s(\d+)$")


def cut_run(folder: Path, episodes: int) -> dict:
    eps = pd.read_csv(folder / "episodes.csv")
    evals = pd.read_csv(folder / "evals.csv")
    if len(eps) < episodes:
        raise SystemExit(f"{folder}: {len(eps)} episodes, fewer than --episodes={episodes}")
    last = eps[eps["episode"] == episodes].iloc[0]
    frames = int(last["env_step"])
    # summary.json's episodes_to_300, over the episodes before the cut
    solved = episodes_to_threshold(list(eps.loc[eps["episode"] <= episodes, "return"]))
    inside = evals[evals["env_step"] <= frames]
    first = first_reached(zip(inside["env_step"], inside["mean"], strict=True))
    return {
        "frames_at_cut": frames,
        "mean100_at_cut": float(last["mean100"]),
        "episodes_to_300": solved,
        "best_eval_by_cut": float(inside["mean"].max()) if len(inside) else None,
        "frames_to_eval_300": first,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path, help="the results dir (experiments/results)")
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--out", type=Path, help="write the per-run table here (CSV)")
    args = ap.parse_args(argv)
    if args.episodes < 100:
        print(f"--episodes={args.episodes} is invalid; allowed: an integer >= 100", file=sys.stderr)
        return 2
    rows = []
    for folder in sorted(args.results.glob("future_work_validate_t*_s*")):
        m = NAME.search(folder.name)
        if m and (folder / "episodes.csv").is_file():
            rows.append({"trial": int(m[1]), "seed": int(m[2]), **cut_run(folder, args.episodes)})
    if not rows:
        print(f"no future_work_validate_t*_s* runs in {args.results}", file=sys.stderr)
        return 2
    table = pd.DataFrame(rows)
    if args.out:
        table.to_csv(args.out, index=False)
    print(f"cut at {args.episodes} episodes ({len(table)} runs)")
    print(
        "| trial | seeds | frames in the episodes, median | training mean at the cut, median "
        "| seeds with a training mean of 300 | seeds with an eval of 300 "
        "| frames to the first eval of 300, median | best eval by the cut, median |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for trial, t in table.groupby("trial", sort=True):
        med = median_reached(list(t["frames_to_eval_300"]))  # NaN: never
        reached = int(t["frames_to_eval_300"].notna().sum())
        print(
            f"| {trial} | {len(t)} | {t['frames_at_cut'].median():,.0f} "
            f"| {t['mean100_at_cut'].median():.1f} | {int(t['episodes_to_300'].notna().sum())} "
            f"| {reached} | {'never' if med is None else f'{med:,.0f}'} "
            f"| {t['best_eval_by_cut'].median():.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
