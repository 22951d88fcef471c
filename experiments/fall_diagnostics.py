"""What a falling seed looks like by episode 100, against a walking one (docs/falls.md).

    tatd3 train +experiment=paper_normal_untuned agent.precision=bf16 \
        'train.seeds=[2000,2001,2002,2003,2004,2005,2006,2007,2008,2009]' \
        train.max_episodes=100 hydra.run.dir=runs/falls/bf16 tracking.uri=sqlite:///runs/falls/mlflow.db
    python experiments/fall_diagnostics.py plot experiments/results/compare/precision bf16 \
        runs/falls/bf16 sqlite:///runs/falls/mlflow.db --out experiments/results/falls

A compare's arm trained again to episode 100 with the fall diagnostics (``tatd3.diagnostics``)
on. ``plot`` checks that each run trained again is the compare's own run (its first 100
episodes' returns equal), then draws its diagnostics against frames, coloured by what the
compare's run did by its last episode (100-episode training mean < 0: fell, red; >= 150:
walked, blue; else grey), and writes into ``--out``: ``falls.png``, ``falls.json`` (each
seed's outcome and its signals' medians over episodes 51-100) and ``falls_metrics.csv``
(every point drawn).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

WALK, FALL = 150.0, 0.0
# (metric, title, drawn per episode): per-episode signals against the episode, as a 10-episode
# moving average; the ones logged every 1000 steps against frames, as logged.
PANELS = (
    ("diag/return_seen", "return seen (the learning reward, discounted)", True),
    ("diag/q_bias", "critic estimate - return seen", True),
    ("diag/action_saturation", "share of actions at |a| >= 0.99", True),
    ("train/episode_length", "episode length (agent steps)", True),
    ("train/critic_loss", "critic loss (every 3k frames)", False),
    ("train/critic_grad_norm", "critic gradient norm (every 3k frames)", False),
)
SMOOTH = 10
SIGNALS = [key for key, _, _ in PANELS] + ["diag/q_estimate", "train/actor_grad_norm"]


def outcomes(compare: Path, arm: str) -> dict[int, dict]:
    """Each seed of ``arm``: its run dir, its 100-episode mean at the last episode, its class."""
    plan = json.loads((compare / "compare_plan.json").read_text())
    found = {}
    for run in plan["runs"]:
        if run["arm"] != arm:
            continue
        where = Path(run["reused"]) if run["reused"] else compare / run["dir"]
        episodes = pd.read_csv(where / "episodes.csv")
        mean = float(episodes["mean100"].iloc[-1])
        kind = "walk" if mean >= WALK else "fall" if mean < FALL else "middle"
        found[run["seed"]] = {"dir": str(where), "mean100": mean, "outcome": kind}
    return found


def _history(client, run_id: str, key: str) -> pd.DataFrame:
    rows = [(m.step, m.value) for m in client.get_metric_history(run_id, key)]
    return pd.DataFrame(rows, columns=["frame", "value"]).sort_values("frame")


def _draw(axes, client, run_id: str, episode_ends: np.ndarray, color: str, label: str) -> None:
    """One seed's line in each panel (:data:`PANELS`)."""
    for ax, (key, title, per_episode) in zip(axes.flat, PANELS, strict=True):
        h = _history(client, run_id, key)
        if per_episode:
            episode = np.searchsorted(episode_ends, h["frame"].to_numpy()) + 1
            values = h["value"].rolling(SMOOTH, min_periods=1).mean()
            ax.plot(episode, values, color=color, lw=1.2, label=label)
            ax.set(title=title, xlabel=f"episode ({SMOOTH}-episode moving average)")
        else:
            ax.plot(h["frame"], h["value"], color=color, lw=1.2, marker=".", label=label)
            ax.set(title=title, xlabel="env frames")


def plot(compare: Path, arm: str, rerun: Path, uri: str, out: Path) -> dict:
    from mlflow.tracking import MlflowClient

    from tatd3.checkpoint import write_json
    from tatd3.plots import agg_figure

    seen, client = outcomes(compare, arm), MlflowClient(tracking_uri=uri)
    fig, axes = agg_figure((15, 7.5), 2, 3)
    result, points = {}, []
    for member in sorted(rerun.glob("m*-s*")):
        seed = int(member.name.split("-s")[1])
        run_id = json.loads((member / "summary.json").read_text())["mlflow_run_id"]
        mine = _history(client, run_id, "train/episode_return")  # frame, value per episode
        theirs = pd.read_csv(Path(seen[seed]["dir"]) / "episodes.csv").iloc[: len(mine)]
        same = np.array_equal(mine["value"].to_numpy(), theirs["return"].to_numpy())
        kind = seen[seed]["outcome"]
        color = {"fall": "tab:red", "walk": "tab:blue"}.get(kind, "tab:gray")
        late = mine["frame"].iloc[min(50, len(mine) - 1)]  # frames at episode 51
        row = {**seen[seed], "same_run_as_compare": same, "episodes": len(mine),
               "frames_at_episode_100": int(mine["frame"].iloc[-1])}  # fmt: skip
        for key in SIGNALS:
            h = _history(client, run_id, key)
            row[f"{key} (median, ep 51-100)"] = float(h[h["frame"] >= late]["value"].median())
            points.append(h.assign(seed=seed, outcome=kind, key=key))
        _draw(axes, client, run_id, mine["frame"].to_numpy(), color, f"seed {seed}: {kind}")
        result[seed] = row
    axes.flat[0].legend(fontsize=8)
    fig.suptitle(f"{arm}: the first 100 episodes of seeds that, by episode 300, fell (red), "
                 "walked (blue) or neither (grey)")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out / "falls.png", dpi=90)
    write_json(out / "falls.json", result)
    columns = ["seed", "outcome", "key", "frame", "value"]
    pd.concat(points)[columns].to_csv(out / "falls_metrics.csv", index=False)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("plot",))
    parser.add_argument("compare", type=Path)
    parser.add_argument("arm")
    parser.add_argument("rerun", type=Path, nargs="?")
    parser.add_argument("uri", nargs="?")
    parser.add_argument("--out", type=Path, default=Path("experiments/results/falls"))
    args = parser.parse_args()
    print(json.dumps(plot(args.compare, args.arm, args.rerun, args.uri, args.out), indent=1))


if __name__ == "__main__":
    main()
