"""Is learning unharmed in a population? Its members against published solo runs.

    tatd3 train +experiment=paper_normal_untuned 'train.seeds=[0,1,2,3]' agent.precision=bf16 \\
        hydra.run.dir=runs/normal_bf16_pop4
    python experiments/population_learning_check.py runs/normal_bf16_pop4 \\
        --solo normal_tatd3 --out experiments/results/population_bf16_check

For each member: the 100-episode training mean at episode 300, and its final policy's
100-episode deterministic evaluation (seeds 0..99, what ``tatd3 evaluate`` runs). The solo
rows are the published ``experiments/results/<solo>_s*`` runs (their ``eval_final.json``
and ``episodes.csv``). Writes ``check.json`` and ``curves.png`` into ``--out``.

Result: experiments/results/population_bf16_check/ (check.json, curves.png): the members of a
bf16 population of 4 against the published solo fp32 runs (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd

from tatd3.checkpoint import write_json
from tatd3.evaluation import evaluate_checkpoint
from tatd3.run import RunPaths, load_state

RESULTS = Path(__file__).resolve().parent / "results"


def mean_at(returns: list[float], episode: int = 300) -> float | None:
    if len(returns) < episode:
        return None
    return float(np.mean(returns[episode - 100 : episode]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("population_dir", type=Path)
    parser.add_argument("--solo", default="normal_tatd3", help="published solo runs' prefix")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--out", type=Path, default=RESULTS / "population_bf16_check")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    members = []
    for member in sorted(args.population_dir.glob("m*-s*")):
        paths = RunPaths(member)
        if not paths.final.is_file():
            print(f"{member.name}: not finished yet, left out")
            continue
        state = load_state(paths.final)
        result = evaluate_checkpoint(paths.final, args.episodes, seed=0)
        returns = state["episode_returns"]
        members.append(
            {
                "member": member.name,
                "episodes": len(returns),
                "env_steps": int(state["env_steps"]),
                "mean100_at_300": mean_at(returns),
                "final_eval_100": result["mean"],
                "episode_returns": returns,
                "episode_end_env_steps": state["episode_end_env_steps"],
                "evals": state["evals"],
                "wall_s": float(state["wall_s"]),
            }
        )
        print(
            f"{member.name}: mean100@300 {members[-1]['mean100_at_300']}, "
            f"final {result['mean']:.1f}"
        )
    solos = []
    for run in sorted(RESULTS.glob(f"{args.solo}_s*")):
        episodes = pd.read_csv(run / "episodes.csv")
        final = json.loads((run / "eval_final.json").read_text())["mean"]
        solos.append(
            {
                "run": run.name,
                "mean100_at_300": mean_at(episodes["return"].tolist()),
                "final_eval_100": final,
                "episodes": episodes,
                "evals": pd.read_csv(run / "evals.csv"),
            }
        )
    check = {
        "population": str(args.population_dir),
        "members": [
            {
                k: v
                for k, v in m.items()
                if k
                in ("member", "episodes", "env_steps", "mean100_at_300", "final_eval_100", "wall_s")
            }
            for m in members
        ],  # fmt: skip
        "solo": [
            {
                "run": s["run"],
                "mean100_at_300": s["mean100_at_300"],
                "final_eval_100": s["final_eval_100"],
            }
            for s in solos
        ],  # fmt: skip
    }
    for key in ("mean100_at_300", "final_eval_100"):
        values = [s[key] for s in solos if s[key] is not None]
        check[f"solo_{key}_range"] = [min(values), max(values)] if values else None
        got = [m[key] for m in members if m[key] is not None]
        check[f"population_{key}_median"] = float(np.median(got)) if got else None
    write_json(args.out / "check.json", check)
    figure(members, solos, args.out / "curves.png")
    print(json.dumps({k: v for k, v in check.items() if k not in ("members", "solo")}, indent=2))


def figure(members: list[dict], solos: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_eval, ax_train) = plt.subplots(1, 2, figsize=(13, 4.6))
    for i, s in enumerate(solos):
        label = f"fp32 solo runs ({len(solos)} seeds)" if i == 0 else None
        ax_eval.plot(s["evals"]["env_step"], s["evals"]["mean"], "o-", ms=3, color="tab:blue",
                     alpha=0.7, label=label)  # fmt: skip
        ax_train.plot(s["episodes"]["episode"], s["episodes"]["mean100"], color="tab:blue",
                      alpha=0.7, label=label)  # fmt: skip
    for i, m in enumerate(members):
        label = f"bf16 population members ({len(members)} seeds, one process)" if i == 0 else None
        evals = m["evals"]
        ax_eval.plot([e["env_step"] for e in evals], [e["mean"] for e in evals], "o-", ms=3,
                     color="tab:orange", alpha=0.7, label=label)  # fmt: skip
        r = pd.Series(m["episode_returns"]).rolling(100, min_periods=1).mean()
        ax_train.plot(np.arange(1, len(r) + 1), r, color="tab:orange", alpha=0.7, label=label)
    ax_eval.set(xlabel="environment frames", ylabel="10-episode deterministic eval")
    ax_train.set(xlabel="episode", ylabel="100-episode mean training return")
    for ax in (ax_eval, ax_train):
        ax.axhline(300, color="tab:green", ls="--", lw=1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(
        "paper_normal_untuned: fp32 solo runs against a bf16 population of 4 (BipedalWalker-v3)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
