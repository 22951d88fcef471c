"""Where a pruner's first rung can go on the paper's protocol: how well a run's training
mean at an agent step predicts its 100-episode training mean at episode 300.

    python experiments/rung_choice.py --exclude paper_protocol_local_validate \
        --out experiments/results/rung_choice.csv

(``--exclude``: the 34 runs published when the rung was chosen, before that study's
validation added 14.)

Result file: ``experiments/results/rung_choice.csv``. Claim it carries (docs/results.md,
the paper-protocol study; ``sweeps/paper_protocol_local.yaml``'s rung): over the published
full-length runs with ``paper_normal_untuned``'s env settings (action repeat 3, fall -10:
TD3's defaults, the future-work study's validated trials 57, 81 and 83 at 5 seeds each),
at which agent step the training mean so far (over the last 100 episodes, or the last 20)
ranks the runs as their value at episode 300 does (Spearman), and how many of the final
top third are in the rung's top third. ``spearman_still_going`` leaves out the runs that had
ended their 300 episodes by the rung (there their value is already the final one).

Each run is one ``episodes.csv`` (episode, env_step in frames, return); a row per (agent
step, window): runs, median episode reached, Spearman rho and its p, top-third overlap.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
import yaml
from scipy import stats

RESULTS = Path(__file__).resolve().parent / "results"
EPISODE = 300
FINAL_WINDOW = 100


def protocol_runs(results: Path, exclude: tuple[str, ...] = ()) -> dict[str, pd.DataFrame]:
    """Every published run dir on the paper's env settings that reached episode 300 (less
    those whose names start with one of ``exclude``)."""
    runs = {}
    for config in sorted(results.glob("*/config.yaml")):
        if exclude and config.parent.name.startswith(exclude):
            continue
        cfg = yaml.safe_load(config.read_text())
        env = cfg.get("env", {})
        if env.get("id") != "BipedalWalker-v3" or env.get("action_repeat") != 3:
            continue
        if env.get("fall_penalty") != -10.0:
            continue
        episodes = config.parent / "episodes.csv"
        # PBT members change hyperparameters mid-run: not one config's curve.
        if not episodes.exists() or config.parent.name.startswith("pbt_"):
            continue
        frame = pd.read_csv(episodes)
        if len(frame) >= EPISODE:
            runs[config.parent.name] = frame
    return runs


def mean_at(frame: pd.DataFrame, frames: int, window: int) -> tuple[float, int]:
    """The ``window``-episode training mean over the episodes ended by ``frames`` env
    frames (at most up to episode 300), and the episode it is at."""
    done = frame[(frame["env_step"] <= frames) & (frame["episode"] <= EPISODE)]
    if done.empty:
        return float("nan"), 0
    return float(done["return"].tail(window).mean()), int(done["episode"].iloc[-1])


def table(runs: dict[str, pd.DataFrame], action_repeat: int = 3) -> pd.DataFrame:
    final = np.array([f["return"].iloc[:EPISODE].tail(FINAL_WINDOW).mean() for f in runs.values()])
    top = set(np.argsort(-final)[: len(final) // 3])
    rows = []
    for steps in range(10_000, 70_001, 5_000):
        for window in (100, 20):
            at = [mean_at(f, steps * action_repeat, window) for f in runs.values()]
            values = np.array([v for v, _ in at])
            rho, p = stats.spearmanr(values, final)
            # A run past episode 300 at the rung shows its final value there: the rank
            # among the runs still going is what a rung has to go on.
            going = np.array([e < EPISODE for _, e in at])
            rho_going, p_going = stats.spearmanr(values[going], final[going])
            rung_top = set(np.argsort(-values)[: len(values) // 3])
            rows.append(
                {
                    "agent_steps": steps,
                    "frames": steps * action_repeat,
                    "window": window,
                    "runs": len(values),
                    "median_episode": int(np.median([e for _, e in at])),
                    "runs_past_episode_300": sum(e >= EPISODE for _, e in at),
                    "spearman": round(float(rho), 3),
                    "p": round(float(p), 4),
                    "spearman_still_going": round(float(rho_going), 3),
                    "p_still_going": round(float(p_going), 4),
                    "top_third_kept": f"{len(top & rung_top)}/{len(top)}",
                }
            )
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=RESULTS)
    parser.add_argument("--out", type=Path, default=RESULTS / "rung_choice.csv")
    parser.add_argument("--exclude", nargs="*", default=[], help="run name prefixes left out")
    args = parser.parse_args()
    runs = protocol_runs(args.results, tuple(args.exclude))
    out = table(runs)
    out.to_csv(args.out, index=False)
    print(f"{len(runs)} runs: {', '.join(runs)}")
    print(out.to_string(index=False))


if __name__ == "__main__":
    main()
